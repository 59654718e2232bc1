"""GwcNet's disparity loss, shared by every network trained with it (GwcNet, the guide's TinyStereo)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["weighted_smooth_l1"]


def weighted_smooth_l1(
    preds: Sequence[Tensor],
    disp_gt: Tensor,
    valid: Tensor,
    max_disp: float,
    weights: Sequence[float],
) -> Tensor:
    """Weighted smooth-L1 (beta 1) of each prediction on ``valid & 0 < gt < max_disp``.

    Each prediction's term is a mean over the masked pixels of the whole batch, as in the
    official GwcNet ``model_loss``. With fewer predictions than weights (eval mode) the LAST
    weights are used, so a single prediction gets the final weight. A batch without a masked
    pixel gives a zero that is still connected to the graph (no NaN; the optimizer step is a
    no-op).

    Args:
        preds: ``[B,1,H,W]`` disparity predictions, coarse to fine.
        disp_gt: ``[B,1,H,W]`` ground truth.
        valid: ``[B,1,H,W]`` bool.
        max_disp: pixels with ``gt >= max_disp`` are left out.
        weights: one weight per prediction of a training forward.

    Returns:
        Scalar loss.
    """
    preds = list(preds)
    if not 1 <= len(preds) <= len(weights):
        raise ValueError(
            f"expected 1 to {len(weights)} predictions in out['disp_preds'], got {len(preds)}"
        )
    if disp_gt.shape != preds[-1].shape or valid.shape != disp_gt.shape:
        raise ValueError(
            f"disp_gt {tuple(disp_gt.shape)} and valid {tuple(valid.shape)} must match the "
            f"prediction shape {tuple(preds[-1].shape)}"
        )
    mask = valid.bool() & (disp_gt > 0) & (disp_gt < max_disp)
    if not mask.any():
        return sum(p.sum() for p in preds) * 0.0
    used = list(weights)[len(weights) - len(preds) :]
    target = disp_gt[mask]
    losses = [w * F.smooth_l1_loss(p[mask], target) for w, p in zip(used, preds)]
    return torch.stack(losses).sum()
