"""Disparity metrics: functional first, torchmetrics wrappers for logging.

All metrics are computed on ``valid & (gt < max_disp)`` (and ``gt > 0`` is implied by ``valid``).
The reported number is the *per-image mean*: each metric is computed over the masked pixels of one
image, then averaged over the images (the convention of GwcNet, IGEV-Stereo and OpenStereo). Images
with no evaluable pixel are skipped, not counted as zero. The pooled variant (every pixel of the
dataset weighted equally) is available through ``reduction="pooled"``.

* ``epe``: mean absolute disparity error, pixels.
* ``bad1``, ``bad2``, ``bad3``: percent of pixels with error > 1, 2, 3 px.
* ``d1``: percent of pixels with error > 3 px **and** > 5 % of the ground truth (KITTI's D1).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

__all__ = ["METRIC_NAMES", "disparity_metrics", "per_image_metrics", "DisparityMetrics"]

METRIC_NAMES = ("epe", "bad1", "bad2", "bad3", "d1")


def _as_batch(x: Tensor, name: str) -> Tensor:
    """``[H,W]`` / ``[B,H,W]`` / ``[B,1,H,W]`` -> ``[B,H,W]``."""
    if x.dim() == 2:
        return x[None]
    if x.dim() == 3:
        return x
    if x.dim() == 4 and x.shape[1] == 1:
        return x[:, 0]
    raise ValueError(f"{name}: expected [H,W], [B,H,W] or [B,1,H,W], got shape {tuple(x.shape)}")


def per_image_metrics(
    pred: Tensor, gt: Tensor, valid: Tensor, max_disp: float | None = 192
) -> tuple[dict[str, Tensor], Tensor]:
    """Per-image sums of each metric and the count of evaluated pixels.

    Args:
        pred, gt: ``[B,1,H,W]``, ``[B,H,W]`` or ``[H,W]`` disparities in pixels.
        valid: bool mask of the same shape.
        max_disp: pixels with ``gt >= max_disp`` are excluded; ``None`` keeps all.

    Returns:
        ``(sums, counts)``: ``sums[name]`` is ``[B]`` (error sum for ``epe``, outlier count for
        the others) and ``counts`` is ``[B]`` the number of evaluated pixels.
    """
    pred, gt, valid = _as_batch(pred, "pred"), _as_batch(gt, "gt"), _as_batch(valid, "valid")
    if pred.shape != gt.shape or gt.shape != valid.shape:
        raise ValueError(
            f"shape mismatch: pred {tuple(pred.shape)}, gt {tuple(gt.shape)}, valid {tuple(valid.shape)}"
        )
    pred, gt = pred.float(), gt.float()
    mask = valid.bool() & torch.isfinite(gt)
    if max_disp is not None:
        mask = mask & (gt < max_disp)
    gt_safe = torch.where(mask, gt, torch.zeros_like(gt))
    err = torch.where(mask, (pred - gt_safe).abs(), torch.zeros_like(gt))
    maskf = mask.float()
    sums = {
        "epe": err.sum(dim=(1, 2)),
        "bad1": ((err > 1).float() * maskf).sum(dim=(1, 2)),
        "bad2": ((err > 2).float() * maskf).sum(dim=(1, 2)),
        "bad3": ((err > 3).float() * maskf).sum(dim=(1, 2)),
        "d1": (((err > 3) & (err > 0.05 * gt_safe)).float() * maskf).sum(dim=(1, 2)),
    }
    return sums, maskf.sum(dim=(1, 2))


def _finish(sums: dict[str, Tensor], counts: Tensor, reduction: str) -> dict[str, Tensor]:
    out = {}
    for name, s in sums.items():
        scale = 1.0 if name == "epe" else 100.0
        if reduction == "pooled":
            value = s.sum() / counts.sum().clamp(min=1)
        elif reduction == "per_image":
            keep = counts > 0
            value = (s[keep] / counts[keep]).mean() if keep.any() else s.new_tensor(float("nan"))
        else:
            raise ValueError(f"reduction must be 'per_image' or 'pooled', got {reduction!r}")
        out[name] = value * scale
    return out


def disparity_metrics(
    pred: Tensor,
    gt: Tensor,
    valid: Tensor,
    max_disp: float | None = 192,
    reduction: str = "per_image",
) -> dict[str, Tensor]:
    """EPE, bad-1/2/3 and D1 on ``valid & gt < max_disp``.

    Args:
        pred, gt: disparities, ``[B,1,H,W]``, ``[B,H,W]`` or ``[H,W]``.
        valid: bool mask, same shape.
        max_disp: upper bound on the evaluated ground truth (SceneFlow protocol: 192).
        reduction: ``"per_image"`` (mean over images of per-image values, the reported
            number) or ``"pooled"`` (all pixels weighted equally).

    Returns:
        ``{"epe": px, "bad1": %, "bad2": %, "bad3": %, "d1": %}`` as 0-d tensors; NaN when no
        pixel is evaluable.

    Example:
        >>> gt = torch.full((2, 2), 10.0)
        >>> pred = torch.tensor([[10.0, 11.5], [14.0, 10.0]])
        >>> m = disparity_metrics(pred, gt, torch.ones(2, 2, dtype=torch.bool))
        >>> round(m["epe"].item(), 3), m["bad1"].item(), m["bad3"].item()
        (1.375, 50.0, 25.0)
    """
    sums, counts = per_image_metrics(pred, gt, valid, max_disp)
    return _finish(sums, counts, reduction)


class DisparityMetrics(Metric):
    """Accumulates :func:`disparity_metrics` over a dataset, synchronised across DDP ranks.

    ``compute()`` returns the per-image mean (``reduction="per_image"``) or the pooled value.
    Per-image values are kept as running sums of per-image ratios, so memory stays constant.
    """

    full_state_update = False

    def __init__(self, max_disp: float | None = 192, reduction: str = "per_image", **kwargs):
        super().__init__(**kwargs)
        if reduction not in ("per_image", "pooled"):
            raise ValueError(f"reduction must be 'per_image' or 'pooled', got {reduction!r}")
        self.max_disp = max_disp
        self.reduction = reduction
        for name in METRIC_NAMES:
            self.add_state(
                f"ratio_{name}",
                default=torch.tensor(0.0, dtype=torch.float64),
                dist_reduce_fx="sum",
            )
            self.add_state(
                f"sum_{name}", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum"
            )
        self.add_state(
            "images", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum"
        )
        self.add_state(
            "pixels", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum"
        )

    def update(self, pred: Tensor, gt: Tensor, valid: Tensor) -> None:
        sums, counts = per_image_metrics(pred, gt, valid, self.max_disp)
        keep = counts > 0
        for name, s in sums.items():
            state = f"ratio_{name}"
            setattr(self, state, getattr(self, state) + (s[keep] / counts[keep]).double().sum())
            state = f"sum_{name}"
            setattr(self, state, getattr(self, state) + s.double().sum())
        self.images += keep.double().sum()
        self.pixels += counts.double().sum()

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for name in METRIC_NAMES:
            scale = 1.0 if name == "epe" else 100.0
            if self.reduction == "per_image":
                value = getattr(self, f"ratio_{name}") / self.images
            else:
                value = getattr(self, f"sum_{name}") / self.pixels
            out[name] = (value * scale).float()
        return out
