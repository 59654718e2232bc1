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
   is shared by both directions. Padded keypoints are masked out as attention keys. Its MLP,
   and the keypoint encoder's, normalise with LayerNorm where SuperGlue has BatchNorm (the
   block's MLP is LightGlue's: Linear, LayerNorm, GELU, Linear): BatchNorm's statistics would
   mix the keypoints of the whole batch, whose counts vary from crop to crop (6 to 159 in one
   synthetic batch), and differ between training and evaluation; LayerNorm is per keypoint.
5. A final projection, scores ``<d_i, d_j> / sqrt(dim)``, log-domain Sinkhorn with a learned
   dustbin score (see ``assignment.py`` for why Sinkhorn).

That is :class:`AttentionDecoder`. With ``num_layers == 0`` (the paper's ablation) steps 2-4
vanish: :class:`CosineAssignment` gives ``P'`` as the dual softmax of the cosine similarities of
the raw sampled features over a learned temperature, with a learned dustbin score (exactly two
parameters). :func:`make_cross_decoder` picks one from the number of layers.

How the work is laid out (:class:`ViewTokens`): both views of the batch run through every block
at once, as ``2B`` images (left views first), and every per-keypoint layer (the projections,
LayerNorms, MLPs) runs on the real keypoints only, packed into one ``[P, dim]`` sequence. Training
crops hold very different numbers of keypoints (the synthetic 128x256 crops: 6 to 159 in one
batch), so about a third of a padded ``[2B, T]`` layout would be padding and half of its attention
products would be wasted. The attention therefore runs in one of two ways, the same function
(tested against each other and against a view-by-view padded pass):

- **on the CPU, image by image on the packed sequence**: each image's queries, keys and values are
  views of the packed projections (``Tensor.split``, whose backward is one concatenation), one
  unmasked attention call per image, the messages concatenated back. Nothing is padded, masked or
  scattered. On 8 views of a training batch (776 keypoints, 2 threads) one self + cross pair of
  attentions took 5.8 ms forward + backward against 7.7 ms padded, with the scatter to and gather
  from the padded layout counted; on the bench's batch (747 keypoints) the whole decoder with its
  soft loss took 81.9 against 87.5 ms;
- **elsewhere, padded**: one masked attention call on ``[2B, T]`` per block. On a GPU a call per
  image would cost more in kernel launches than the padded products save (an expectation, not
  measured: no GPU here).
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
    "ViewTokens",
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
    This is the convention of SuperPoint's descriptor sampling. It is a convention, not the
    networks' geometry: GwcNet's stride-2 3x3 convolutions (padding 1) centre cell ``u`` near
    input pixel ``s*u`` (the input-gradient centroid of ``gwcnet_cpu``'s cell 12 lies at
    x = 48.2 against the 49.5 assumed here, a review's measurement of 2026-12-21). The offset,
    1.5 px at stride 4, is the same in both views, so left and right descriptors of a
    correspondence stay sampled alike; it was kept so that the committed runs stay comparable.

    Any memory layout: on the CPU ``ICGHeads`` hands channels-last maps, for which
    ``grid_sample`` forward + backward is cheaper (the bench's batch, 2 views of
    4 x 128 x 32 x 64 with 187 keypoints per image, 2 threads, 200 rounds in turn, medians:
    9.0 ms against 15.2 ms NCHW). A gather of the 4 neighbour pixel rows of the channels-last
    map was tried instead and gave 8.4 ms, a gain within the spread, so it was not kept.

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
    """Centre on the image and divide by half its larger side (aspect ratio kept): ``[B,K,2]``.

    LightGlue's scale (coordinates in ``[-1, 1]`` along the larger side); SuperGlue divides by
    0.7 of the larger side, a constant factor that the encoder's first layer absorbs."""
    centre = keypoints.new_tensor([(width - 1) / 2.0, (height - 1) / 2.0])
    return (keypoints - centre) / (max(height, width) / 2.0)


class KeypointEncoder(nn.Module):
    """MLP ``[x, y(, score)] -> dim``: widths 32, 64, then ``dim`` (a shortened form of SuperGlue's
    32, 64, 128, 256, then its descriptor size).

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


class ViewTokens:
    """The keypoints of both views of a batch: padded ``[2B, T]`` for attention, packed ``[P]``
    (the real ones only) for every per-keypoint layer.

    Image ``i < B`` is the left view of pair ``i``, image ``B + i`` its right view; ``T`` is the
    larger of the two views' keypoint counts.

    Args:
        mask_l: ``[B, K]`` bool, False on padding.
        mask_r: ``[B, N]`` bool.
        per_image: run the attention image by image on the packed keypoints (module
            docstring); ``None``: on the CPU only. The per-image counts are read to the host
            once per forward.
    """

    def __init__(self, mask_l: Tensor, mask_r: Tensor, per_image: bool | None = None) -> None:
        self.pairs = mask_l.shape[0]
        self.sizes = (mask_l.shape[1], mask_r.shape[1])  # K, N
        self.length = max(self.sizes)
        self.mask = torch.cat([self.pad(mask_l), self.pad(mask_r)])  # [2B, T]
        self.index = self.mask.flatten().nonzero().squeeze(1)  # [P] into the flattened [2B*T]
        # How the attention runs (module docstring): image by image on the CPU, padded elsewhere.
        self.per_image = mask_l.device.type == "cpu" if per_image is None else per_image
        if self.per_image:
            # Real keypoints per image, in packing order (``index`` is image-major).
            self.counts: list[int] = self.mask.sum(dim=1).tolist()
        else:
            self._keys = {
                False: self._attend(self.mask),
                True: self._attend(self.swap_views(self.mask)),
            }

    def pad(self, x: Tensor) -> Tensor:
        """``[B, K, ...]`` -> ``[B, T, ...]`` with zeros (False) appended along dim 1."""
        missing = self.length - x.shape[1]
        if not missing:
            return x
        return torch.cat([x, x.new_zeros(x.shape[0], missing, *x.shape[2:])], dim=1)

    def pack_views(self, left: Tensor, right: Tensor) -> Tensor:
        """``[B, K, ...]`` and ``[B, N, ...]`` of the two views -> ``[P, ...]``."""
        return self.pack(torch.cat([self.pad(left), self.pad(right)]))

    def unpack_views(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``[P, c]`` -> ``([B, K, c], [B, N, c])``, zeros on padding."""
        padded = self.unpack(x)
        k, n = self.sizes
        return padded[: self.pairs, :k], padded[self.pairs :, :n]

    def pack(self, x: Tensor) -> Tensor:
        """``[2B, T, ...]`` -> ``[P, ...]``: the real keypoints, left views first."""
        return x.flatten(0, 1).index_select(0, self.index)

    def unpack(self, x: Tensor) -> Tensor:
        """``[P, c]`` -> ``[2B, T, c]``, zeros on padding."""
        out = x.new_zeros(self.mask.numel(), x.shape[-1])
        return out.index_copy(0, self.index, x).view(*self.mask.shape, x.shape[-1])

    def swap_views(self, x: Tensor) -> Tensor:
        """Each image's other view: left and right halves of dim 0 exchanged."""
        return torch.cat([x[self.pairs :], x[: self.pairs]])

    def source(self, image: int, cross: bool) -> int:
        """The image whose keypoints image ``image`` attends to: itself, or with ``cross`` the
        other view of its pair."""
        if not cross:
            return image
        return image + self.pairs if image < self.pairs else image - self.pairs

    def keys(self, cross: bool) -> Tensor:
        """``[2B, 1, 1, T]`` bool: which keys each image's queries attend to (its own view's
        keypoints, or with ``cross`` the other view's)."""
        return self._keys[cross]

    @staticmethod
    def _attend(mask: Tensor) -> Tensor:
        # A source with no real keypoint would make every key masked (NaN softmax): let such an
        # image attend to its zeroed padding instead; its rows have no real column anyway.
        empty = ~mask.any(dim=1, keepdim=True)
        return (mask | empty)[:, None, None, :]


class AttentionBlock(nn.Module):
    """Attentional propagation ``x + MLP([x, MHA(x, source)])`` with masked keys.

    The source is the image's own view (self-attention) or its other view (``cross``).

    Args:
        dim: descriptor width (divisible by ``num_heads``).
        num_heads: attention heads.

    Shape:
        ``x [P, dim]`` packed keypoints of both views (:class:`ViewTokens`) -> ``[P, dim]``.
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

    def forward(self, x: Tensor, tokens: ViewTokens, cross: bool = False) -> Tensor:
        q, kv = self.to_q(x), self.to_kv(x)
        if tokens.per_image:
            message = self._attend_per_image(q, kv, tokens, cross)
        else:
            message = self._attend_padded(q, kv, tokens, cross)
        return x + self.mlp(torch.cat([x, self.merge(message)], dim=-1))

    def _attend_padded(self, q: Tensor, kv: Tensor, tokens: ViewTokens, cross: bool) -> Tensor:
        """``[P, dim]`` messages from one masked attention call on the padded ``[2B, T]``."""
        images, length = tokens.mask.shape
        heads, d = self.num_heads, q.shape[-1]
        q = tokens.unpack(q).view(images, length, heads, d // heads).transpose(1, 2)
        kv = tokens.unpack(kv)
        if cross:
            kv = tokens.swap_views(kv)
        key, value = kv.view(images, length, 2, heads, d // heads).permute(2, 0, 3, 1, 4)
        message = F.scaled_dot_product_attention(q, key, value, attn_mask=tokens.keys(cross))
        return tokens.pack(message.transpose(1, 2).reshape(images, length, d))

    def _attend_per_image(self, q: Tensor, kv: Tensor, tokens: ViewTokens, cross: bool) -> Tensor:
        """``[P, dim]`` messages, one unmasked attention call per image on views of the packed
        ``q`` ``[P, dim]`` and ``kv`` ``[P, 2 dim]``. An image whose source has no keypoint gets
        zero messages, as in the padded form (uniform attention over zeroed padding).

        When an image is skipped so, the result is tied to ``q`` and ``kv`` by a zero term: with a
        whole side of the batch empty the projections would otherwise get a gradient of None,
        where the padded call gives them 0, and Adam (which skips None but steps on 0) would
        train the two paths apart."""
        heads, d = self.num_heads, q.shape[-1]
        queries, sources = q.split(tokens.counts), kv.split(tokens.counts)
        messages, skipped = [], False
        for image, query in enumerate(queries):
            n = len(query)
            source = sources[tokens.source(image, cross)]
            if not n or not len(source):
                messages.append(query.new_zeros(n, d))
                skipped = True
                continue
            key, value = source.view(1, len(source), 2, heads, d // heads).permute(2, 0, 3, 1, 4)
            query = query.view(1, n, heads, d // heads).transpose(1, 2)
            message = F.scaled_dot_product_attention(query, key, value)  # [1, heads, n, d/heads]
            messages.append(message[0].transpose(0, 1).reshape(n, d))
        out = torch.cat(messages)
        if skipped and torch.is_grad_enabled():
            out = out + 0.0 * (q.sum() + kv.sum())
        return out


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
        sinkhorn_iters: Sinkhorn iterations. 20 (the paper is silent): the default of
            SuperGlue's ``match_pairs.py``; its model's default, 100, is kept by the SuperGlue
            teacher. Measured on ``[4, 150, 150]`` scores with 100 planted pairs: 20 and 100
            iterations give the same ``P'`` to float precision while the planted pairs score up to
            5 above the rest, and differ by up to 0.026 (real rows sum to 1 within 3.4 %) at 15.
        use_scores: feed the teacher's keypoint scores to the keypoint encoder (as SuperGlue does).

    ``per_image_attention`` (attribute): how the attention runs, see :class:`ViewTokens`
    (``None``: image by image on the CPU, padded elsewhere).
    """

    per_image_attention: bool | None = None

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
        tokens = ViewTokens(mask_l, mask_r, self.per_image_attention)
        desc = tokens.pack_views(
            sample_descriptors(feats_l, kpts_l, stride), sample_descriptors(feats_r, kpts_r, stride)
        )
        kpts = tokens.pack_views(kpts_l, kpts_r)
        kp_scores = None
        if self.use_scores:
            kp_scores = tokens.pack_views(
                torch.ones_like(kpts_l[..., 0]) if scores_l is None else scores_l,
                torch.ones_like(kpts_r[..., 0]) if scores_r is None else scores_r,
            )
        height, width = feats_l.shape[-2] * stride, feats_l.shape[-1] * stride
        x = self._embed(desc, kpts, kp_scores, height, width)
        for self_block, cross_block in zip(self.self_blocks, self.cross_blocks):
            x = self_block(x, tokens)
            x = cross_block(x, tokens, cross=True)
        # The final projection and the scores in float32 under mixed precision, as the
        # assignment that reads them (assignment.py); the attention layers above may be bf16.
        with autocast_off(x):
            d_l, d_r = tokens.unpack_views(self.final_proj(full_precision(x)))
            scores = d_l @ d_r.transpose(1, 2) / math.sqrt(self.dim)
        return log_sinkhorn(scores, self.bin_score, mask_l, mask_r, self.sinkhorn_iters)

    def _embed(
        self, desc: Tensor, kpts: Tensor, scores: Tensor | None, height: int, width: int
    ) -> Tensor:
        """Projected descriptor plus keypoint encoding.

        Shape:
            ``desc [..., C]``, ``kpts [..., 2]``, ``scores [...]`` (``None`` without
            ``use_scores``) -> ``[..., dim]``.
        """
        position = normalize_keypoints(kpts, height, width).to(desc.dtype)
        if self.use_scores:
            position = torch.cat([position, scores[..., None].to(desc.dtype)], dim=-1)
        return self.input_proj(self.input_norm(desc)) + self.keypoint_encoder(position)
