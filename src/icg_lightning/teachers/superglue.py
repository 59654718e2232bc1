"""SuperGlue (Sarlin et al., CVPR 2020) and the paper's teacher, SuperPoint + SuperGlue.

Laid out so that magicleap's ``superglue_indoor.pth`` / ``superglue_outdoor.pth`` load with
``strict=True``. Facts of that layout (read from the reference, re-implemented here):

- ``kenc.encoder``: 1x1 Conv1d MLP ``3 -> 32 -> 64 -> 128 -> 256 -> 256`` on ``(x, y, score)``,
  BatchNorm1d + ReLU after every conv but the last (Sequential indices 0, 3, 6, 9, 12 = convs);
- ``gnn.layers.{0..17}``: 9 (self, cross) pairs of attentional propagation, each with
  ``attn.proj.{0,1,2}`` (q, k, v) and ``attn.merge`` 1x1 convs (4 heads, channel ``c`` of a
  projection is dimension ``c // 4`` of head ``c % 4``), then ``mlp``: ``512 -> 512 -> 256``
  with BatchNorm1d + ReLU in between;
- ``final_proj`` 1x1 conv and a scalar learned dustbin score ``bin_score``.

The assignment is log-space Sinkhorn on the score matrix bordered by the dustbin score, with
marginals ``1`` for each keypoint and ``n`` / ``m`` for the dustbins, 100 iterations; the
result, scaled by ``m + n``, has rows of real keypoints summing to 1 (up to convergence: the
last half-step fixes the columns exactly).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .base import LocalFeatures, Teacher
from .superpoint import SuperPoint
from .weights import MAGICLEAP_URL, load_strict, read_state_dict


class PointwiseConv(nn.Conv1d):
    """A kernel-1 ``Conv1d`` (the checkpoint's layout, weight ``[out,in,1]``) run as a matmul.

    Why: on CPU, torch's Conv1d on ``[1,512,N]`` took ~50 ms where the same product as
    ``F.linear`` took 0.5 ms (measured here, 2 threads); the numbers are the same.
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(c_in, c_out, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        """``[B,in,N]`` -> ``[B,out,N]``."""
        return F.linear(x.transpose(1, 2), self.weight[..., 0], self.bias).transpose(1, 2)


def conv_mlp(channels: list[int]) -> nn.Sequential:
    """1x1 convs with BatchNorm1d + ReLU between them (not after the last)."""
    layers: list[nn.Module] = []
    for i, (c_in, c_out) in enumerate(zip(channels[:-1], channels[1:])):
        layers.append(PointwiseConv(c_in, c_out))
        if i < len(channels) - 2:
            layers += [nn.BatchNorm1d(c_out), nn.ReLU()]
    return nn.Sequential(*layers)


class KeypointEncoder(nn.Module):
    """MLP embedding of normalised ``(x, y)`` and detection score into descriptor space."""

    def __init__(self, dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.encoder = conv_mlp([3, *hidden, dim])
        nn.init.zeros_(self.encoder[-1].bias)

    def forward(self, kpts: Tensor, scores: Tensor) -> Tensor:
        """``kpts`` ``[B,N,2]``, ``scores`` ``[B,N]`` -> ``[B,D,N]``."""
        return self.encoder(torch.cat([kpts.transpose(1, 2), scores[:, None]], 1))


class MultiHeadAttention(nn.Module):
    """Multi-head dot-product attention on ``[B,D,N]`` tensors with 1x1-conv projections."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.proj = nn.ModuleList(PointwiseConv(dim, dim) for _ in range(3))
        self.merge = PointwiseConv(dim, dim)

    def forward(self, x: Tensor, source: Tensor) -> Tensor:
        """Queries from ``x`` ``[B,D,N]``, keys / values from ``source`` ``[B,D,M]``."""
        b, d = x.shape[:2]
        # Channel c belongs to head c % heads: the checkpoint's projections are trained so.
        q, k, v = (
            p(t).view(b, d // self.heads, self.heads, -1)
            for p, t in zip(self.proj, (x, source, source))
        )
        attn = torch.einsum("bchn,bchm->bhnm", q, k).div(q.shape[1] ** 0.5).softmax(-1)
        return self.merge(torch.einsum("bhnm,bchm->bchn", attn, v).reshape(b, d, -1))


class AttentionalPropagation(nn.Module):
    """One message-passing layer: ``delta = MLP([x, attention(x, source)])``."""

    def __init__(self, dim: int, heads: int = 4) -> None:
        super().__init__()
        self.attn = MultiHeadAttention(dim, heads)
        self.mlp = conv_mlp([2 * dim, 2 * dim, dim])
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: Tensor, source: Tensor) -> Tensor:
        return self.mlp(torch.cat([x, self.attn(x, source)], 1))


def log_optimal_transport(scores: Tensor, bin_score: Tensor, iters: int) -> Tensor:
    """Log-space Sinkhorn with dustbins.

    Args:
        scores: ``[B,M,N]`` similarity.
        bin_score: scalar dustbin score.
        iters: Sinkhorn iterations.

    Returns:
        ``[B,M+1,N+1]`` log-assignment, scaled by ``M + N`` so a real row sums to 1 (in prob.).
    """
    b, m, n = scores.shape
    bordered = torch.cat(
        [torch.cat([scores, bin_score.expand(b, m, 1)], 2), bin_score.expand(b, 1, n + 1)], 1
    )
    log_total = torch.tensor(float(m + n), dtype=scores.dtype, device=scores.device).log()
    ones_m, ones_n = scores.new_zeros(m), scores.new_zeros(n)
    log_mu = torch.cat([ones_m, scores.new_tensor([float(n)]).log()]) - log_total
    log_nu = torch.cat([ones_n, scores.new_tensor([float(m)]).log()]) - log_total
    u, v = scores.new_zeros(b, m + 1), scores.new_zeros(b, n + 1)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(bordered + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(bordered + u[:, :, None], dim=1)
    return bordered + u[:, :, None] + v[:, None, :] + log_total


class SuperGlue(nn.Module):
    """SuperGlue matcher.

    Args:
        descriptor_dim: 256 (SuperPoint's).
        keypoint_encoder: hidden sizes of the keypoint MLP.
        layer_pairs: number of (self, cross) layer pairs, 9 in the released models.
        sinkhorn_iterations: 100 in the released models.
    """

    def __init__(
        self,
        descriptor_dim: int = 256,
        keypoint_encoder: tuple[int, ...] = (32, 64, 128, 256),
        layer_pairs: int = 9,
        sinkhorn_iterations: int = 100,
    ) -> None:
        super().__init__()
        self.descriptor_dim = descriptor_dim
        self.sinkhorn_iterations = sinkhorn_iterations
        self.layer_names = ["self", "cross"] * layer_pairs
        self.kenc = KeypointEncoder(descriptor_dim, list(keypoint_encoder))
        self.gnn = nn.Module()
        self.gnn.layers = nn.ModuleList(
            AttentionalPropagation(descriptor_dim) for _ in self.layer_names
        )
        self.final_proj = PointwiseConv(descriptor_dim, descriptor_dim)
        self.bin_score = nn.Parameter(torch.tensor(1.0))

    def load_weights(self, path: str) -> SuperGlue:
        """Load magicleap's ``superglue_{indoor,outdoor}.pth`` strictly."""
        hint = (
            f"SuperGlue's weights may not be redistributed: download superglue_outdoor.pth or "
            f"superglue_indoor.pth from {MAGICLEAP_URL} and set teacher.superglue_weights=PATH."
        )
        load_strict(self, read_state_dict(path, hint), path)
        return self

    @staticmethod
    def normalize_keypoints(kpts: Tensor, size: tuple[int, int]) -> Tensor:
        """Centre on the image and divide by 0.7 x the long side (the reference's convention)."""
        height, width = size
        wh = kpts.new_tensor([width, height])
        return (kpts - wh / 2) / (0.7 * max(height, width))

    def forward(self, kpts0, scores0, desc0, kpts1, scores1, desc1, size) -> Tensor:
        """Log-assignment ``[B,M+1,N+1]``.

        Args:
            kpts0, kpts1: ``[B,M,2]``, ``[B,N,2]`` pixels; scores ``[B,M]``, ``[B,N]``;
            desc0, desc1: ``[B,D,M]``, ``[B,D,N]``; size: image ``(h, w)``.
        """
        d0 = desc0 + self.kenc(self.normalize_keypoints(kpts0, size), scores0)
        d1 = desc1 + self.kenc(self.normalize_keypoints(kpts1, size), scores1)
        for layer, name in zip(self.gnn.layers, self.layer_names):
            src0, src1 = (d1, d0) if name == "cross" else (d0, d1)
            d0, d1 = d0 + layer(d0, src0), d1 + layer(d1, src1)
        m0, m1 = self.final_proj(d0), self.final_proj(d1)
        scores = torch.einsum("bdm,bdn->bmn", m0, m1) / self.descriptor_dim**0.5
        return log_optimal_transport(scores, self.bin_score, self.sinkhorn_iterations)


class SuperPointSuperGlue(Teacher):
    """The paper's teacher: SuperPoint + SuperGlue, weights from local paths (magicleap files).

    Args:
        superpoint_weights: path to ``superpoint_v1.pth``.
        superglue_weights: path to ``superglue_outdoor.pth`` or ``superglue_indoor.pth``.
        max_keypoints, detection_threshold, nms_radius, remove_borders: SuperPoint's options
            (reference: threshold 0.005, NMS radius 4, border 4).
        sinkhorn_iterations: 100 as released.
        resize: see ``Teacher``; SuperPoint always sees grayscale.
        load: ``False`` keeps random weights (tests of the layout only).
    """

    in_channels = 1

    def __init__(
        self,
        superpoint_weights: str | None,
        superglue_weights: str | None,
        max_keypoints: int = 512,
        detection_threshold: float = 0.005,
        nms_radius: int = 4,
        remove_borders: int = 4,
        sinkhorn_iterations: int = 100,
        input_mode: str = "gray",
        resize: float | int | None = None,
        load: bool = True,
        cache: str | None = None,
        cache_keypoints: int = 2048,
    ) -> None:
        super().__init__(max_keypoints, input_mode, resize, cache, cache_keypoints)
        self.detector = SuperPoint(max_keypoints, detection_threshold, nms_radius, remove_borders)
        self.matcher = SuperGlue(sinkhorn_iterations=sinkhorn_iterations)
        if load:
            self.detector.load_weights(str(superpoint_weights))
            self.matcher.load_weights(str(superglue_weights))
        self.freeze()

    def detect(self, images: Tensor) -> list[LocalFeatures]:
        return self.detector(images)

    def match(self, feats0: LocalFeatures, feats1: LocalFeatures, size: tuple[int, int]) -> Tensor:
        """``exp`` of SuperGlue's log-assignment ``[m+1,n+1]``, corner zeroed."""
        log = self.matcher(
            feats0.keypoints[None],
            feats0.scores[None],
            feats0.descriptors.t()[None],
            feats1.keypoints[None],
            feats1.scores[None],
            feats1.descriptors.t()[None],
            size,
        )
        probs = log[0].exp()
        probs[-1, -1] = 0.0
        return probs
