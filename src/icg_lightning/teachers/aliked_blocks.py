"""ALIKED's backbone blocks for the teacher's inference: BatchNorms folded, the DCN's NaN guard
skipped.

ALIKED's backbone is four blocks: a plain two-convolution block (``ConvBlock``) and three
residual blocks (``ResBlock``), the last two with deformable 3x3 convolutions. Every convolution
is followed by an inference-mode BatchNorm, which is an affine map per channel. Two rewrites:

1. **BatchNorms folded into the plain convolutions** (blocks 1 and 2): ``BN(W * x) =
   (s W) * x + (beta - s mu)`` with ``s = gamma / sqrt(var + eps)``; the folded weights are made
   once in float64, rounded to the layer's dtype, and remade when the layers change
   (``teachers.derived``). At full and half resolution each BatchNorm is a pass over 4-8 M
   values. This moves the results by rounding only: on the test's Motorcycle crops the block
   outputs are within 2e-5 of kornia's; the teacher's keypoints within 1e-4 px.
2. **The deformable blocks 3 and 4 without the NaN guard's copies.** kornia's pure-PyTorch
   ``deform_conv2d`` builds the taps' sampling grid, samples them with one ``grid_sample`` and
   multiplies with one ``bmm``; before the product it copies the samples once more to write NaN
   where an offset is not finite (``masked_fill`` out of place, after an ``isfinite`` pass),
   because ``grid_sample`` treats such a position differently on different devices. Here the
   offsets are checked first (one pass over ``[B,18,h,w]``, a sixth of the samples' size) and
   only a non-finite one sends the convolution back to kornia's function. Every other step is
   kornia's arithmetic in the same order, so these blocks give kornia's values bit for bit
   (their BatchNorms are left as they are for that reason: their maps are small).

On 2 CPU threads and 8 channels-last views of 128x256 (Motorcycle crops, the bench's batch
size; one process, the rewritten and kornia's blocks in turn, 30 calls, medians): blocks 1 + 2
58.2 against 68.3 ms, block 3 17.7 against 21.6 ms, block 4 4.9 against 5.3 ms.

Only inference (no autograd, BatchNorms in eval mode) and the configuration of the released
ALIKED models (plain convolutions of any padding; deformable ones without modulation mask,
stride 1, dilation 1, one group, one offset group) are restated; anything else runs kornia's
module as it is (``tests/test_teachers.py``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature.aliked.aliked import ConvBlock, DeformableConv2d, ResBlock
from kornia.feature.aliked.deform_conv2d import deform_conv2d
from torch import Tensor, nn

from .derived import derived

__all__ = ["backbone_block"]


def backbone_block(block: nn.Module, x: Tensor) -> Tensor:
    """``block(x)`` for one of ALIKED's backbone blocks, rewritten as the module docstring says
    where it applies (inference, a supported configuration), else the module itself."""
    if torch.is_grad_enabled() or block.training or type(block) not in (ConvBlock, ResBlock):
        return block(x)
    convs = (block.conv1, block.conv2)
    if all(type(conv) is nn.Conv2d for conv in convs) and _frozen(block.bn1, block.bn2):
        w1, b1, w2, b2 = derived(block, _fold_batch_norms, block)
        out = block.gate(_conv(block.conv1, x, w1, b1))
        out = _conv(block.conv2, out, w2, b2)
        if type(block) is ConvBlock:
            return block.gate(out)
    elif type(block) is ResBlock and all(_plain_dcn(conv) for conv in convs):
        out = block.gate(block.bn1(_deformable_conv(block.conv1, x)))
        out = block.bn2(_deformable_conv(block.conv2, out))
    else:
        return block(x)
    identity = x if block.downsample is None else block.downsample(x)
    return block.gate(out + identity)


def _frozen(*norms: nn.Module) -> bool:
    """BatchNorms that are affine maps: eval mode with running statistics."""
    return all(
        type(bn) is nn.BatchNorm2d and not bn.training and bn.running_var is not None
        for bn in norms
    )


def _fold_batch_norms(block: nn.Module) -> tuple[Tensor, ...]:
    """``(W1, b1, W2, b2)``: each of the block's convolutions with its BatchNorm folded in."""
    folded: list[Tensor] = []
    for conv, bn in ((block.conv1, block.bn1), (block.conv2, block.bn2)):
        scale = (bn.running_var.double() + bn.eps).rsqrt()
        if bn.affine:  # without affine parameters the BatchNorm is gamma = 1, beta = 0
            scale = scale * bn.weight.double()
        shift = -bn.running_mean.double() * scale
        if bn.affine:
            shift = shift + bn.bias.double()
        if conv.bias is not None:
            shift = shift + conv.bias.double() * scale
        weight = conv.weight.double() * scale.view(-1, 1, 1, 1)
        folded += [weight.to(conv.weight.dtype), shift.to(conv.weight.dtype)]
    return tuple(folded)


def _conv(conv: nn.Conv2d, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    return F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)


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
