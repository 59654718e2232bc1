"""StereoLitModule: wires a stereo network, the frozen teacher and the ICG heads; logs.

Everything that computes lives elsewhere: the network and its disparity loss in ``models/``, the
teacher in ``teachers/``, the ICG decoders and losses in ``icg/``, the metrics in ``metrics.py``.
This module only decides what runs when:

* training: ``net.features`` -> ``net.decode`` -> ``net.disparity_loss``; when an ICG term needs
  it, the teacher runs on the same (augmented) pair and the ICG heads read the unary features;
  ``L_total = L_disp + sum_k lambda_k L_k`` (paper eq. 4);
* validation / test / predict: ``net`` alone on replicate-padded inputs, so inference costs
  exactly what the baseline costs. Under DDP the metrics count each sample once: the samples
  the distributed sampler repeats to pad the ranks are dropped by dataset index
  (:meth:`_sample_index`, :class:`~icg_lightning.metrics.DisparityMetrics`), so several
  processes give the single-process figures.

The teacher is frozen and deliberately *not* a registered submodule: it is never in the
optimizer, never in ``state_dict()`` (so not in checkpoints), and not wrapped by DDP. It is moved
to the module's device lazily.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import IterableDataset

from icg_lightning.checkpoints import heads_state_dict
from icg_lightning.data.datamodule import use_rank_loader_state
from icg_lightning.icg.assignment import autocast_off, full_precision
from icg_lightning.icg.losses import mutual_matches
from icg_lightning.icg.matching import left_occlusion
from icg_lightning.metrics import DisparityMetrics
from icg_lightning.models import unary_features
from icg_lightning.padding import pad_to_multiple, unpad
from icg_lightning.viz import disparity_image, error_image, interest_image, matches_image

log = logging.getLogger(__name__)

__all__ = ["StereoLitModule", "loader_batch_indices"]


def loader_batch_indices(loader: Any) -> list[list[int]] | None:
    """The dataset indices of the batches a loader yields, in order; ``None`` when unknown.

    Read from the loader's batch sampler, the object that decides which samples each batch
    holds (under DDP: Lightning's ``DistributedSampler`` for this rank, padding included). The
    eval samplers are deterministic (no shuffling; a shuffled ``DistributedSampler`` draws
    from ``seed + epoch``), so replaying the batch sampler gives the loader's batches. Unknown:
    no batch sampler (``batch_size=None``) or an iterable dataset.

    Args:
        loader: a ``torch.utils.data.DataLoader`` (anything else: ``None``).

    Returns:
        ``batches[i]`` is the list of dataset indices of batch ``i``.
    """
    batch_sampler = getattr(loader, "batch_sampler", None)
    if batch_sampler is None or isinstance(getattr(loader, "dataset", None), IterableDataset):
        return None
    return [[int(i) for i in batch] for batch in batch_sampler]


class StereoLitModule(pl.LightningModule):
    """Train / evaluate a stereo network with optional ICG distillation.

    Args:
        net: the stereo network (model contract in ``docs/contracts.md``).
        teacher: frozen detector + matcher, or ``None`` (``icg=none`` sets it so; ``teacher=none``).
            Kept as given: it runs only when an ICG term needs it.
        icg: the ICG heads, a module or a partial taking ``feature_channels`` and
            ``feature_stride``; ``None`` for baseline training (``icg=none``).
        optimizer: partial ``torch.optim`` constructor (Hydra ``_partial_: true``).
        scheduler: partial LR scheduler constructor or ``None``. ``OneCycleLR`` without
            ``total_steps`` gets ``trainer.estimated_stepping_batches``.
        scheduler_interval: ``"epoch"`` or ``"step"``.
        eval_max_disp: metrics are computed on ``valid & gt < eval_max_disp``.
        eval_reduction: how per-image metrics become a set's
            (:data:`~icg_lightning.metrics.REDUCTIONS`; ``protocol.reduction``).
        eval_min_valid_share: images with fewer evaluated pixels than this share of their
            ground truth are skipped (``protocol.min_valid_share``; GwcNet's SceneFlow test:
            0.1; :func:`~icg_lightning.metrics.per_image_metrics`).
        eval_pad_multiple: validation/test inputs are padded to this multiple (replicate).
        image_log_every_n_steps: TensorBoard pictures every N training steps (0: never).
        grad_ratio_every_n_steps: every N training steps, log for each enabled ICG term the
            norm of its weighted gradient on the unary features over that of ``L_disp``
            (``train/grad_ratio_<term>``; see :meth:`gradient_ratios`). 0: never.
        stream_record_batches: how many training batches :meth:`record_stream` keeps (the
            run's ``data_stream.json``).
    """

    def __init__(
        self,
        net: nn.Module,
        teacher: nn.Module | None = None,
        icg: nn.Module | Callable[..., nn.Module] | None = None,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        scheduler_interval: str = "epoch",
        eval_max_disp: float = 192,
        eval_reduction: str = "per_image",
        eval_pad_multiple: int = 32,
        eval_min_valid_share: float = 0.0,
        image_log_every_n_steps: int = 200,
        grad_ratio_every_n_steps: int = 50,
        stream_record_batches: int = 3,
    ) -> None:
        super().__init__()
        self.net = net
        if icg is not None and not isinstance(icg, nn.Module):
            icg = icg(feature_channels=net.feature_channels, feature_stride=net.feature_stride)
        self.icg = icg
        if self.icg is not None and self.icg.needs_teacher and teacher is None:
            raise ValueError(
                "the ICG losses need a teacher, but teacher=none: choose a teacher "
                "(e.g. teacher=aliked_lightglue) or icg=none"
            )
        # A list hides the teacher from nn.Module registration (optimizer, state_dict, DDP).
        self._teacher = [teacher] if teacher is not None else []
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        if scheduler_interval not in ("epoch", "step"):
            raise ValueError(
                f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}"
            )
        self.scheduler_interval = scheduler_interval
        self.eval_max_disp = eval_max_disp
        self.eval_reduction = eval_reduction
        self.eval_pad_multiple = eval_pad_multiple
        self.eval_min_valid_share = eval_min_valid_share
        self.image_log_every_n_steps = image_log_every_n_steps
        if grad_ratio_every_n_steps < 0:
            raise ValueError(
                f"grad_ratio_every_n_steps must be >= 0, got {grad_ratio_every_n_steps}"
            )
        self.grad_ratio_every_n_steps = grad_ratio_every_n_steps
        # The resolved model config, stored in checkpoints so eval/export rebuild the bare net.
        self.model_config: dict | None = None
        # The resolved ICG and teacher configs, stored too: `eval` draws what the heads learned.
        self.icg_config: dict | None = None
        self.teacher_config: dict | None = None
        # The first training batches' sample ids and crop offsets: a fingerprint of the data
        # stream, so runs that claim to be paired can prove it (icg_lightning.study).
        self.stream_record: list[dict[str, Any]] = []
        self.stream_record_batches = int(stream_record_batches)
        # one metric per eval loader (and per pixel subset at test), created on first use
        self.val_metrics = nn.ModuleDict()
        self.test_metrics = nn.ModuleDict()
        # (stage, dataloader_idx) -> loader_batch_indices(loader), filled once per eval epoch
        self._eval_batches: dict[tuple[str, int], list[list[int]] | None] = {}

    # ------------------------------------------------------------------ teacher
    @property
    def teacher(self) -> nn.Module | None:
        return self._teacher[0] if self._teacher else None

    def attach_icg(self, icg: nn.Module | None, teacher: nn.Module | None) -> None:
        """Give an evaluation module trained heads and their teacher, on its device (``eval``
        draws what the heads learned after the metrics, which never need them)."""
        if icg is not None and icg.needs_teacher and teacher is None:
            raise ValueError("ICG heads that read a teacher need one")
        self.icg = None if icg is None else icg.to(self.device).eval()
        self._teacher = [] if teacher is None else [teacher.to(self.device)]

    def run_teacher(self, left: Tensor, right: Tensor) -> dict[str, Tensor]:
        """The frozen teacher's outputs for a batch (the teacher contract, ``teachers/base.py``).

        The teacher runs under ``torch.inference_mode``: its several thousand small operations
        per call skip autograd's view and version bookkeeping, which ``no_grad`` still does.
        The same values bit for bit; on the bench's batch (2 CPU threads, AMD EPYC, 40 calls
        each in turn, four processes) round by round 0.966 / 0.977 / 0.992 / 0.998 of the time
        under ``no_grad`` (medians 219-290 against 222-306 ms): a small gain. Tensors made
        under inference mode cannot be saved for a backward pass, and the ICG losses multiply
        the teacher's targets with the student's outputs, so the outputs are cloned into
        ordinary tensors (about 5 MB at the default: 0.16 ms).
        """
        teacher = self.teacher
        if next(teacher.parameters(), torch.empty(0)).device != left.device:
            # Outside inference mode (a stand-alone `trainer.validate` runs its steps inside it):
            # parameters moved there would become inference tensors for good.
            with torch.inference_mode(False):
                teacher.to(left.device)
        with torch.inference_mode():
            out = teacher(left, right)
        return {k: v.clone() if isinstance(v, Tensor) else v for k, v in out.items()}

    # ------------------------------------------------------------------ training
    def compute_losses(
        self, batch: dict[str, Any]
    ) -> tuple[dict[str, Tensor], dict[str, Any], dict]:
        """All loss terms of one batch.

        Returns:
            ``(losses, stats, out)``: ``losses`` has ``total``, ``disp`` and each enabled ICG term
            (unweighted); ``stats`` the ICG heads' detached counters; ``out`` the network output
            plus ``unary_l`` / ``unary_r``, the unary features ``[B,C,H/4,W/4]`` the heads read
            (for :meth:`gradient_ratios`), and with ICG ``teacher``, the teacher's output.
        """
        left, right = batch["left"], batch["right"]
        feats_l, feats_r = self.net.features(left, right)
        out = dict(self.net.decode(feats_l, feats_r, left, right))
        # In float32 under mixed precision, like the ICG losses (icg/assignment.py); in float32
        # the predictions pass unchanged (the same tensors).
        with autocast_off(left):
            decoded = {k: _full_precision(v) for k, v in out.items()}
            losses = {"disp": self.net.disparity_loss(decoded, batch["disp"], batch["valid"])}
        out["unary_l"], out["unary_r"] = unary_features(feats_l), unary_features(feats_r)
        total = losses["disp"]
        stats: dict[str, Any] = {}
        if self.icg is not None:
            teacher_out = None
            if "teacher" in batch:  # teacher.cache: the loader brought it (teacher_cache.py)
                teacher_out = batch["teacher"]
            elif self.icg.needs_teacher:
                teacher_out = self.run_teacher(left, right)
            icg_losses, stats = self.icg(out["unary_l"], out["unary_r"], teacher_out, batch)
            out["teacher"] = teacher_out
            for name, value in icg_losses.items():
                losses[name] = value
                total = total + self.icg.weights[name] * value
        losses["total"] = total
        return losses, stats, out

    def gradient_ratios(
        self, losses: dict[str, Tensor], out: dict[str, Tensor]
    ) -> dict[str, Tensor]:
        """``||d(lambda_k L_k)/dF|| / ||dL_disp/dF||`` for each enabled ICG term ``k``.

        ``F`` is the pair of unary features (left and right together, one norm). Each gradient
        is a ``torch.autograd.grad`` on the features with the graph kept, so it backpropagates
        only from the loss to ``F`` (the heads for an ICG term, the cost volume and aggregation
        for ``L_disp``) and never through the backbone: no second full backward. The ratio says
        how hard each term pulls on the shared features compared with the disparity loss, the
        quantity the loss weights balance.

        Returns:
            ``{"grad_ratio_<term>": 0-dim tensor}`` (empty without ICG terms).
        """
        if self.icg is None or not self.icg.weights:
            return {}
        features = [out["unary_l"], out["unary_r"]]

        device_type = features[0].device.type

        def norm(loss: Tensor) -> Tensor:
            # outside autocast, as Lightning's own backward runs: a backward started inside
            # the training step's autocast could run the float32 regions' products in bf16
            with torch.autocast(device_type, enabled=False):
                grads = torch.autograd.grad(loss, features, retain_graph=True, allow_unused=True)
            squares = [g.float().pow(2).sum() for g in grads if g is not None]
            return torch.stack(squares).sum().sqrt() if squares else loss.new_zeros(())

        reference = norm(losses["disp"]).clamp(min=torch.finfo(torch.float32).tiny)
        return {
            f"grad_ratio_{name}": (norm(weight * losses[name]) / reference).detach()
            for name, weight in self.icg.weights.items()
            if name in losses
        }

    def log_at_this_step(self, metrics: dict[str, float]) -> None:
        """Write ``metrics`` to the loggers once, labelled with this step.

        For values computed every n steps (the gradient ratios): ``self.log`` writes per-step
        values only every ``log_every_n_steps`` and writes a key's last value again at each
        later write of the epoch, so a ratio computed every 50 steps with logs every 25 came out
        at steps 24 and 49, under steps it was not computed at, and not at all in epochs
        shorter than the gap. Loggers write on rank 0 only (Lightning's ``rank_zero_only``).
        """
        for logger in self.loggers:
            logger.log_metrics(metrics, step=int(self.global_step))

    def record_stream(self, batch: dict[str, Any]) -> None:
        """Keep the step, sample ids and crop offsets of the first training batches.

        A crop that writes no offsets (IGEV's augmenters crop after a resize, where a (top,
        left) names no stored pixel) is recorded by its samples' ``meta["geometry"]``
        (``[B, 2, 4]``, :mod:`~icg_lightning.data.geometry`) instead, so that different draws
        give different records. A batch with offsets keeps the record it always had.
        """
        meta = batch.get("meta") or {}
        if len(self.stream_record) >= self.stream_record_batches or "id" not in meta:
            return
        crop = meta.get("crop")
        record = {
            "step": int(self.global_step),
            "id": [str(i) for i in meta["id"]],
            "crop": crop.tolist() if isinstance(crop, Tensor) else None,
        }
        geometry = meta.get("geometry")
        if record["crop"] is None and isinstance(geometry, Tensor):
            record["geometry"] = geometry.tolist()
        self.stream_record.append(record)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        self.record_stream(batch)
        losses, stats, out = self.compute_losses(batch)
        bs = batch["left"].shape[0]
        every = self.grad_ratio_every_n_steps
        if every and self.global_step % every == 0 and torch.is_grad_enabled():
            ratios = self.gradient_ratios(losses, out)
            self.log_at_this_step({f"train/{k}": float(v) for k, v in ratios.items()})
        for name, value in losses.items():
            self.log(f"train/loss_{name}", value.detach(), prog_bar=name == "total", batch_size=bs)
        for name, value in stats.items():
            self.log(f"train/{name}", torch.as_tensor(value, dtype=torch.float32), batch_size=bs)
        with torch.no_grad():
            mask = batch["valid"] & (batch["disp"] < self.net.max_disp)
            epe = (out["disp"] - batch["disp"]).abs()[mask].mean()
        self.log("train/epe", epe, prog_bar=True, batch_size=bs)
        every = self.image_log_every_n_steps
        if every and self.global_step % every == 0:
            self._log_images("train", batch, out["disp"].detach(), out)
        return losses["total"]

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def predict_disparity(self, left: Tensor, right: Tensor) -> Tensor:
        """The bare network on padded inputs; ``[B,1,H,W]`` at the input size, float32 (a
        bfloat16 prediction under mixed precision is cast up before the metrics)."""
        padded_l, pads = pad_to_multiple(left, self.eval_pad_multiple)
        padded_r, _ = pad_to_multiple(right, self.eval_pad_multiple)
        return full_precision(unpad(self.net(padded_l, padded_r)["disp"], pads))

    def _loader_names(self, stage: str) -> list[str] | None:
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer else None
        try:
            return list(getattr(datamodule, f"{stage}_names"))
        except (AttributeError, RuntimeError, TypeError, ValueError):
            return None

    def _metric(self, store: nn.ModuleDict, key: str) -> DisparityMetrics:
        if key not in store:
            store[key] = DisparityMetrics(
                max_disp=self.eval_max_disp,
                reduction=self.eval_reduction,
                min_valid_share=self.eval_min_valid_share,
            ).to(self.device)
        return store[key]

    def _eval_loader(self, stage: str, dataloader_idx: int) -> Any:
        """The loader (as Lightning prepared it, distributed sampler included) of an eval batch."""
        loaders = self.trainer.val_dataloaders if stage == "val" else self.trainer.test_dataloaders
        if isinstance(loaders, Mapping):
            loaders = list(loaders.values())
        if isinstance(loaders, (list, tuple)):
            return loaders[dataloader_idx] if dataloader_idx < len(loaders) else None
        return loaders if dataloader_idx == 0 else None

    def _sample_index(
        self, stage: str, batch: dict[str, Any], batch_idx: int, dataloader_idx: int
    ) -> Tensor | None:
        """``[B]`` dataset indices of the batch's samples, or ``None`` when unknown.

        The metrics count a sample once per index, which drops the samples that the
        distributed sampler repeats to pad the ranks (see :class:`DisparityMetrics`).
        """
        if self._trainer is None:  # called by hand, outside a Trainer: nothing is repeated
            return None
        key = (stage, dataloader_idx)
        if key not in self._eval_batches:
            batches = loader_batch_indices(self._eval_loader(stage, dataloader_idx))
            self._eval_batches[key] = batches
            if batches is None:
                self._warn_unknown_index(stage, dataloader_idx, "the loader has no batch sampler")
        batches = self._eval_batches[key]
        if batches is None:
            return None
        size = batch["left"].shape[0]
        if batch_idx >= len(batches) or len(batches[batch_idx]) != size:
            self._eval_batches[key] = None  # the replayed order is wrong: stop using it
            self._warn_unknown_index(
                stage, dataloader_idx, f"its batch sampler disagrees with batch {batch_idx}"
            )
            return None
        return torch.tensor(batches[batch_idx], dtype=torch.long, device=self.device)

    def _warn_unknown_index(self, stage: str, dataloader_idx: int, why: str) -> None:
        if self.trainer.world_size > 1:
            log.warning(
                "%s loader %d: %s, so the samples' dataset indices are unknown and the samples "
                "the distributed sampler repeats count twice in the metrics",
                stage,
                dataloader_idx,
                why,
            )

    def _forget_eval_batches(self, stage: str) -> None:
        # a new epoch may rebuild the loaders or reshuffle a shuffled sampler
        for key in [k for k in self._eval_batches if k[0] == stage]:
            del self._eval_batches[key]

    def on_validation_epoch_start(self) -> None:
        self._forget_eval_batches("val")

    def validation_step(
        self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0
    ) -> None:
        pred = self.predict_disparity(batch["left"], batch["right"])
        index = self._sample_index("val", batch, batch_idx, dataloader_idx)
        self._metric(self.val_metrics, str(dataloader_idx)).update(
            pred, batch["disp"], batch["valid"], index
        )
        if batch_idx == 0 and dataloader_idx == 0:
            self._log_images("val", batch, pred)

    def on_validation_epoch_end(self) -> None:
        self._log_epoch_metrics("val", self.val_metrics)

    def _test_masks(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """The pixel sets of the paper's tables: all, non-occluded, occluded (the occlusion rule
        of the GT matches, :func:`~icg_lightning.icg.matching.left_occlusion`)."""
        valid = batch["valid"]
        masks = {"all": valid}
        occ = left_occlusion(batch)
        if occ is not None:
            masks["noc"] = valid & ~occ
            masks["occ"] = valid & occ
        return masks

    def on_test_epoch_start(self) -> None:
        self._forget_eval_batches("test")

    def test_step(self, batch: dict[str, Any], batch_idx: int, dataloader_idx: int = 0) -> None:
        pred = self.predict_disparity(batch["left"], batch["right"])
        index = self._sample_index("test", batch, batch_idx, dataloader_idx)
        # GwcNet's share rule (eval_min_valid_share) keeps or skips an image by all its ground
        # truth, so the noc / occ splits evaluate the images that the whole-image figure does.
        for split, mask in self._test_masks(batch).items():
            key = f"{dataloader_idx}_{split}"
            self._metric(self.test_metrics, key).update(
                pred, batch["disp"], mask, index, rule_valid=batch["valid"]
            )

    def on_test_epoch_end(self) -> None:
        self._log_epoch_metrics("test", self.test_metrics)

    def _log_epoch_metrics(self, stage: str, store: nn.ModuleDict) -> None:
        """Log ``<stage>[_<split>]/<metric>``; with several loaders also per loader name.

        With several loaders (e.g. KITTI 2012 and 2015 of ``kitti_mix``) the un-named value is the
        mean over the loaders, so ``val/epe`` stays the metric a checkpoint monitors.

        Under DDP every rank computes the same values (``compute()`` gathers all ranks' images);
        they are logged with ``sync_dist=True, reduce_fx="max"``, which returns that value
        unchanged (a mean could round it) and tells Lightning the value is already global.
        """
        names = self._loader_names(stage)
        synced = {"sync_dist": True, "reduce_fx": "max"}
        per_split: dict[str, list[dict[str, Tensor]]] = {}
        for key, metric in store.items():
            if metric.update_count == 0:
                continue
            idx, _, split = key.partition("_")
            prefix = stage if split in ("", "all") else f"{stage}_{split}"
            values = metric.compute()
            metric.reset()
            per_split.setdefault(prefix, []).append(values)
            if names is not None and len(names) > 1:
                for name, value in values.items():
                    self.log(f"{prefix}/{names[int(idx)]}/{name}", value, **synced)
        for prefix, all_values in per_split.items():
            for name in all_values[0]:
                mean = torch.stack([v[name] for v in all_values]).mean()
                prog_bar = prefix == "val" and name == "epe"
                self.log(f"{prefix}/{name}", mean, prog_bar=prog_bar, **synced)

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        return self.predict_disparity(batch["left"], batch["right"])

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        if self.optimizer_factory is None:
            raise ValueError("no optimizer configured (cfg.optim.optimizer)")
        # The teacher is not registered, so parameters() is the network plus the ICG heads.
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer = self.optimizer_factory(params=params)
        if optimizer.defaults.get("fused") and self._clips_under_mixed_precision():
            # Lightning refuses to clip the gradients of a fused optimizer under 16-/bf16-mixed
            # (such an optimizer would unscale them itself): the per-tensor loop, same values.
            log.info("gradient clipping under mixed precision: the optimizer runs unfused")
            optimizer = self.optimizer_factory(params=params, fused=False)
        lr = optimizer.param_groups[0]["lr"]
        if not lr > 0:
            raise ValueError(f"the learning rate must be > 0, got {lr} (optim.lr)")
        if self.scheduler_factory is None:
            return optimizer
        factory = self.scheduler_factory
        keywords = getattr(factory, "keywords", {})
        if getattr(factory, "func", None) is torch.optim.lr_scheduler.OneCycleLR:
            # OneCycleLR overwrites the optimizer's lr with its own schedule: two values would
            # mean one of them is silently ignored, so they must be one.
            peak = keywords.get("max_lr", lr)
            if peak != lr:
                raise ValueError(
                    f"optim.scheduler.max_lr={peak} disagrees with optim.optimizer.lr={lr}: the "
                    f"one-cycle peak is the learning rate; set optim.lr instead of either"
                )
        if getattr(factory, "func", None) is torch.optim.lr_scheduler.OneCycleLR and not (
            "total_steps" in keywords or "epochs" in keywords
        ):
            # OneCycleLR divides by its warm-up length (pct_start * total_steps - 1): very short
            # runs (fast_dev_run, smoke tests) get the shortest schedule that is well defined.
            pct_start = keywords.get("pct_start", 0.3)
            shortest = math.ceil(2.0 / pct_start) + 1
            total_steps = max(int(self.trainer.estimated_stepping_batches), shortest)
            scheduler = factory(optimizer, total_steps=total_steps)
        else:
            scheduler = factory(optimizer)
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": self.scheduler_interval},
        }

    def configure_gradient_clipping(
        self,
        optimizer: torch.optim.Optimizer,
        gradient_clip_val: float | None = None,
        gradient_clip_algorithm: str | None = None,
    ) -> None:
        """Clip the network's gradients as its own recipe does, and the ICG heads' apart.

        IGEV clips the norm of ``model.parameters()`` to 1.0. Lightning's default clips every
        parameter of the optimizer together, the heads included: their gradients (norm 14-26
        against the network's 88-91 on ``igev_cpu``, measured by a review) then shrank the
        network's update below the baseline's. The paper is silent; here the network is
        clipped as the baseline is, and the heads, which the baseline lacks, by the same
        value on their own. Gradients are unscaled here (Lightning unscales 16-mixed first).
        """
        if not gradient_clip_val:
            return
        algorithm = gradient_clip_algorithm or "norm"
        groups = [self.net] + ([self.icg] if self.icg is not None else [])
        for group in groups:
            params = [p for p in group.parameters() if p.grad is not None]
            if not params:
                continue
            if algorithm == "norm":
                torch.nn.utils.clip_grad_norm_(params, float(gradient_clip_val))
            elif algorithm == "value":
                torch.nn.utils.clip_grad_value_(params, float(gradient_clip_val))
            else:
                raise ValueError(
                    f"gradient_clip_algorithm must be norm or value, got {algorithm!r}"
                )

    def _clips_under_mixed_precision(self) -> bool:
        """Whether the attached trainer clips gradients with a mixed-precision plugin."""
        trainer = self._trainer
        if trainer is None or not trainer.gradient_clip_val:
            return False
        return "mixed" in str(trainer.precision)

    # ------------------------------------------------------------------ checkpoints & logging
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        for key in ("model_config", "icg_config", "teacher_config"):
            if getattr(self, key) is not None:
                checkpoint[key] = getattr(self, key)
        # a resumed run keeps the fingerprint of the stream from its first step
        checkpoint["stream_record"] = list(self.stream_record)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.model_config = checkpoint.get("model_config", self.model_config)
        # Heads saved before a rename (``qkv_q`` -> ``to_q``): Lightning loads the state dict
        # strictly right after this hook, so the keys take their current names here.
        state = checkpoint.get("state_dict") or {}
        heads = heads_state_dict(state)
        for key in [k for k in state if k.startswith("icg.")]:
            del state[key]
        state.update({f"icg.{k}": v for k, v in heads.items()})
        if self._trainer is not None:  # under DDP: each rank resumes its own loader
            use_rank_loader_state(checkpoint, self.global_rank, self.trainer.world_size)
        self.stream_record = list(checkpoint.get("stream_record", self.stream_record))

    # ------------------------------------------------------------------ pictures
    @torch.no_grad()
    def icg_pictures(
        self,
        batch: Mapping[str, Any],
        index: int = 0,
        out: Mapping[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        """What the ICG heads learned, drawn for sample ``index`` of ``batch``.

        Args:
            batch: a batch with ``left``, ``right`` and, for the matches' GT colours, ``disp``
                and ``valid``.
            index: the sample drawn.
            out: a training step's :meth:`compute_losses` output: its unary features and
                teacher output are reused, so no network runs again (a second training-mode
                forward would update the BatchNorm statistics). ``None`` (validation, ``eval``):
                the network and the teacher run on the sample, cropped to the largest top-left
                window whose sides are multiples of ``eval_pad_multiple`` (the network's stride
                constraint; padding would put keypoints on replicated pixels).

        Returns:
            ``{}`` without ICG heads; else ``interest`` (:func:`~icg_lightning.viz.interest_image`
            of the left view: teacher target | student probability, ``[H,2W,3]``) when the
            intra head exists and ``matches`` (:func:`~icg_lightning.viz.matches_image`,
            ``[2H,W,3]``) when the cross head exists.
        """
        if self.icg is None or not self.icg.needs_teacher:
            return {}
        sample = _one_sample(batch, index)
        if out is not None:
            unary_l, unary_r = out["unary_l"][index : index + 1], out["unary_r"][index : index + 1]
            teacher_out = {
                k: v[index : index + 1] for k, v in out["teacher"].items() if v is not None
            }
        else:
            m = max(self.eval_pad_multiple, 1)
            h, w = sample["left"].shape[-2:]
            h, w = h - h % m, w - w % m
            if h == 0 or w == 0:
                return {}
            sample = {
                k: v[..., :h, :w] if isinstance(v, Tensor) and v.ndim == 4 else v
                for k, v in sample.items()
            }
            feats_l, feats_r = self.net.features(sample["left"], sample["right"])
            unary_l, unary_r = unary_features(feats_l), unary_features(feats_r)
            teacher_out = self.run_teacher(sample["left"], sample["right"])
        seen = self.icg.inspect(unary_l, unary_r, teacher_out, sample)
        pictures: dict[str, np.ndarray] = {}
        if "interest_prob_l" in seen:
            pictures["interest"] = interest_image(
                sample["left"][0], seen["interest_target_l"][0, 0], seen["interest_prob_l"][0, 0]
            )
        if "log_assignment" in seen:
            pictures["matches"] = _draw_matches(sample, seen)
        return pictures

    def _log_images(
        self,
        stage: str,
        batch: dict[str, Any],
        pred: Tensor,
        out: Mapping[str, Any] | None = None,
    ) -> None:
        experiment = getattr(self.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "add_image"):
            return
        for name, picture in self.icg_pictures(batch, 0, out).items():
            experiment.add_image(f"{stage}/{name}", picture, self.global_step, dataformats="HWC")
        gt, valid = batch["disp"][0, 0], batch["valid"][0, 0]
        vmax = float(gt[valid].max()) if valid.any() else float(pred[0].max())
        step = self.global_step
        experiment.add_image(f"{stage}/left", batch["left"][0].clamp(0, 1), step)
        experiment.add_image(
            f"{stage}/gt", disparity_image(gt, vmax, valid), step, dataformats="HWC"
        )
        experiment.add_image(
            f"{stage}/pred", disparity_image(pred[0, 0], vmax), step, dataformats="HWC"
        )
        experiment.add_image(
            f"{stage}/error", error_image(pred[0, 0], gt, valid), step, dataformats="HWC"
        )


def _full_precision(value: Any) -> Any:
    """A network output entry with its half-precision tensors (also inside lists) in float32."""
    if isinstance(value, Tensor):
        return full_precision(value)
    if isinstance(value, (list, tuple)):
        return type(value)(_full_precision(v) for v in value)
    return value


def _one_sample(batch: Mapping[str, Any], index: int) -> dict[str, Any]:
    """Sample ``index`` of a batch as a batch of one: tensors and ``meta`` tensors sliced."""
    sample: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.ndim > 0:
            sample[key] = value[index : index + 1]
        elif key == "meta" and isinstance(value, Mapping):
            sample[key] = {
                k: v[index : index + 1] if isinstance(v, Tensor) and v.ndim > 0 else v
                for k, v in value.items()
            }
        else:
            sample[key] = value
    return sample


def _draw_matches(sample: Mapping[str, Any], seen: Mapping[str, Tensor]) -> np.ndarray:
    """The student's mutual-argmax matches of image 0, coloured by the GT (1 / 0 / -1 status)."""
    mask_l, mask_r = seen["kp_mask_l"][:1], seen["kp_mask_r"][:1]
    best_col, matched = mutual_matches(seen["log_assignment"][:1], mask_l, mask_r)
    real_l, real_r = mask_l[0].nonzero()[:, 0], mask_r[0].nonzero()[:, 0]
    # slot index -> position among the real keypoints (what matches_image indexes)
    rank_r = torch.full((mask_r.shape[1] + 1,), -1, dtype=torch.long)
    rank_r[real_r.cpu()] = torch.arange(len(real_r))
    gt = seen["gt"][0].cpu()
    rows = matched[0].nonzero()[:, 0].cpu()
    cols = best_col[0].cpu()[rows]
    labelled = gt[rows, :].any(dim=1)
    status = torch.where(labelled, gt[rows, cols].long(), torch.full_like(rows, -1))
    rank_l = torch.full((mask_l.shape[1],), -1, dtype=torch.long)
    rank_l[real_l.cpu()] = torch.arange(len(real_l))
    pairs = torch.stack([rank_l[rows], rank_r[cols]], dim=1)
    return matches_image(
        sample["left"][0],
        sample["right"][0],
        seen["keypoints_l"][0][real_l],
        seen["keypoints_r"][0][real_r],
        pairs,
        status,
    )
