"""ALIKED's deformable blocks (3 and 4) without the NaN guard's copy: the same values bit for bit.

ALIKED's last two backbone blocks are residual blocks whose two 3x3 convolutions are deformable
(DCNv1: a plain convolution predicts an offset for each of the 9 taps of each output pixel, the
input is sampled bilinearly at the moved taps, and the samples are multiplied by the kernel).
kornia runs them with its pure-PyTorch ``deform_conv2d``, which, without autograd, builds the
taps' sampling grid, samples them with one ``grid_sample`` and multiplies with one ``bmm``. Before
the product it copies the samples once more to write NaN where an offset is not finite
(``masked_fill`` out of place, after an ``isfinite`` pass), because ``grid_sample`` treats such a
position differently on different devices.

Here the offsets are checked first (one pass over ``[B,18,h,w]``, a sixth of the samples' size)
and only a non-finite one sends the convolution back to kornia's function. Every other step is
kornia's arithmetic in the same order, so the blocks give kornia's values bit for bit
(``tests/test_teachers.py``). On 2 CPU threads and the bench's 8 views of 128x256 (one process,
the two in turn, medians): block 3 6.1 against 7.6 ms, block 4 1.9 against 2.3 ms; the whole
detection 97.9 against 100.9 ms.

Only inference (no autograd, eval mode) and the configuration of the released ALIKED models are
restated (no modulation mask, stride 1, dilation 1, one group, one offset group); any other
block, blocks 1 and 2 included, runs kornia's module as it is. (Folding blocks 1 and 2's
BatchNorms into their convolutions was timed alone at 24.1 against 26.7 ms, with outputs within
1.7e-5, and is not applied: it would move the teacher's outputs by rounding.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature.aliked.aliked import DeformableConv2d, ResBlock
from kornia.feature.aliked.deform_conv2d import deform_conv2d
from torch import Tensor, nn

__all__ = ["backbone_block"]


def backbone_block(block: nn.Module, x: Tensor) -> Tensor:
    """``block(x)`` for one of ALIKED's backbone blocks; a deformable residual block of the
    supported configuration (module docstring) runs without the NaN guard's copy."""
    if (
        torch.is_grad_enabled()
        or block.training
        or type(block) is not ResBlock
        or not all(_plain_dcn(conv) for conv in (block.conv1, block.conv2))
    ):
        return block(x)
    out = block.gate(block.bn1(_deformable_conv(block.conv1, x)))
    out = block.bn2(_deformable_conv(block.conv2, out))
    identity = x if block.downsample is None else block.downsample(x)
    return block.gate(out + identity)


def _plain_dcn(conv: nn.Module) -> bool:
    if type(conv) is not DeformableConv2d or conv.mask:
        return False
    regular = conv.regular_conv
    k_h, k_w = regular.kernel_size
    return (
        conv.stride == 1
        and conv.dilation == 1
        and regular.groups == 1
        and k_h == k_w
        and conv.offset_conv.out_channels == 2 * k_h * k_w  # one offset group
    )


def _doubled_taps(size: int, kernel: int, padding: int, dtype: torch.dtype) -> Tensor:
    """``[kernel, size]``: ``2 p + 1 - size`` for the pixel ``p = o - padding + j`` that tap ``j``
    of output ``o`` reads, so that ``(value + 2 offset) / size`` is ``grid_sample``'s coordinate
    with ``align_corners=False``. Integers, exact in float32."""
    start = 1 - 2 * padding - size
    outputs = torch.arange(start, start + 2 * size, 2, dtype=dtype)
    taps = torch.arange(0, 2 * kernel, 2, dtype=dtype)
    return taps[:, None] + outputs[None, :]


def _deformable_conv(conv: DeformableConv2d, x: Tensor) -> Tensor:
    """kornia's ``DeformableConv2d.forward`` for the supported configuration, without autograd."""
    batch, channels, height, width = x.shape
    max_offset = max(height, width) / 4.0
    offset = conv.offset_conv(x).clamp(-max_offset, max_offset)
    regular = conv.regular_conv
    if not bool(torch.isfinite(offset).all()):
        return deform_conv2d(x, offset, regular.weight, regular.bias, padding=conv.padding)
    k = regular.kernel_size[0]
    dtype = torch.promote_types(x.dtype, torch.float32)
    # [B, k, k, (dy, dx), h, w]: each tap's offsets, interleaved (dy, dx) as DCN lays them out
    offset = offset.reshape(batch, k, k, 2, height, width).to(dtype)
    rows = _doubled_taps(height, k, conv.padding, dtype).to(x.device)  # [k, h]
    cols = _doubled_taps(width, k, conv.padding, dtype).to(x.device)  # [k, w]
    grid_y = torch.add(rows[:, None, :, None], offset[:, :, :, 0], alpha=2)
    grid_x = torch.add(cols[None, :, None, :], offset[:, :, :, 1], alpha=2)
    grid_y = grid_y.div_(height).clamp_(-3, 3)  # +-3 lies in the zero padding at any size
    grid_x = grid_x.div_(width).clamp_(-3, 3)
    grid = torch.stack((grid_x, grid_y), dim=-1).reshape(batch, k * k * height, width, 2)
    samples = F.grid_sample(
        x.to(dtype), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )  # [B, C, k*k*h, w]: channel-major, then tap, then pixel, as the kernel's weights read
    weight = regular.weight.reshape(1, regular.out_channels, channels * k * k)
    out = torch.bmm(weight.expand(batch, -1, -1), samples.reshape(batch, -1, height * width))
    out = out.reshape(batch, regular.out_channels, height, width).to(x.dtype)
    if regular.bias is not None:
        out = out + regular.bias.reshape(1, -1, 1, 1)
    return out
