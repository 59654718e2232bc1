"""Test-time padding: pad to a multiple of the network's stride, then crop the prediction back."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

__all__ = ["pad_to_multiple", "unpad"]


def pad_to_multiple(
    x: Tensor, multiple: int = 32, mode: str = "replicate"
) -> tuple[Tensor, tuple[int, int, int, int]]:
    """Pad ``[B,C,H,W]`` on the top and right so that ``H`` and ``W`` are multiples of ``multiple``.

    Padding goes on the top and the right (the convention of GwcNet's KITTI test code) so that the
    left image border, where disparities are largest and the right view is least informative,
    keeps its original neighbourhood.

    Returns:
        ``(padded, pads)`` where ``pads = (left, right, top, bottom)`` as ``F.pad`` takes them.
    """
    if multiple <= 1:
        return x, (0, 0, 0, 0)
    h, w = x.shape[-2:]
    pad_h = (-h) % multiple
    pad_w = (-w) % multiple
    pads = (0, pad_w, pad_h, 0)
    if pad_h == 0 and pad_w == 0:
        return x, pads
    return F.pad(x, pads, mode=mode), pads


def unpad(x: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
    """Undo :func:`pad_to_multiple` on ``[..., H, W]``."""
    left, right, top, bottom = pads
    h, w = x.shape[-2:]
    return x[..., top : h - bottom, left : w - right]
