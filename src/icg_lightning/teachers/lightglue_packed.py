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

Only the configuration the teacher builds is supported (``build_lightglue``): no early
stopping, no point pruning (both are per-pair decisions that would reorder the computation),
and keypoints without scales, orientations or LAFs; anything else raises.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.feature.lightglue import (
    LightGlue,
    apply_cached_rotary_emb,
    normalize_keypoints,
    sigmoid_log_double_softmax,
)
from torch import Tensor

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

    with torch.autocast(desc.device.type, dtype=torch.bfloat16, enabled=layers_bf16):
        for layer in matcher.transformers:
            desc = _self_block(layer.self_attn, desc, encoding, segment)
            desc = _cross_block(layer.cross_attn, desc, segment, pairs)
    desc = desc.float()

    assignment = matcher.log_assignment[-1]
    mdesc = assignment.final_proj(desc)[0]
    mdesc = mdesc / mdesc.shape[-1] ** 0.25
    z = assignment.matchability(desc)[0]
    out = []
    for p in range(pairs):
        s0, s1 = segment[p], segment[pairs + p]
        sim = mdesc[s0] @ mdesc[s1].transpose(0, 1)
        out.append(sigmoid_log_double_softmax(sim[None], z[s0][None], z[s1][None])[0])
    return out


def _self_block(block, x: Tensor, encoding: Tensor, segment: list[slice]) -> Tensor:
    """kornia's ``SelfBlock.forward`` on packed tokens ``x`` ``[1,T,D]``, attention per image."""
    qkv = block.Wqkv(x).unflatten(-1, (block.num_heads, -1, 3)).transpose(1, 2)
    q, k, v = qkv[..., 0], qkv[..., 1], qkv[..., 2]  # [1,H,T,head_dim]
    q = apply_cached_rotary_emb(encoding, q)
    k = apply_cached_rotary_emb(encoding, k)
    context = torch.cat(
        [block.inner_attn(q[:, :, s], k[:, :, s], v[:, :, s]) for s in segment], dim=2
    )
    message = block.out_proj(context.transpose(1, 2).flatten(start_dim=-2))
    return x + block.ffn(torch.cat([x, message], -1))


def _cross_block(block, x: Tensor, segment: list[slice], pairs: int) -> Tensor:
    """kornia's ``CrossBlock.forward`` on packed tokens, attention within each pair."""
    qk = block.to_qk(x).unflatten(-1, (block.heads, -1)).transpose(1, 2)  # [1,H,T,head_dim]
    v = block.to_v(x).unflatten(-1, (block.heads, -1)).transpose(1, 2)
    messages: list[Tensor] = [qk] * (2 * pairs)  # placeholders, every one is replaced
    for p in range(pairs):
        s0, s1 = segment[p], segment[pairs + p]
        messages[p] = block.inner_attn(qk[:, :, s0], qk[:, :, s1], v[:, :, s1])
        messages[pairs + p] = block.inner_attn(qk[:, :, s1], qk[:, :, s0], v[:, :, s0])
    message = block.to_out(torch.cat(messages, dim=2).transpose(1, 2).flatten(start_dim=-2))
    return x + block.ffn(torch.cat([x, message], -1))
