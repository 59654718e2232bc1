"""``ICGHeads``: the training-only heads and losses of ICGNet, as one module for the LightningModule.

``losses, stats = icg(unary_l, unary_r, teacher_out, batch)``; the LightningModule multiplies
``losses[name]`` by ``icg.weights[name]`` and adds ``L_disp`` (paper eq. 4). A weight of 0
removes its term: ``lambda_intra = 0`` builds no intra decoder; both cross weights 0 build no
cross decoder. Nothing here runs at test time.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from .cross import make_cross_decoder
from .intra import (
    FOCAL_NORMALIZATIONS,
    INTRA_TARGETS,
    IntraDecoder,
    check_resolution,
    intra_loss,
    keypoint_map,
)
from .losses import cross_hard_loss, cross_soft_loss, match_precision_recall
from .matching import batched_ground_truth, left_occlusion

__all__ = ["ICGHeads", "trim_keypoint_padding"]

_TEACHER_KEYS_CROSS = ("keypoints_l", "keypoints_r", "kp_mask_l", "kp_mask_r", "assignment")


def trim_keypoint_padding(teacher_out: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Drop the keypoint slots that are padding in every image of the batch.

    Teachers pad each image to ``max_keypoints`` so that shapes are static, but a training crop
    often has far fewer keypoints (the synthetic 128x256 crops: 25-60 of 512). Attention and
    Sinkhorn cost grows with the padded size, and padded slots are masked out of every loss, so
    cutting them changes no value (tested) and saves most of the cross-view decoder's time.

    Returns:
        A copy of ``teacher_out`` with ``keypoints_*`` ``[B,K',2]``, ``kp_mask_*``/``scores_*``
        ``[B,K']`` and ``assignment`` ``[B,K_l'+1,K_r'+1]`` (dustbins kept last).
    """
    out = dict(teacher_out)
    keep = {}
    for side in ("l", "r"):
        used = teacher_out[f"kp_mask_{side}"].bool().any(dim=0).nonzero()
        keep[side] = int(used.max()) + 1 if used.numel() else 0
        for key in (f"keypoints_{side}", f"kp_mask_{side}", f"scores_{side}"):
            if key in teacher_out and teacher_out[key] is not None:
                out[key] = teacher_out[key][:, : keep[side]]
    if "assignment" in teacher_out:
        p = teacher_out["assignment"]
        rows = torch.cat([p[:, : keep["l"]], p[:, -1:]], dim=1)
        out["assignment"] = torch.cat([rows[:, :, : keep["r"]], rows[:, :, -1:]], dim=2)
    return out


class ICGHeads(nn.Module):
    """Intra-view decoder + cross-view decoder + the three ICG losses.

    Args:
        feature_channels: channels ``C`` of the network's stride-4 unary features.
        feature_stride: stride of those features (4 for GwcNet and IGEV).
        intra_layers: bottleneck blocks of ``D_intra`` (paper 2; ablation 1, 2, 4).
        cross_layers: self+cross attention layer pairs of ``D_cross`` (paper 4; ablation 0, 4, 6).
        lambda_intra, lambda_cross_soft, lambda_cross_hard: loss weights (paper 100, 0.5, 0.5).
        descriptor_dim: width of ``D_cross`` (128: a lighter decoder than SuperGlue's 256 keeps
            the learning in the backbone — the paper's own reading of its decoder ablation — and
            keeps CPU training affordable).
        num_heads: attention heads of ``D_cross``.
        sinkhorn_iters: Sinkhorn iterations of ``D_cross``.
        use_scores: feed teacher keypoint scores to the keypoint encoder.
        match_tol, unmatched_tol: ground-truth matching tolerances in input pixels.
        dense_gt: GT density for unmatched-right labels; ``None`` derives it per image.
        focal_alpha, focal_gamma: focal-loss parameters of ``L_intra``.
        intra_target: ``"interest"`` (default): the teacher's interest map before NMS, the
            paper's ``M``; ``"keypoints"``: only the pixels of the kept post-NMS keypoints.
        focal_normalize: ``"pixels"`` (the paper's mean focal loss) or ``"positives"``
            (RetinaNet's: each image's sum over its number of positives).
    """

    def __init__(
        self,
        feature_channels: int,
        feature_stride: int = 4,
        intra_layers: int = 2,
        cross_layers: int = 4,
        lambda_intra: float = 100.0,
        lambda_cross_soft: float = 0.5,
        lambda_cross_hard: float = 0.5,
        descriptor_dim: int = 128,
        num_heads: int = 4,
        sinkhorn_iters: int = 20,
        use_scores: bool = True,
        match_tol: float = 2.0,
        unmatched_tol: float = 5.0,
        dense_gt: bool | None = None,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        intra_target: str = "interest",
        focal_normalize: str = "pixels",
    ) -> None:
        super().__init__()
        if intra_target not in INTRA_TARGETS:
            raise ValueError(f"intra_target must be one of {INTRA_TARGETS}, got {intra_target!r}")
        if focal_normalize not in FOCAL_NORMALIZATIONS:
            raise ValueError(
                f"focal_normalize must be one of {FOCAL_NORMALIZATIONS}, got {focal_normalize!r}"
            )
        self.intra_target, self.focal_normalize = intra_target, focal_normalize
        for name, value in (
            ("lambda_intra", lambda_intra),
            ("lambda_cross_soft", lambda_cross_soft),
            ("lambda_cross_hard", lambda_cross_hard),
        ):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        self.feature_stride = feature_stride
        self.match_tol, self.unmatched_tol, self.dense_gt = match_tol, unmatched_tol, dense_gt
        self.focal_alpha, self.focal_gamma = focal_alpha, focal_gamma
        candidates = {
            "intra": lambda_intra,
            "cross_soft": lambda_cross_soft,
            "cross_hard": lambda_cross_hard,
        }
        self.weights: dict[str, float] = {k: float(v) for k, v in candidates.items() if v > 0}
        self.intra = (
            IntraDecoder(feature_channels, intra_layers, feature_stride)
            if "intra" in self.weights
            else None
        )
        needs_cross = "cross_soft" in self.weights or "cross_hard" in self.weights
        self.cross = (
            make_cross_decoder(
                feature_channels,
                cross_layers,
                descriptor_dim,
                num_heads,
                sinkhorn_iters,
                use_scores,
            )
            if needs_cross
            else None
        )

    @property
    def needs_teacher(self) -> bool:
        """True iff some term is enabled (every term reads the teacher's output)."""
        return bool(self.weights)

    def forward(
        self,
        unary_l: Tensor,
        unary_r: Tensor,
        teacher_out: Mapping[str, Tensor],
        batch: Mapping[str, Any],
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Unweighted losses of the enabled terms and detached statistics.

        Args:
            unary_l, unary_r: the unary features ``[B, C, H/4, W/4]`` of both views (what
                :func:`icg_lightning.models.unary_features` reads from ``net.features()``).
            teacher_out: the teacher contract (``keypoints_l/r [B,K,2]``, ``kp_mask_l/r [B,K]``,
                ``scores_l/r [B,K]``, ``interest_l/r [B,1,H,W]``, ``assignment [B,K+1,K+1]``).
            batch: the training batch; ``disp`` ``[B,1,H,W]``, ``valid``, and the occlusion as
                optional ``occ`` or ``noc_valid`` (:func:`~icg_lightning.icg.matching.left_occlusion`).

        Returns:
            ``losses`` (subset of ``intra``, ``cross_soft``, ``cross_hard``; scalars with grad) and
            ``stats`` (0-dim detached tensors: ``keypoints``, ``gt_matches``, ``gt_unmatched_l``,
            ``gt_unmatched_r`` per image, ``student_precision``/``student_recall`` and
            ``teacher_precision``/``teacher_recall`` of mutual-argmax matches against the GT;
            ``interest_fraction``, the positive fraction of the ``L_intra`` target).
        """
        f_l, f_r = unary_l, unary_r
        if f_l.device.type == "cpu" and self.intra is not None:
            # One conversion for both decoders: the intra decoder's convolutions run NHWC on the
            # CPU anyway, and the cross decoder's ``grid_sample`` is cheaper on channels-last
            # maps (both views of the bench's batch, forward + backward: 9.0 against 15.2 ms;
            # the same values, ``tests/test_icg_cross.py``). Without the intra decoder the
            # conversion would cost more than it saves (16.8 against 15.4 ms with it).
            f_l = f_l.contiguous(memory_format=torch.channels_last)
            f_r = f_r.contiguous(memory_format=torch.channels_last)
        losses: dict[str, Tensor] = {}
        stats: dict[str, Tensor] = {}
        if self.intra is not None:
            target_l, target_r = self.intra_targets(teacher_out)
            check_resolution(f_l, target_l, self.feature_stride)
            logits_l, logits_r = self.intra(f_l), self.intra(f_r)
            losses["intra"] = intra_loss(
                logits_l,
                logits_r,
                target_l,
                target_r,
                self.focal_alpha,
                self.focal_gamma,
                self.focal_normalize,
            )
            stats["interest_fraction"] = 0.5 * (target_l.mean() + target_r.mean()).detach()
        if self.cross is not None:
            missing = [key for key in _TEACHER_KEYS_CROSS if key not in teacher_out]
            if missing:
                raise KeyError(f"the cross-view losses need teacher outputs {missing}")
            teacher_out = trim_keypoint_padding(teacher_out)
            kpts_l, kpts_r = teacher_out["keypoints_l"], teacher_out["keypoints_r"]
            mask_l, mask_r = teacher_out["kp_mask_l"].bool(), teacher_out["kp_mask_r"].bool()
            log_p = self.cross(
                f_l,
                f_r,
                kpts_l,
                kpts_r,
                mask_l,
                mask_r,
                self.feature_stride,
                teacher_out.get("scores_l"),
                teacher_out.get("scores_r"),
            )
            target = self.ground_truth(teacher_out, batch)
            if "cross_soft" in self.weights:
                reference = teacher_out["assignment"]
                losses["cross_soft"] = cross_soft_loss(log_p, reference, mask_l, mask_r)
            if "cross_hard" in self.weights:
                losses["cross_hard"] = cross_hard_loss(log_p, target)
            stats.update(
                self._match_stats(log_p, teacher_out["assignment"], target, mask_l, mask_r)
            )
        return losses, stats

    @torch.no_grad()
    def ground_truth(self, teacher_out: Mapping[str, Tensor], batch: Mapping[str, Any]) -> Tensor:
        """The GT assignment (bool ``[B, K+1, N+1]``) of the teacher's keypoints, from ``batch``'s
        disparity (:func:`~icg_lightning.icg.matching.batched_ground_truth`)."""
        return batched_ground_truth(
            teacher_out["keypoints_l"],
            teacher_out["keypoints_r"],
            teacher_out["kp_mask_l"].bool(),
            teacher_out["kp_mask_r"].bool(),
            batch["disp"],
            batch["valid"],
            left_occlusion(batch),
            match_tol=self.match_tol,
            unmatched_tol=self.unmatched_tol,
            dense=self.dense_gt,
            right_shift_y=(batch.get("meta") or {}).get("right_shift_y"),
        )

    @torch.no_grad()
    def inspect(
        self,
        unary_l: Tensor,
        unary_r: Tensor,
        teacher_out: Mapping[str, Tensor],
        batch: Mapping[str, Any],
    ) -> dict[str, Tensor]:
        """What the heads predict, for pictures: no loss, no gradient, the heads in eval mode.

        Eval mode, so that looking changes nothing: the intra decoder's BatchNorm statistics
        are not updated and the training run goes on exactly as without the pictures.

        Returns (only the keys of the enabled heads):
            ``interest_target_l/r`` ``[B,1,H,W]``, the ``L_intra`` target (``intra_target``);
            ``interest_prob_l/r`` ``[B,1,H,W]``, the student's interest probability;
            ``keypoints_l/r`` ``[B,K,2]``, ``kp_mask_l/r`` ``[B,K]`` bool (padding trimmed);
            ``log_assignment`` ``[B,K+1,N+1]``, the student's ``log P'``; ``gt`` the GT
            assignment (bool, same shape).
        """
        f_l, f_r = unary_l, unary_r
        was_training = self.training
        self.eval()
        try:
            out: dict[str, Tensor] = {}
            if self.intra is not None:
                target_l, target_r = self.intra_targets(teacher_out)
                out["interest_target_l"], out["interest_target_r"] = target_l, target_r
                out["interest_prob_l"] = torch.sigmoid(self.intra(f_l).float())
                out["interest_prob_r"] = torch.sigmoid(self.intra(f_r).float())
            if self.cross is not None:
                trimmed = trim_keypoint_padding(teacher_out)
                for key in ("keypoints_l", "keypoints_r"):
                    out[key] = trimmed[key]
                for key in ("kp_mask_l", "kp_mask_r"):
                    out[key] = trimmed[key].bool()
                out["log_assignment"] = self.cross(
                    f_l,
                    f_r,
                    out["keypoints_l"],
                    out["keypoints_r"],
                    out["kp_mask_l"],
                    out["kp_mask_r"],
                    self.feature_stride,
                    trimmed.get("scores_l"),
                    trimmed.get("scores_r"),
                ).float()
                out["gt"] = self.ground_truth(trimmed, batch)
            return out
        finally:
            self.train(was_training)

    def intra_targets(self, teacher_out: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The ``L_intra`` targets ``[B,1,H,W]`` of both views, as ``intra_target`` says."""
        if self.intra_target == "interest":
            return teacher_out["interest_l"], teacher_out["interest_r"]
        height, width = teacher_out["interest_l"].shape[-2:]
        return tuple(
            keypoint_map(
                teacher_out[f"keypoints_{side}"],
                teacher_out[f"kp_mask_{side}"].bool(),
                height,
                width,
            )
            for side in ("l", "r")
        )

    @staticmethod
    @torch.no_grad()
    def _match_stats(
        log_p: Tensor, reference: Tensor, target: Tensor, mask_l: Tensor, mask_r: Tensor
    ) -> dict[str, Tensor]:
        """Per-image keypoint / label counts and student / teacher match precision."""
        b = target.shape[0]
        student_p, student_r = match_precision_recall(log_p.detach(), target, mask_l, mask_r)
        teacher_p, teacher_r = match_precision_recall(reference, target, mask_l, mask_r)
        return {
            "keypoints": (mask_l.sum() + mask_r.sum()).float() / (2 * b),
            "gt_matches": target[:, :-1, :-1].sum().float() / b,
            "gt_unmatched_l": target[:, :-1, -1].sum().float() / b,
            "gt_unmatched_r": target[:, -1, :-1].sum().float() / b,
            "student_precision": student_p,
            "student_recall": student_r,
            "teacher_precision": teacher_p,
            "teacher_recall": teacher_r,
        }
