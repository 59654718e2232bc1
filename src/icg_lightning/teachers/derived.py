"""Weights derived from a frozen teacher's layers, made once and remade when the layers change.

The packed LightGlue (``lightglue_packed``) folds a linear layer into the next one, reorders a
layer's rows and stacks two layers that read the same input; ALIKED's plain blocks
(``aliked_blocks``) fold their BatchNorms into their convolutions. Those derived weights are made on the
first call and kept, keyed by the layer that owns them (weakly: they go with the teacher), and
made again when one of the source parameters is replaced or changed in place: ``load_state_dict``
copies into the parameters (their version counters move), ``.to`` or ``.double()`` replaces them
(their storage changes). A change through ``.data`` (``p.data.mul_()``) is not seen: ``.data``
has a version counter of its own. Parameters made under ``torch.inference_mode`` track no version
at all; their stamp is their storage alone.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable

import torch
from torch import Tensor, nn

__all__ = ["derived"]

_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _stamp(tensors: list[Tensor]) -> tuple:
    return tuple(
        (t.data_ptr(), 0 if t.is_inference() else t._version, t.dtype, t.device) for t in tensors
    )


def derived(
    owner: nn.Module, build: Callable[..., tuple[Tensor, ...]], *layers: nn.Module
) -> tuple[Tensor, ...]:
    """``build(*layers)``, computed without autograd and kept for ``owner`` until a parameter or
    buffer of ``layers`` changes. ``build`` must depend on nothing else (one ``build`` per
    ``owner``)."""
    sources = [t for layer in layers for t in (*layer.parameters(), *layer.buffers())]
    stamp = _stamp(sources)
    cached = _CACHE.get(owner)
    if cached is None or cached[0] != stamp:
        # Ordinary tensors even when the first call comes under ``torch.inference_mode`` (as
        # ``StereoLitModule.run_teacher`` calls the teacher): kept weights may later meet a
        # call outside it.
        with torch.inference_mode(False), torch.no_grad():
            cached = (stamp, build(*layers))
        _CACHE[owner] = cached
    return cached[1]
