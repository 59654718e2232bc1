"""Stereo baselines as plain ``nn.Module`` s with a ``features()`` / ``decode()`` split."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

__all__ = ["unary_features"]


def unary_features(feats: Tensor | Mapping[str, Tensor]) -> Tensor:
    """The stride-4 unary feature map ``[B,C,H/4,W/4]`` from what ``net.features()`` returned.

    Networks whose ``decode`` needs more than one tensor return a dict holding the unary
    features under ``"unary"``; the ICG heads only ever read that tensor.
    """
    if isinstance(feats, Tensor):
        return feats
    if isinstance(feats, Mapping) and "unary" in feats:
        return feats["unary"]
    raise TypeError(
        f"net.features() must return a Tensor or a dict with key 'unary', got {type(feats).__name__}"
    )
