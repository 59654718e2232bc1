"""A frozen teacher's linear layers on the CPU through oneDNN, with weights packed once.

PyTorch's CPU ``F.linear`` in float32 is a BLAS call (MKL in the wheels). On the AMD EPYC this
was measured on (2 threads), MKL's single-precision GEMM reached 100-135 GFLOP/s on LightGlue's
shapes, while oneDNN's inner-product primitive, which the same wheel carries for its
convolutions, reached 140-170 GFLOP/s on a weight reordered once into its blocked layout
(``[747, 512] x [512, 512]``, ``[747, 512] x [512, 256]``, ``[747, 256] x [256, 768]``,
``[747, 256] x [256, 512]``, alone, medians of 40-80 calls). Inside the teacher, where inputs
and weights no longer sit in cache, the gain shrinks: 1.97 against 2.34 ms a call (profiler,
old and new teacher in turn). Both sum in float32, oneDNN in another order: against float64
its error on ``[747, 512] x [512, 512]`` was 5.1e-6 where MKL's was 2.4e-6 (outputs of
magnitude 7).

The teacher's weights do not change during training, so :class:`FrozenLinear` keeps the packed
copy beside the plain weight (built through ``teachers.derived``, which remakes it when the
layer changes) and uses it wherever it can: a float32 CPU input, autocast off, no gradient
wanted. Anything else (a GPU, float64 or bfloat16, autocast, an input that needs a gradient, a
PyTorch without oneDNN) takes ``F.linear`` with the plain weight. On an Intel CPU, for which
MKL is tuned, the two libraries may be level: not measured (the earlier sessions' Xeon was not
available when this was written).

The two operators are PyTorch's private ones (``torch.ops.mkldnn._reorder_linear_weight`` and
``_linear_pointwise``, what ``torch.compile`` lowers frozen CPU linear layers to); should a
PyTorch release lack them, :func:`onednn_available` is False and every call is ``F.linear``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FrozenLinear", "frozen_linear_of", "onednn_available"]


def onednn_available() -> bool:
    """Whether this PyTorch has oneDNN's packed CPU linear operators."""
    ops = torch.ops.mkldnn
    return (
        torch.backends.mkldnn.is_available()
        and hasattr(ops, "_linear_pointwise")
        and hasattr(ops, "_reorder_linear_weight")
    )


class FrozenLinear(NamedTuple):
    """``y = x W^T + b`` of a frozen layer, through oneDNN's packed weight where it can.

    Attributes:
        weight: ``[out, in]``, the plain weight (used by ``F.linear``).
        bias: ``[out]`` or ``None``.
        packed: the weight in oneDNN's layout (an opaque ``mkldnn`` tensor), ``None`` where
            the weight is not a float32 CPU tensor or oneDNN is missing.
    """

    weight: Tensor
    bias: Tensor | None
    packed: Tensor | None

    @classmethod
    def of(cls, weight: Tensor, bias: Tensor | None = None) -> FrozenLinear:
        """Pack ``weight`` (no autograd: the layer is frozen)."""
        weight = weight.detach()
        bias = None if bias is None else bias.detach()
        packed = None
        if weight.device.type == "cpu" and weight.dtype == torch.float32 and onednn_available():
            packed = torch.ops.mkldnn._reorder_linear_weight(weight.contiguous())
        return cls(weight, bias, packed)

    def __call__(self, x: Tensor) -> Tensor:
        """``[..., in] -> [..., out]``."""
        if self.packed is None or not self._packed_path(x):
            return F.linear(x, self.weight, self.bias)
        return torch.ops.mkldnn._linear_pointwise(x, self.packed, self.bias, "none", [], "")

    def _packed_path(self, x: Tensor) -> bool:
        return (
            x.device.type == "cpu"
            and x.dtype == torch.float32
            and not torch.is_autocast_enabled("cpu")
            and not (torch.is_grad_enabled() and x.requires_grad)
        )


def frozen_linear_of(layer: nn.Linear) -> FrozenLinear:
    """:class:`FrozenLinear` of an ``nn.Linear`` (a ``derived`` build)."""
    return FrozenLinear.of(layer.weight, layer.bias)
