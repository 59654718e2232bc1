"""Soft-argmin disparity regression (GC-Net): the expectation of the disparity under a softmax."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["disparity_regression", "upsample_volume"]


def disparity_regression(prob: Tensor, max_disp: int | None = None) -> Tensor:
    """Expected disparity ``sum_d d * prob[:, d]`` over the candidates ``d = 0 .. D-1``.

    Args:
        prob: ``[B,D,H,W]``, a distribution over ``D`` disparity candidates at each pixel
            (a softmax over dim 1).
        max_disp: ``D``, checked against ``prob.shape[1]`` when given (guards against a volume
            upsampled to the wrong depth).

    Returns:
        ``[B,1,H,W]`` disparity in pixels of the resolution the candidates were sampled at.
    """
    if prob.dim() != 4:
        raise ValueError(f"expected prob of shape [B,D,H,W], got {tuple(prob.shape)}")
    num_disp = prob.shape[1]
    if max_disp is not None and max_disp != num_disp:
        raise ValueError(f"prob has {num_disp} disparity candidates, expected max_disp={max_disp}")
    values = torch.arange(num_disp, dtype=prob.dtype, device=prob.device).view(1, num_disp, 1, 1)
    return (prob * values).sum(dim=1, keepdim=True)


def upsample_volume(volume: Tensor, size: tuple[int, int, int]) -> Tensor:
    """Trilinear resize of a cost volume, ``align_corners=False``, computed as two separable passes.

    Equals ``F.interpolate(volume, size, mode="trilinear", align_corners=False)`` (to float
    rounding, ~1e-6) because trilinear weights factor per axis; first a linear pass along ``D``
    (a bilinear pass on ``[B*C,1,D,H*W]`` whose second axis keeps its size, which is the
    identity there), then a bilinear pass over ``H, W``. On CPU this is about 1.8x faster forward
    + backward than the 3D kernel, and the full-resolution resize is a large share of GwcNet's
    training step.

    Args:
        volume: ``[B,C,D,H,W]``.
        size: output ``(D', H', W')``.

    Returns:
        ``[B,C,D',H',W']``.
    """
    if volume.dim() != 5:
        raise ValueError(f"expected a volume of shape [B,C,D,H,W], got {tuple(volume.shape)}")
    b, c, d, h, w = volume.shape
    d_out, h_out, w_out = size
    x = volume.reshape(b * c, 1, d, h * w)
    if d_out != d:
        x = F.interpolate(x, size=(d_out, h * w), mode="bilinear", align_corners=False)
    x = x.reshape(b * c, d_out, h, w)
    if (h_out, w_out) != (h, w):
        x = F.interpolate(x, size=(h_out, w_out), mode="bilinear", align_corners=False)
    return x.reshape(b, c, d_out, h_out, w_out)
