"""The frozen-teacher base class: input preparation, padding to ``K``, interest maps, assignment.

A teacher is a pretrained detector + matcher whose outputs are the ICG targets (paper, sec. 3):
the interest maps ``M_l``, ``M_r`` and the assignment matrix ``P`` with dustbins. Subclasses
implement two hooks, ``detect`` (one batch of images -> keypoints, scores, descriptors per image)
and ``match`` (one pair -> ``[m+1, n+1]`` probabilities); this class does everything else the
same way for every teacher, so the output contract (docs/contracts.md) holds in one place.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

INPUT_MODES = ("rgb", "gray")


class LocalFeatures(NamedTuple):
    """The detections of one image, in the teacher's own pixels (after ``resize``).

    Attributes:
        keypoints: ``[N,2]`` (x, y), pixel centres at integers.
        scores: ``[N]`` detection scores.
        descriptors: ``[N,D]``.
        interest: ``[h,w]`` bool, the detector's interest map *before* NMS (paper 3.1: the
            keypoints are "filtered from M by non maximum suppression"): every pixel whose score
            passes the detection threshold, inside the border the detector uses, independent of
            ``K``. ``None`` for a detector that has no dense score map; the interest map is then
            drawn from the kept keypoints alone.
    """

    keypoints: Tensor
    scores: Tensor
    descriptors: Tensor
    interest: Tensor | None = None


def teacher_size(height: int, width: int, resize: float | int | None) -> tuple[int, int]:
    """Size ``(h, w)`` the teacher runs at.

    Args:
        height, width: input size.
        resize: ``None`` keeps the input size; a ``float`` is a scale factor; an ``int`` is the
            length of the long side in pixels (aspect ratio kept). YAML keeps ``0.5`` and ``640``
            apart by type, which is why one knob can hold both.
    """
    if resize is None:
        return height, width
    scale = resize / max(height, width) if isinstance(resize, int) else float(resize)
    return max(1, round(height * scale)), max(1, round(width * scale))


class Teacher(nn.Module):
    """Frozen detector + matcher called as ``teacher(left, right)``.

    Frozen means: every parameter has ``requires_grad=False``, the module is always in eval mode
    (``train()`` is a no-op, so Lightning putting the LightningModule in training mode cannot
    switch on BatchNorm statistics updates), the forward runs under ``torch.no_grad()`` with
    autocast off, in float32 (in float64 after ``.double()``, for a reference; an input of
    another dtype is cast to the teacher's). ``no_grad`` rather than ``inference_mode``: the keypoints are the
    sampling grid of the student's descriptors, and inference tensors cannot be saved for backward.

    Every image is padded to ``K = max_keypoints`` keypoints (not to the batch maximum) so the
    shapes are static. Kept keypoints are sorted by decreasing score, the valid ones first. Two
    keypoints that round to the same input pixel keep only the stronger one (before matching).

    The interest map ``M`` is the detector's map before NMS (``LocalFeatures.interest``),
    brought to input pixels by nearest-pixel-centre resampling, united with the pixels of the
    kept keypoints. The union is there because a keypoint can sit on a pixel below the
    threshold: ALIKED refines its maxima to sub-pixel positions (up to its NMS radius away) and
    keeps the maxima above the mean score on an image that has none above the threshold; the
    keypoints are filtered from M, so M contains them. On the Motorcycle pair 99.9 % of ALIKED's
    keypoint pixels are in the thresholded map already (``tests/test_teachers.py``).

    Args:
        max_keypoints: ``K``, the most keypoints kept per image.
        input_mode: ``"rgb"`` or ``"gray"`` (ITU-R 601 luma, repeated to 3 channels for a
            detector that takes RGB).
        resize: resolution of the teacher's input, see ``teacher_size``; keypoints are mapped
            back to input pixels.
        cache: the teacher cache's folder (``teacher.cache``) or ``None``, and
        cache_keypoints: the ``K`` of its stored pairs. The teacher itself ignores both: the
            data path reads the cache (``icg_lightning.teacher_cache``); they are arguments so
            that a teacher config, cache options included, still instantiates.

    Class attributes for subclasses:
        in_channels: channels the detector takes (1 forces ``input_mode="gray"``).
    """

    in_channels: int = 3

    def __init__(
        self,
        max_keypoints: int = 512,
        input_mode: str = "rgb",
        resize: float | int | None = None,
        cache: str | None = None,
        cache_keypoints: int = 2048,
    ) -> None:
        super().__init__()
        if max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1, got {max_keypoints}")
        if input_mode not in INPUT_MODES:
            raise ValueError(f"input_mode must be one of {INPUT_MODES}, got {input_mode!r}")
        if self.in_channels == 1 and input_mode != "gray":
            raise ValueError(f"{type(self).__name__} takes grayscale input: set input_mode='gray'")
        if resize is not None and (isinstance(resize, bool) or not resize > 0):
            raise ValueError(
                f"resize must be null, a scale factor > 0 or a long side in px: {resize}"
            )
        self.max_keypoints = int(max_keypoints)
        self.input_mode = input_mode
        self.resize = resize
        self.cache, self.cache_keypoints = cache, int(cache_keypoints)

    # ------------------------------------------------------------------ subclass hooks
    def detect(self, images: Tensor) -> list[LocalFeatures]:
        """Detect and describe keypoints; ``images`` ``[N,in_channels,h,w]`` in ``[0,1]``."""
        raise NotImplementedError

    def match(self, feats0: LocalFeatures, feats1: LocalFeatures, size: tuple[int, int]) -> Tensor:
        """Assignment probabilities ``[m+1,n+1]`` of one pair (``m, n >= 1``), dustbins last.

        ``size`` is the teacher-resolution ``(h, w)`` of both images.
        """
        raise NotImplementedError

    def match_pairs(
        self, pairs: list[tuple[LocalFeatures, LocalFeatures]], size: tuple[int, int]
    ) -> list[Tensor]:
        """``match`` of several pairs (each ``m, n >= 1``); a teacher that can run the pairs of
        a batch together overrides this, with the same result as one ``match`` per pair."""
        return [self.match(f0, f1, size) for f0, f1 in pairs]

    # ------------------------------------------------------------------ frozen behaviour
    def freeze(self) -> Teacher:
        """Turn off gradients and training mode; subclasses call it after loading weights."""
        self.requires_grad_(False)
        return super().train(False)

    def train(self, mode: bool = True) -> Teacher:
        """Stay in eval mode whatever ``mode`` is: the teacher is a fixed function."""
        return super().train(False)

    # ------------------------------------------------------------------ forward
    def prepare(self, images: Tensor) -> Tensor:
        """``[N,3,H,W]`` in ``[0,1]`` -> the detector's input ``[N,in_channels,h,w]``."""
        h, w = teacher_size(images.shape[-2], images.shape[-1], self.resize)
        if (h, w) != tuple(images.shape[-2:]):
            # antialias: a plain bilinear downscale aliases fine texture into fake corners.
            images = F.interpolate(images, size=(h, w), mode="bilinear", antialias=True)
            images = images.clamp(0.0, 1.0)
        if self.input_mode == "gray":
            luma = images.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
            images = (images * luma).sum(1, keepdim=True)
            images = images.expand(-1, self.in_channels, -1, -1)
        return images.contiguous()

    def forward(self, left: Tensor, right: Tensor) -> dict[str, Tensor]:
        """Run the teacher on a batch of pairs.

        Args:
            left, right: ``[B,3,H,W]`` RGB in ``[0,1]``.

        Returns:
            ``keypoints_l/r`` ``[B,K,2]`` (x, y) input pixels (0 on padding), ``kp_mask_l/r``
            ``[B,K]`` bool, ``scores_l/r`` ``[B,K]`` (0 on padding), ``interest_l/r``
            ``[B,1,H,W]`` (the pre-NMS interest map, see the class docstring; 1 at every rounded
            kept keypoint), ``assignment`` ``[B,K+1,K+1]``:
            the matcher's probabilities, dustbin last row/column, 0 on padded rows/columns and
            in the dustbin-dustbin corner (it belongs to no keypoint).
        """
        if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(
                f"teacher expects left/right [B,3,H,W] of equal shape, got "
                f"{tuple(left.shape)} and {tuple(right.shape)}"
            )
        b, _, height, width = left.shape
        with torch.no_grad(), torch.autocast(left.device.type, enabled=False):
            # the teacher's own dtype: float32 as built, float64 after `.double()` (a reference)
            param = next(self.parameters(), None)
            dtype = torch.float32 if param is None else param.dtype
            images = self.prepare(torch.cat([left, right]).to(dtype))
            size = (images.shape[-2], images.shape[-1])
            # float32 whatever the input's dtype: a bfloat16 scale (1.9902 -> 1.9922) moves
            # keypoints by about 1 px at the right border of a full frame.
            scale = torch.tensor([width / size[1], height / size[0]], device=left.device)
            feats = [self.select(f, scale, height, width) for f in self.detect(images)]
            out = self.pack(feats[:b], "l", scale, height, width)
            out.update(self.pack(feats[b:], "r", scale, height, width))
            pairs = list(zip(feats[:b], feats[b:]))
            matched = [i for i, (f0, f1) in enumerate(pairs) if len(f0.scores) and len(f1.scores)]
            probs = dict(zip(matched, self.match_pairs([pairs[i] for i in matched], size)))
            out["assignment"] = torch.stack(
                [self.pad_assignment(f0, f1, probs.get(i)) for i, (f0, f1) in enumerate(pairs)]
            )
        return out

    def select(self, feats: LocalFeatures, scale: Tensor, height: int, width: int) -> LocalFeatures:
        """Sort by score, keep one keypoint per input pixel, cap at ``K``.

        Keypoints stay in teacher pixels (the matcher needs them there); ``scale`` ``[2]`` maps
        them to input pixels to decide which pixel each one marks.
        """
        order = feats.scores.argsort(descending=True, stable=True)
        # reshape: an empty detection may come back as a [0] tensor
        kpts, scores = feats.keypoints.reshape(-1, 2)[order], feats.scores[order]
        desc = feats.descriptors[order]
        col, row = self.input_pixels(kpts, scale, height, width).unbind(-1)
        pixel = row * width + col
        # First occurrence (= highest score) of each pixel index in the sorted order.
        unique, inverse = torch.unique(pixel, return_inverse=True)
        position = torch.arange(len(pixel), device=pixel.device)
        first = torch.full_like(unique, len(pixel)).scatter_reduce(0, inverse, position, "amin")
        keep = first.sort().values[: self.max_keypoints]
        return LocalFeatures(kpts[keep], scores[keep], desc[keep], feats.interest)

    @staticmethod
    def to_input(kpts: Tensor, scale: Tensor) -> Tensor:
        """Teacher pixels -> input pixels, pixel centres at integers in both grids."""
        return (kpts + 0.5) * scale - 0.5

    def input_pixels(self, kpts: Tensor, scale: Tensor, height: int, width: int) -> Tensor:
        """Nearest input pixel ``[N,2]`` (col, row) long of teacher-pixel keypoints."""
        xy = self.to_input(kpts, scale).round().long()
        return torch.stack([xy[:, 0].clamp(0, width - 1), xy[:, 1].clamp(0, height - 1)], -1)

    def pack(
        self, feats: list[LocalFeatures], side: str, scale: Tensor, height: int, width: int
    ) -> dict[str, Tensor]:
        """Pad one view's keypoints to ``K`` and draw its interest map."""
        k, b = self.max_keypoints, len(feats)
        device = feats[0].keypoints.device
        kpts = torch.zeros(b, k, 2, device=device)
        mask = torch.zeros(b, k, dtype=torch.bool, device=device)
        scores = torch.zeros(b, k, device=device)
        interest = torch.zeros(b, 1, height, width, device=device)
        for i, f in enumerate(feats):
            n = len(f.scores)
            kpts[i, :n] = self.to_input(f.keypoints.float(), scale)
            kpts[i, :n, 0].clamp_(0, width - 1)
            kpts[i, :n, 1].clamp_(0, height - 1)
            mask[i, :n] = True
            scores[i, :n] = f.scores.float()
            if f.interest is not None:
                interest[i, 0] = self.interest_to_input(f.interest, height, width)
            col, row = self.input_pixels(f.keypoints.float(), scale, height, width).unbind(-1)
            interest[i, 0, row, col] = 1.0
        return {
            f"keypoints_{side}": kpts,
            f"kp_mask_{side}": mask,
            f"scores_{side}": scores,
            f"interest_{side}": interest,
        }

    @staticmethod
    def interest_to_input(interest: Tensor, height: int, width: int) -> Tensor:
        """A teacher-resolution ``[h,w]`` map -> ``[height,width]`` float 0/1 in input pixels.

        Nearest pixel centre (``nearest-exact``), the mapping ``to_input`` uses for keypoints.
        """
        if tuple(interest.shape) == (height, width):
            return interest.float()
        resized = F.interpolate(
            interest[None, None].float(), size=(height, width), mode="nearest-exact"
        )
        return resized[0, 0]

    def pad_assignment(
        self, feats0: LocalFeatures, feats1: LocalFeatures, probs: Tensor | None
    ) -> Tensor:
        """``[K+1,K+1]`` assignment of one pair from the matcher's ``probs`` ``[m+1,n+1]``;
        ``None`` for a pair with an image without keypoints, which matches nothing."""
        k, m, n = self.max_keypoints, len(feats0.scores), len(feats1.scores)
        out = torch.zeros(k + 1, k + 1, device=feats0.scores.device)
        if probs is None:
            out[:m, k] = 1.0
            out[k, :n] = 1.0
            return out
        probs = probs.float()
        out[:m, :n] = probs[:m, :n]
        out[:m, k] = probs[:m, n]
        out[k, :n] = probs[m, :n]
        return out
