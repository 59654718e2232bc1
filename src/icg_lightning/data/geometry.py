"""Where each pixel of a sample came from: the per-view geometry record ``meta["geometry"]``.

Every geometric transform of the data path (crops, the right view's vertical offset, resizing,
padding) composes its own map onto the record, so that anything computed once on the stored
images (the teacher cache, :mod:`icg_lightning.teacher_cache`) can be brought to the pixels of
the sample that training sees. A transform of one's own that moves pixels must compose its map
too when ``teacher.cache`` is on: the cache refuses a sample without a record whose size is not
the stored image's, but a flip that keeps the size cannot be told from no transform.

The record is a float64 tensor ``[2, 4]``: row 0 is the left view, row 1 the right view, each
``(sx, sy, tx, ty)`` mapping a pixel of the stored image to the sample,
``x' = sx * x + tx``, ``y' = sy * y + ty``, with pixel centres at integers in both (the
convention of the keypoints, ``teachers/base.py``). A sample without the key has not been moved:
its record is the identity. No transform of the project flips an image (GwcNet's and IGEV's
recipes have none); one that did would have to record a negative scale.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["apply_geometry", "geometry_of", "invert_geometry", "with_resize", "with_shift"]

_IDENTITY = ((1.0, 1.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0))


def geometry_of(meta: Mapping[str, Any] | None) -> Tensor:
    """The ``[2, 4]`` record of a sample's ``meta`` (identity when absent), a copy."""
    if meta is not None and "geometry" in meta:
        return meta["geometry"].to(torch.float64).clone()
    return torch.tensor(_IDENTITY, dtype=torch.float64)


def with_shift(
    meta: Mapping[str, Any], dx: float, dy: float, right_dy: float | None = None
) -> dict[str, Any]:
    """``meta`` with a translation composed: the content moves by ``(dx, dy)`` in both views.

    A crop at ``(top, left)`` is ``dx = -left``, ``dy = -top``. ``right_dy`` replaces ``dy``
    for the right view (IGEV's y jitter crops the right view at another row).
    """
    record = geometry_of(meta)
    record[:, 2] += dx
    record[0, 3] += dy
    record[1, 3] += dy if right_dy is None else right_dy
    return {**meta, "geometry": record}


def with_resize(
    meta: Mapping[str, Any], size_in: tuple[int, int], size_out: tuple[int, int]
) -> dict[str, Any]:
    """``meta`` with a resize from ``size_in = (H, W)`` to ``size_out`` composed.

    Resizing with ``align_corners=False`` maps pixel centres as ``x' = (x + 0.5) W'/W - 0.5``.
    """
    scale_y, scale_x = size_out[0] / size_in[0], size_out[1] / size_in[1]
    record = geometry_of(meta)
    for col, scale in ((0, scale_x), (1, scale_y)):
        record[:, col] *= scale
        record[:, col + 2] = (record[:, col + 2] + 0.5) * scale - 0.5
    return {**meta, "geometry": record}


def apply_geometry(record: Tensor, view: int, xy: Tensor) -> Tensor:
    """Stored-image pixels ``xy [N, 2]`` (x, y) of ``view`` (0 left, 1 right) -> sample pixels."""
    sx, sy, tx, ty = record[view].to(xy.dtype)
    return torch.stack([xy[:, 0] * sx + tx, xy[:, 1] * sy + ty], dim=-1)


def invert_geometry(record: Tensor, view: int, xy: Tensor) -> Tensor:
    """Sample pixels ``xy [N, 2]`` -> stored-image pixels (the inverse of :func:`apply_geometry`)."""
    sx, sy, tx, ty = record[view].to(xy.dtype)
    return torch.stack([(xy[:, 0] - tx) / sx, (xy[:, 1] - ty) / sy], dim=-1)
