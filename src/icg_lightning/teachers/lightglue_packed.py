"""kornia's LightGlue on several pairs at once: the same network, the pairs' keypoints packed.

kornia's ``LightGlue`` runs a batch either one pair at a time or padded to a common length, and
it cannot mask the padding out of the last layer's double softmax; the teacher therefore ran it
pair by pair. Each of its 9 layers is then 9 linear layers, 2 LayerNorms and GELUs per image and
4 attention calls per pair, on a few dozen to a few hundred keypoints: on 2 CPU threads, half of
the 0.175 s the 4 pairs of a training batch took was the overhead of those small calls, not the
matrix products (measured with the profiler on the bench's batch).

Every part of a LightGlue layer except attention works on each keypoint alone: the positional
encoding, the projections, the feed-forward networks, the matchability. Here those run once on
the keypoints of all images stacked along one axis ("packed", ``[1, T, D]`` with ``T`` the sum
of the keypoint counts), and only the attention is cut into segments: self-attention within
each image, cross-attention within each pair, each with kornia's own ``Attention`` module (so
a CUDA teacher keeps kornia's float16 attention, as it does per pair). The final assignment is
kornia's ``sigmoid_log_double_softmax`` on each pair's similarity. Nothing is padded, so no mask
is needed and the result is each pair's own, the same as ``LightGlue.forward`` up to rounding
(a matrix product over more rows may sum in another order): ``tests/test_teachers.py`` checks
it on Motorcycle crops and on an image with one keypoint.

Three rewrites of the layers' linear algebra, each the same function summed in another order:

- the attention output's projection (``out_proj`` / ``to_out``) is folded into the FFN's first
  layer, which reads it next (``_feed_forward``): 18 fewer ``[T,256]x[256,256]`` products;
- ``Wqkv``'s rows are reordered so that the queries and keys come out as two blocks, rotated
  together (``_RotaryEncoding.rotate``: in float32 / float64 as one complex product instead of kornia's
  ``apply_cached_rotary_emb``, bit for bit the same values; on 2 threads and 1,153 tokens
  0.08 against 0.41 ms a layer, AMD EPYC, medians of 100);
- the cross block's ``to_qk`` and ``to_v`` run as one layer (the 9 layers' 81 linear layers
  become 54 calls).

The derived weights are made once and remade when the matcher's parameters change
(``teachers.derived``). On the bench's batch (4 pairs, 784-821 keypoints in all, 2 CPU threads)
the 4 pairs took 0.104-0.106 s against 0.112-0.115 s before them (two processes, each
timing both in turn, medians of 20 calls). The result moves by rounding only: on the test's
Motorcycle pairs it is 1.6e-5 from kornia's forward in float64, kornia's own float32 result
1.3e-5 (``tests/test_teachers.py`` compares both with float64); on two bench batches
1.7e-5 and 2.2e-5 against kornia's 2.4e-5 and 1.6e-5.

Only the configuration the teacher builds is supported (``build_lightglue``): no early
stopping, no point pruning (both are per-pair decisions that would reorder the computation),
and keypoints without scales, orientations or LAFs; anything else raises.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from kornia.feature.lightglue import (
    LightGlue,
    apply_cached_rotary_emb,
    normalize_keypoints,
    sigmoid_log_double_softmax,
)
from torch import Tensor, nn

from .derived import derived

__all__ = ["packed_log_assignments"]


def _check_supported(matcher: LightGlue) -> None:
    conf = matcher.conf
    if conf.depth_confidence > 0 or conf.width_confidence > 0:
        raise ValueError(
            "packed LightGlue runs every layer on every keypoint: build the matcher with "
            "depth_confidence=-1 and width_confidence=-1"
        )
    if conf.add_scale_ori or conf.add_laf:
        raise ValueError("packed LightGlue takes keypoints without scales, orientations or LAFs")


def packed_log_assignments(
    matcher: LightGlue,
    keypoints0: Sequence[Tensor],
    keypoints1: Sequence[Tensor],
    descriptors0: Sequence[Tensor],
    descriptors1: Sequence[Tensor],
    image_size: Tensor,
    layers_bf16: bool = False,
) -> list[Tensor]:
    """LightGlue's log-assignment of each pair, the pairs run together.

    Args:
        matcher: a kornia ``LightGlue`` without early stopping or pruning.
        keypoints0, keypoints1: per pair ``[m_p,2]`` and ``[n_p,2]`` (x, y) pixels, ``m_p, n_p >= 1``.
        descriptors0, descriptors1: per pair ``[m_p,D_in]`` and ``[n_p,D_in]``.
        image_size: ``[1,2]`` (W, H) of every image (the teacher runs all at one size).
        layers_bf16: run the 9 transformer layers under bfloat16 autocast (their matrix
            products in bfloat16, LayerNorms and softmaxes in float32 as autocast keeps them);
            the input projection, the positional encoding and the assignment head (its
            similarities and double softmax) stay float32. Not LightGlue's result: see
            ``LightGlueTeacher``'s ``matcher_precision``.

    Returns:
        Per pair the log-assignment ``[m_p+1, n_p+1]``, dustbins last, float32; without
        ``layers_bf16`` as ``LightGlue.forward(...)["log_assignment"][0]`` of that pair alone.
    """
    _check_supported(matcher)
    counts0 = [len(k) for k in keypoints0]
    counts1 = [len(k) for k in keypoints1]
    if min(counts0 + counts1, default=0) < 1:
        raise ValueError("every image of a pair needs at least one keypoint")
    # Segments: the images 0 of all pairs, then the images 1.
    counts = counts0 + counts1
    starts = [0]
    for n in counts:
        starts.append(starts[-1] + n)
    segment = [slice(a, b) for a, b in zip(starts[:-1], starts[1:])]
    pairs = len(counts0)

    kpts = normalize_keypoints(torch.cat([*keypoints0, *keypoints1])[None], image_size)
    if not bool(((kpts >= -1) & (kpts <= 1)).all()):
        raise ValueError("keypoints must lie inside the image (x in [0, W], y in [0, H])")
    desc = matcher.input_proj(torch.cat([*descriptors0, *descriptors1]).detach()[None])
    encoding = matcher.posenc(kpts.to(matcher.posenc.Wr.weight.dtype))  # [2,1,1,T,head_dim]
    encoding = _RotaryEncoding(encoding)

    with torch.autocast(desc.device.type, dtype=torch.bfloat16, enabled=layers_bf16):
        for layer in matcher.transformers:
            desc = _self_block(layer.self_attn, desc, encoding, segment)
            desc = _cross_block(layer.cross_attn, desc, segment, pairs)
    assignment = matcher.log_assignment[-1]
    desc = desc.to(assignment.final_proj.weight.dtype)  # back from bfloat16 (bf16-mixed)

    mdesc = assignment.final_proj(desc)[0]
    mdesc = mdesc / mdesc.shape[-1] ** 0.25
    z = assignment.matchability(desc)[0]
    out = []
    for p in range(pairs):
        s0, s1 = segment[p], segment[pairs + p]
        sim = mdesc[s0] @ mdesc[s1].transpose(0, 1)
        out.append(sigmoid_log_double_softmax(sim[None], z[s0][None], z[s1][None])[0])
    return out


class _RotaryEncoding:
    """LightGlue's rotary encoding, kept both as kornia's ``[2,1,1,T,d]`` (cosines, sines,
    each repeated for the 2 channels it rotates) and as ``d/2`` complex factors ``cos + i sin``
    ``[1,1,T,d/2]`` (float32 / float64 only: there is no complex bfloat16)."""

    def __init__(self, encoding: Tensor) -> None:
        self.encoding = encoding
        self.factors = None
        if encoding.dtype in (torch.float32, torch.float64):
            self.factors = torch.complex(encoding[0, ..., 0::2], encoding[1, ..., 0::2])

    def rotate(self, t: Tensor) -> Tensor:
        """``apply_cached_rotary_emb(encoding, t)`` for ``t`` ``[..., T, d]``.

        kornia rotates each channel pair ``(x1, x2)`` to ``(x1 c - x2 s, x2 c + x1 s)`` through
        an interleaving ``stack`` (a strided copy) and four passes; that is the complex product
        ``(x1 + i x2)(c + i s)``, here one pass over ``t`` viewed as complex pairs. The same
        products and sums, so the same values bit for bit (``tests/test_teachers.py``).
        """
        if self.factors is None or t.dtype != self.encoding.dtype:
            return apply_cached_rotary_emb(self.encoding, t)
        pairs = torch.view_as_complex(t.unflatten(-1, (-1, 2)))
        return torch.view_as_real(pairs * self.factors).flatten(-2)


def _self_block(block, x: Tensor, encoding: _RotaryEncoding, segment: list[slice]) -> Tensor:
    """kornia's ``SelfBlock.forward`` on packed tokens ``x`` ``[1,T,D]``, attention per image."""
    weight, bias = derived(block.Wqkv, _grouped_qkv, block.Wqkv)
    qkv = F.linear(x, weight, bias).unflatten(-1, (3, block.num_heads, -1)).permute(2, 0, 3, 1, 4)
    q, k = encoding.rotate(qkv[:2])  # q and k rotated together
    v = qkv[2]  # each [1,H,T,head_dim]
    context = torch.cat(
        [block.inner_attn(q[:, :, s], k[:, :, s], v[:, :, s]) for s in segment], dim=2
    )
    return x + _feed_forward(block.ffn, block.out_proj, x, context)


def _cross_block(block, x: Tensor, segment: list[slice], pairs: int) -> Tensor:
    """kornia's ``CrossBlock.forward`` on packed tokens, attention within each pair."""
    weight, bias = derived(block.to_qk, _stacked_qk_v, block.to_qk, block.to_v)
    qk, v = F.linear(x, weight, bias).unflatten(-1, (2, block.heads, -1)).unbind(-3)
    qk, v = qk.transpose(1, 2), v.transpose(1, 2)  # [1,H,T,head_dim]
    messages: list[Tensor] = [qk] * (2 * pairs)  # placeholders, every one is replaced
    for p in range(pairs):
        s0, s1 = segment[p], segment[pairs + p]
        messages[p] = block.inner_attn(qk[:, :, s0], qk[:, :, s1], v[:, :, s1])
        messages[pairs + p] = block.inner_attn(qk[:, :, s1], qk[:, :, s0], v[:, :, s0])
    return x + _feed_forward(block.ffn, block.to_out, x, torch.cat(messages, dim=2))


def _feed_forward(ffn: nn.Sequential, merge: nn.Linear, x: Tensor, context: Tensor) -> Tensor:
    """``ffn(cat([x, merge(message)]))`` of a LightGlue block, with ``merge`` folded into the
    FFN's first layer.

    ``merge`` (``out_proj`` / ``to_out``) is linear and followed by the FFN's first linear layer,
    so ``W [x; W_o c + b_o] + b = [W_x, W_m W_o] [x; c] + (b + W_m b_o)``: one ``[T,512]x[512,512]``
    product instead of that and a ``[T,256]x[256,256]`` one. The same function, summed in
    another order. ``context`` is the attention output ``[1,H,T,head_dim]`` before ``merge``.
    """
    weight, bias = derived(ffn[0], _merged_ffn_input, ffn[0], merge)
    joined = torch.cat([x, context.transpose(1, 2).flatten(start_dim=-2)], -1)
    hidden = F.linear(joined, weight, bias)
    for layer in ffn[1:]:
        hidden = layer(hidden)
    return hidden


def _merged_ffn_input(first: nn.Linear, merge: nn.Linear) -> tuple[Tensor, Tensor]:
    """``[W_x, W_m W_o]`` and ``b + W_m b_o`` (``_feed_forward``)."""
    w_x, w_m = first.weight.split([first.in_features - merge.out_features, merge.out_features], 1)
    # the products in float64, so that each folded weight is the rounding of its exact value
    w_m = w_m.double()
    folded = (w_m @ merge.weight.double()).to(w_x.dtype)
    return torch.cat([w_x, folded], 1), (first.bias.double() + w_m @ merge.bias.double()).to(
        first.bias.dtype
    )


def _grouped_qkv(wqkv: nn.Linear) -> tuple[Tensor, Tensor]:
    """``Wqkv``'s output rows reordered from (head, channel, q/k/v) to (q/k/v, head, channel):
    the same values, with the queries and the keys each one contiguous block (a permutation of
    rows, so every output is the same dot product as before)."""
    order = torch.arange(wqkv.out_features, device=wqkv.weight.device)
    order = order.view(-1, 3).t().reshape(-1)  # new row i*D + j reads old row 3*j + i
    return wqkv.weight[order], wqkv.bias[order]


def _stacked_qk_v(to_qk: nn.Linear, to_v: nn.Linear) -> tuple[Tensor, Tensor]:
    """The cross block's two projections of the same tokens as one layer."""
    return torch.cat([to_qk.weight, to_v.weight]), torch.cat([to_qk.bias, to_v.bias])
