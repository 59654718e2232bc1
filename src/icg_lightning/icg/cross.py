"""Cross-view decoder ``D_cross`` (paper section 3.2): keypoint descriptors -> ``log P'``.

Pipeline (SuperGlue's, which the paper follows: "an MLP encoder followed by four alternative
self-attention and cross-attention layers"):

1. :func:`sample_descriptors` reads the stereo backbone's unary features bilinearly at the
   teacher's keypoints, so the losses' gradients reach the backbone.
2. LayerNorm + a linear projection to width ``dim``; the LayerNorm makes the head indifferent to
   the feature scale of the backbone (GwcNet's and IGEV's unary features differ by orders of
   magnitude).
3. An MLP keypoint encoder of the normalised position (and the teacher's score) is added.
4. ``num_layers`` layers, ONE LAYER = ONE SELF-ATTENTION + ONE CROSS-ATTENTION block (the
   "layer" of SuperGlue's and LightGlue's configs), so the default 4 is 8 attention blocks. Each
   block is SuperGlue's attentional propagation ``x + MLP([x, MHA(x, source)])``; the cross block
   is shared by both directions. Padded keypoints are masked out as attention keys.
5. A final projection, scores ``<d_i, d_j> / sqrt(dim)``, log-domain Sinkhorn with a learned
   dustbin score (see ``assignment.py`` for why Sinkhorn).

That is :class:`AttentionDecoder`. With ``num_layers == 0`` (the paper's ablation) steps 2-4
vanish: :class:`CosineAssignment` gives ``P'`` as the dual softmax of the cosine similarities of
the raw sampled features over a learned temperature, with a learned dustbin score (exactly two
parameters). :func:`make_cross_decoder` picks one from the number of layers.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .assignment import autocast_off, full_precision, in_float32, log_dual_softmax, log_sinkhorn

__all__ = [
    "AttentionBlock",
    "AttentionDecoder",
    "CosineAssignment",
    "KeypointEncoder",
    "make_cross_decoder",
    "normalize_keypoints",
    "sample_descriptors",
]


@in_float32
def sample_descriptors(feats: Tensor, keypoints: Tensor, stride: int) -> Tensor:
    """Bilinear descriptors of ``feats`` at keypoints given in input pixels.

    Convention: integer keypoint coordinates are pixel CENTRES of the input image, and feature
    cell ``u`` covers input pixels ``[s*u, s*u + s)``, so its centre is at ``s*u + (s-1)/2``.
    With ``align_corners=False`` grid coordinate -1 is the left edge of the feature map, which is
    the left edge (``x = -0.5``) of the image, hence ``g = 2 (x + 0.5) / (s w) - 1``.
    ``padding_mode="border"`` keeps keypoints in the outer half cell from mixing with zeros.

    Args:
        feats: ``[B, C, h, w]`` features at stride ``s``.
        keypoints: ``[B, K, 2]`` (x, y) in input pixels.
        stride: ``s``.

    Returns:
        ``[B, K, C]`` descriptors (differentiable w.r.t. ``feats``). Sampled in float32 under
        mixed precision (:func:`~.assignment.in_float32`): bfloat16 rounds a grid coordinate in
        ``[-1, 1]`` by up to ``2^-9``, 0.3 of a cell on a 312-cell-wide map (1248 px, stride 4).
    """
    _, _, h, w = feats.shape
    size = keypoints.new_tensor([w * stride, h * stride])
    grid = 2.0 * (keypoints + 0.5) / size - 1.0
    sampled = F.grid_sample(
        feats, grid[:, None].to(feats.dtype), "bilinear", "border", align_corners=False
    )
    return sampled[:, :, 0].transpose(1, 2)


def normalize_keypoints(keypoints: Tensor, height: int, width: int) -> Tensor:
    """Centre on the image and divide by half its larger side (aspect ratio kept): ``[B,K,2]``."""
    centre = keypoints.new_tensor([(width - 1) / 2.0, (height - 1) / 2.0])
    return (keypoints - centre) / (max(height, width) / 2.0)


class KeypointEncoder(nn.Module):
    """MLP ``[x, y(, score)] -> dim`` (SuperGlue's widths 32, 64, then ``dim``).

    Shape:
        ``[B, K, in_dim] -> [B, K, dim]``.
    """

    def __init__(self, in_dim: int, dim: int, hidden: tuple[int, ...] = (32, 64)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for a, b in zip((in_dim, *hidden), hidden):
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU(inplace=True)]
        layers.append(nn.Linear(hidden[-1] if hidden else in_dim, dim))
        self.mlp = nn.Sequential(*layers)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


class AttentionBlock(nn.Module):
    """Attentional propagation ``x + MLP([x, MHA(x, source)])`` with masked keys.

    Args:
        dim: descriptor width (divisible by ``num_heads``).
        num_heads: attention heads.

    Shape:
        ``x [B, K, dim]``, ``source [B, N, dim]``, ``source_mask [B, N]`` -> ``[B, K, dim]``.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"descriptor_dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.merge = nn.Linear(dim, dim)
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim), nn.LayerNorm(2 * dim), nn.GELU(), nn.Linear(2 * dim, dim)
        )

    def forward(self, x: Tensor, source: Tensor, source_mask: Tensor) -> Tensor:
        b, k, d = x.shape
        heads = self.num_heads
        q = self.to_q(x).view(b, k, heads, d // heads).transpose(1, 2)
        kv = self.to_kv(source).view(b, source.shape[1], 2, heads, d // heads)
        key, value = kv.permute(2, 0, 3, 1, 4)
        # A source with no real keypoint would make every key masked (NaN softmax): let such an
        # image attend to its zeroed padding instead; its rows have no real column anyway.
        empty = ~source_mask.any(dim=1, keepdim=True)
        attend = (source_mask | empty)[:, None, None, :]
        message = F.scaled_dot_product_attention(q, key, value, attn_mask=attend)
        message = self.merge(message.transpose(1, 2).reshape(b, k, d))
        return x + self.mlp(torch.cat([x, message], dim=-1))


def make_cross_decoder(
    in_channels: int,
    num_layers: int = 4,
    dim: int = 128,
    num_heads: int = 4,
    sinkhorn_iters: int = 20,
    use_scores: bool = True,
) -> nn.Module:
    """``D_cross`` of ``num_layers`` layers: :class:`AttentionDecoder`, or for 0 layers (the
    paper's ablation) :class:`CosineAssignment`. Both map the same inputs to ``log P'``.

    Args:
        in_channels: channels ``C`` of the unary features.
        num_layers: self+cross layer pairs (paper: 4; ablation 0, 4, 6).
        dim, num_heads, sinkhorn_iters, use_scores: see :class:`AttentionDecoder` (unused by
            the cosine assignment).
    """
    if num_layers < 0:
        raise ValueError(f"cross_layers must be >= 0, got {num_layers}")
    if num_layers == 0:
        return CosineAssignment()
    return AttentionDecoder(in_channels, num_layers, dim, num_heads, sinkhorn_iters, use_scores)


class CosineAssignment(nn.Module):
    """``D_cross`` with no layer: the dual softmax of the cosine similarities of the raw
    sampled features over a learned temperature, with a learned dustbin score. Two parameters.

    Called as :class:`AttentionDecoder` is; ``scores_l/r`` are accepted and unused.
    """

    def __init__(self) -> None:
        super().__init__()
        self.bin_score = nn.Parameter(torch.tensor(1.0))
        # cos / 0.1 spans [-10, 10]: a softmax sharp enough to express one-to-one matches.
        self.log_temperature = nn.Parameter(torch.tensor(math.log(0.1)))

    def forward(
        self,
        feats_l: Tensor,
        feats_r: Tensor,
        kpts_l: Tensor,
        kpts_r: Tensor,
        mask_l: Tensor,
        mask_r: Tensor,
        stride: int,
        scores_l: Tensor | None = None,
        scores_r: Tensor | None = None,
    ) -> Tensor:
        """``log P'`` ``[B, K+1, N+1]`` (dustbin last); arguments as :meth:`AttentionDecoder.forward`."""
        desc_l = sample_descriptors(feats_l, kpts_l, stride) * mask_l[..., None]
        desc_r = sample_descriptors(feats_r, kpts_r, stride) * mask_r[..., None]
        with autocast_off(desc_l):  # the scores feed the assignment: float32 (assignment.py)
            cosine = F.normalize(desc_l, dim=-1) @ F.normalize(desc_r, dim=-1).transpose(1, 2)
            scores = cosine / self.log_temperature.exp()
        return log_dual_softmax(scores, self.bin_score, mask_l, mask_r)


class AttentionDecoder(nn.Module):
    """``D_cross``: keypoints + unary features of both views -> ``log P'`` ``[B, K+1, N+1]``.

    Args:
        in_channels: channels ``C`` of the unary features.
        num_layers: self+cross layer pairs (paper: 4; ablation 4, 6), at least 1.
        dim: descriptor width after projection.
        num_heads: attention heads.
        sinkhorn_iters: Sinkhorn iterations.
        use_scores: feed the teacher's keypoint scores to the keypoint encoder (as SuperGlue does).
    """

    def __init__(
        self,
        in_channels: int,
        num_layers: int = 4,
        dim: int = 128,
        num_heads: int = 4,
        sinkhorn_iters: int = 20,
        use_scores: bool = True,
    ) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(
                f"AttentionDecoder needs >= 1 layer, got {num_layers} (0: CosineAssignment)"
            )
        self.num_layers = num_layers
        self.sinkhorn_iters = sinkhorn_iters
        self.use_scores = use_scores
        self.bin_score = nn.Parameter(torch.tensor(1.0))
        self.dim = dim
        self.input_norm = nn.LayerNorm(in_channels)
        self.input_proj = nn.Linear(in_channels, dim)
        self.keypoint_encoder = KeypointEncoder(3 if use_scores else 2, dim)
        self.self_blocks = nn.ModuleList(AttentionBlock(dim, num_heads) for _ in range(num_layers))
        self.cross_blocks = nn.ModuleList(AttentionBlock(dim, num_heads) for _ in range(num_layers))
        self.final_proj = nn.Linear(dim, dim)

    def forward(
        self,
        feats_l: Tensor,
        feats_r: Tensor,
        kpts_l: Tensor,
        kpts_r: Tensor,
        mask_l: Tensor,
        mask_r: Tensor,
        stride: int,
        scores_l: Tensor | None = None,
        scores_r: Tensor | None = None,
    ) -> Tensor:
        """``log P'`` ``[B, K+1, N+1]`` (dustbin last, ``-inf`` on padding).

        Args:
            feats_l, feats_r: ``[B, C, h, w]`` unary features.
            kpts_l, kpts_r: ``[B, K, 2]``, ``[B, N, 2]`` (x, y) input pixels.
            mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool, False on padding.
            stride: feature stride.
            scores_l, scores_r: ``[B, K]``, ``[B, N]`` teacher scores (ones if omitted).
        """
        desc_l = sample_descriptors(feats_l, kpts_l, stride) * mask_l[..., None]
        desc_r = sample_descriptors(feats_r, kpts_r, stride) * mask_r[..., None]
        height, width = feats_l.shape[-2] * stride, feats_l.shape[-1] * stride
        x_l = self._embed(desc_l, kpts_l, scores_l, height, width) * mask_l[..., None]
        x_r = self._embed(desc_r, kpts_r, scores_r, height, width) * mask_r[..., None]
        for self_block, cross_block in zip(self.self_blocks, self.cross_blocks):
            x_l, x_r = self_block(x_l, x_l, mask_l), self_block(x_r, x_r, mask_r)
            x_l, x_r = cross_block(x_l, x_r, mask_r), cross_block(x_r, x_l, mask_l)
        # The final projection and the scores in float32 under mixed precision, as the
        # assignment that reads them (assignment.py); the attention layers above may be bf16.
        with autocast_off(x_l):
            d_l, d_r = self.final_proj(full_precision(x_l)), self.final_proj(full_precision(x_r))
            scores = d_l @ d_r.transpose(1, 2) / math.sqrt(self.dim)
        return log_sinkhorn(scores, self.bin_score, mask_l, mask_r, self.sinkhorn_iters)

    def _embed(
        self, desc: Tensor, kpts: Tensor, scores: Tensor | None, height: int, width: int
    ) -> Tensor:
        """Projected descriptor plus keypoint encoding: ``[B, K, dim]``."""
        position = normalize_keypoints(kpts, height, width).to(desc.dtype)
        if self.use_scores:
            if scores is None:
                scores = torch.ones_like(position[..., 0])
            position = torch.cat([position, scores[..., None].to(desc.dtype)], dim=-1)
        return self.input_proj(self.input_norm(desc)) + self.keypoint_encoder(position)
