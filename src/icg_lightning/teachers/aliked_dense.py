"""ALIKED's dense maps computed with less memory traffic, equal to kornia's up to rounding.

kornia's ``ALIKED.extract_dense_map`` builds the full-resolution 128-channel map
``x1234 = cat(y1, up2(y2), up8(y3), up32(y4))`` (each ``y`` 32 channels), runs the score head
on it and normalises it per pixel. At a training batch (8 views of 128x256) that map is 134 MB,
and it is read and written several times: upsampling, concatenation, a 1x1 convolution, a layout
copy, a norm and a division. Three rewrites that change only the rounding remove most of those
passes and of the layout copies:

1. **The score head's first layer is a 1x1 convolution, and it commutes with the bilinear
   upsampling.** Both are linear (and bilinear weights sum to 1, so a bias would pass through), so
   ``W @ cat(y1, up(y2), ...) = W1 y1 + up(W2 y2) + up(W3 y3) + up(W4 y4)``: the coarse
   maps are projected to the head's 8 channels *before* they are upsampled, and the 128-channel
   map is never read by a convolution.
2. **On the CPU the feature map is assembled channels-last and normalised in place** over its
   contiguous channel axis (kornia's CPU path normalises an NHWC copy of the NCHW map); on other
   devices it is the NCHW concatenation normalised over dim 1, as kornia does there (its
   docstring: NHWC is slower on CUDA).
3. **On the CPU the backbone runs channels-last**: the padded input is made NHWC, so oneDNN's
   convolutions of blocks 1 and 2 and of the heads run in their native layout instead of
   reordering an NCHW map at every layer (the deformable blocks 3 and 4 return NCHW; their
   maps are 1/64 and 1/1024 of the pixels).

Measured on 2 CPU threads, 8 views of 128x256 (the bench's synthetic batch), the two in turn in
one process, medians of 12 calls, with the entry points' allocator setting
(``utils.keep_freed_memory``): kornia's ``extract_dense_map(channels_last=True)`` 0.165 s,
rewrites 1 and 2 0.137 s, all three 0.117 s; with rewrites 1 and 2, the whole teacher
(detection, interest maps, LightGlue on 4 pairs) 0.371 -> 0.346 s.
Without that setting, where every large tensor is a fresh ``mmap``, the gap is wider (kornia's
``ALIKED.forward`` 0.351 s against ``AlikedLightGlue.detect`` 0.262 s). The outputs differ by
rounding only: score map and features within 3e-6; on that batch the keypoint masks and interest
maps are identical, keypoints within 2e-5 px and the assignment within 1e-4
(``tests/test_teachers.py`` checks keypoints, scores and descriptors against kornia's
``ALIKED.forward``).

4. **The backbone's blocks, rewritten for inference** (``aliked_blocks``): the BatchNorms of
   the plain blocks 1 and 2 folded into their convolutions (rounding only), the deformable
   blocks 3 and 4 without kornia's NaN guard (bit for bit); the four SELUs in place, and on
   the CPU the 8-channel projections of branches 2-4 made channels-last before their
   upsampling, so that it and the in-place sum into the channels-last logits run in one layout
   (rounding only). With these ``aliked_branches`` took 66.8 against 74.2 ms on the bench's
   batch size (one process, the two in turn, 30 calls, medians; 99.9 against 108.2 ms in a
   later, slower run); score map within 5e-6 of the code before, branch maps within 2e-5.

The teacher no longer builds the dense feature map at all: ``aliked_branches`` stops at the
four branch maps (``AlikedBranches``) and the score map, and the descriptor head reads the
feature map only at the pixels it samples (``AlikedBranches.at``, ``aliked_sparse``): 0.112 s
against 0.140 s for the detection with the dense map, in one run. ``AlikedBranches.dense`` and
``aliked_dense_maps`` remain the reference the tests compare with kornia's.

The module reads the layers of a kornia ``ALIKED`` by their checkpoint names (``block1`` ...
``block4``, ``conv1`` ... ``conv4``, ``score_head``), the names its state dict is loaded by; the
pooling, the activation (SELU) and the upsampling (bilinear, ``align_corners=True``) are
ALIKED's, restated here; the padding to multiples of 32 is kornia's own ``InputPadder``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature.aliked.aliked import InputPadder
from torch import Tensor, nn

from .aliked_blocks import backbone_block

# ALIKED pads its input to a multiple of the backbone's total stride.
ALIKED_STRIDE = 32


class AlikedBranches:
    """ALIKED's four branch maps before upsampling, and the pixels of the image among them.

    ``x1234`` (module docstring) is ``cat`` of these maps upsampled to the padded input size,
    cropped to the image and normalised per pixel. ``dense`` builds it whole; ``at`` gives its
    values at chosen pixels only, which is all the descriptor head reads
    (``aliked_sparse.sparse_descriptors``).

    Args:
        maps: ``[B,c_i,h_i,w_i]`` per branch (``c_i`` 32 for every released ALIKED), the first at
            the padded input size ``padded_size``.
        padder: the ``InputPadder`` that padded the input.
        image_size: ``(H, W)`` of the input before padding.
        channels_last: how ``dense`` assembles the map (module docstring, rewrite 2).
    """

    def __init__(
        self,
        maps: list[Tensor],
        padder: InputPadder,
        image_size: tuple[int, int],
        channels_last: bool,
    ) -> None:
        self.maps, self.padder, self.channels_last = maps, padder, channels_last
        self.image_size = image_size
        self.padded_size = tuple(maps[0].shape[-2:])
        # Where the image lies in the padded grid, read off kornia's own unpad.
        rows = torch.arange(self.padded_size[0])[:, None].expand(*self.padded_size)
        cols = torch.arange(self.padded_size[1])[None, :].expand(*self.padded_size)
        self.top, self.left = int(padder.unpad(rows)[0, 0]), int(padder.unpad(cols)[0, 0])
        self._rows: list[Tensor] | None = None  # each map as [B*h*w, c] pixel rows, for ``at``

    def pixel_rows(self) -> list[Tensor]:
        """Each map as ``[B*h_i*w_i, c_i]`` rows of pixels: a view of a channels-last map, one
        copy (made once) of an NCHW one."""
        if self._rows is None:
            self._rows = [y.permute(0, 2, 3, 1).reshape(-1, y.shape[1]) for y in self.maps]
        return self._rows

    def upsample(self, y: Tensor) -> Tensor:
        """One branch map at the padded input size (ALIKED's bilinear, ``align_corners=True``)."""
        if tuple(y.shape[-2:]) == self.padded_size:
            return y
        return F.interpolate(y, size=self.padded_size, mode="bilinear", align_corners=True)

    def dense(self) -> Tensor:
        """The normalised feature map ``[B,dim,H,W]``, as ``extract_dense_map`` returns it."""
        if self.channels_last:
            # the deformable blocks 3 and 4 return NCHW; their maps are tiny to convert
            ys = [y.contiguous(memory_format=torch.channels_last) for y in self.maps]
            features = torch.cat([self.upsample(y) for y in ys], dim=1)
            pixels = features.permute(0, 2, 3, 1)  # a view: [B,H,W,C], C contiguous
            norm = torch.linalg.vector_norm(pixels, dim=-1, keepdim=True).clamp_min_(1e-12)
            pixels.div_(norm)
        else:
            features = torch.cat([self.upsample(y) for y in self.maps], dim=1)
            features = F.normalize(features, p=2.0, dim=1)
        return self.padder.unpad(features)

    def at(self, index: Tensor) -> Tensor:
        """``dense()`` at some pixels: ``[P,dim]`` for flat indices ``[P]`` into ``[B,H,W]``.

        Each upsampled value is computed as ``F.interpolate`` does on the CPU (source position
        ``dst * (in - 1) / (out - 1)`` in float32, the lower neighbour by truncation, the upper
        one clamped to the map, weights ``1 - l`` and ``l`` on each axis), so it equals the
        dense map's value up to rounding. Each value is the sum of its four neighbours weighted
        by the products of the axis weights, one ``weighted_rows`` call per branch (first as a
        sparse matrix product: on the bench's batch, 39,460 distinct pixels, the descriptor
        head took 24 against 26 ms with four gathers and three ``torch.lerp`` per branch).
        """
        values, inverse = self.distinct_at(index)
        return values[inverse]

    def distinct_at(self, index: Tensor) -> tuple[Tensor, Tensor]:
        """``at`` computing each distinct pixel once: ``values`` ``[U,dim]`` of the distinct
        pixels and ``inverse`` ``[P]``, with ``at(index) == values[inverse]`` (neighbouring
        samples share some pixels: on the bench's batch the descriptor head's 47,808 sample
        corners are 39,506 distinct pixels)."""
        index, inverse = torch.unique(index, return_inverse=True)
        height, width = self.image_size
        image = index // (height * width)
        row = (index // width) % height + self.top
        col = index % width + self.left
        parts = []
        for y, pixels in zip(self.maps, self.pixel_rows()):
            h, w = y.shape[-2:]
            first = image * h  # first row of each pixel's image in the stacked maps
            if (h, w) == self.padded_size:
                parts.append(pixels.index_select(0, (first + row) * w + col))
                continue
            r0, r1, lr = _source_pixels(row, h, self.padded_size[0])
            c0, c1, lc = _source_pixels(col, w, self.padded_size[1])
            rows0, rows1 = (first + r0) * w, (first + r1) * w
            # The 4 neighbours' weighted sum in one pass over the output (``weighted_rows``)
            # instead of 4 gathers and 3 interpolations.
            columns = torch.stack([rows0 + c0, rows0 + c1, rows1 + c0, rows1 + c1], 1)
            lr, lc = lr[:, 0], lc[:, 0]
            weights = torch.stack([(1 - lr) * (1 - lc), (1 - lr) * lc, lr * (1 - lc), lr * lc], 1)
            parts.append(weighted_rows(columns, weights, pixels))
        # ``F.normalize``'s division, in place on the new matrix (the same values bit for bit)
        values = torch.cat(parts, dim=1)
        norm = torch.linalg.vector_norm(values, dim=1, keepdim=True).clamp_min_(1e-12)
        return values.div_(norm), inverse


def weighted_rows(columns: Tensor, weights: Tensor, table: Tensor) -> Tensor:
    """``[P, C]``: row ``p`` is ``sum_k weights[p, k] * table[columns[p, k]]`` (``columns`` and
    ``weights`` ``[P, k]``, ``table`` ``[N, C]``; a column repeated at the map's edge adds up,
    as the tests' border pixels check).

    ``F.embedding_bag`` in sum mode with per-sample weights computes exactly this without
    materialising the ``[P, k, C]`` gather. It replaced the product of a sparse CSR ``[P, N]``
    matrix with ``table`` (the same sums, in another rounding: within 1e-6): on 2 threads,
    18,448 rows of 4 entries from a ``[60822, 128]`` table (the descriptor head's samples on
    Motorcycle crops) took 1.9-2.1 against 6.7-6.8 ms (AMD EPYC, one process, medians), the
    CSR product paying for a zero-filled output and a layout copy.
    """
    return F.embedding_bag(columns, table, per_sample_weights=weights.to(table.dtype), mode="sum")


def _source_pixels(dst: Tensor, size_in: int, size_out: int) -> tuple[Tensor, Tensor, Tensor]:
    """Neighbours ``[P]`` and weight ``[P,1]`` of output pixels ``dst`` in a bilinear,
    ``align_corners=True`` upsampling from ``size_in`` to ``size_out`` (PyTorch's CPU formula)."""
    scale = (size_in - 1) / (size_out - 1) if size_out > 1 else 0.0
    src = dst.to(torch.float32) * torch.tensor(scale, dtype=torch.float32, device=dst.device)
    low = src.long()  # src >= 0: truncation is the floor
    high = torch.where(low < size_in - 1, low + 1, low)
    return low, high, (src - low)[:, None]


def aliked_branches(
    detector: nn.Module, images: Tensor, channels_last: bool | None = None
) -> tuple[AlikedBranches, Tensor]:
    """ALIKED's branch maps (``AlikedBranches``) and its score map ``[B,1,H,W]`` in (0, 1).

    Args:
        detector: a kornia ``ALIKED`` (any of its configurations: the channel split of the score
            head's first layer is read from ``conv1`` ... ``conv4``).
        images: ``[B,3,H,W]`` float in [0, 1].
        channels_last: run the backbone and assemble a dense feature map channels-last
            (``None``: on the CPU only, see the module docstring).
    """
    if channels_last is None:
        channels_last = images.device.type == "cpu"
    padder = InputPadder(*images.shape[-2:], ALIKED_STRIDE)  # ALIKED's own (replicate, centred)
    x = padder.pad(images)
    if channels_last:
        # (3) oneDNN's convolutions run channels-last natively; an NCHW input is reordered at
        # every layer. The weights can stay NCHW: oneDNN reorders those once per call, cheaply.
        x = x.contiguous(memory_format=torch.channels_last)

    # (4) the backbone's blocks: BatchNorms folded into blocks 1 and 2, the deformable blocks
    # 3 and 4 without kornia's NaN-guard copies (``aliked_blocks``)
    x1 = backbone_block(detector.block1, x)
    x2 = backbone_block(detector.block2, F.avg_pool2d(x1, 2))
    x3 = backbone_block(detector.block3, F.avg_pool2d(x2, 4))
    x4 = backbone_block(detector.block4, F.avg_pool2d(x3, 4))
    projections = (detector.conv1, detector.conv2, detector.conv3, detector.conv4)
    # SELU in place on each projection's fresh output (the same values as ``torch.selu``)
    ys = [torch.selu_(conv(xi)) for conv, xi in zip(projections, (x1, x2, x3, x4))]
    branches = AlikedBranches(ys, padder, tuple(images.shape[-2:]), channels_last)

    # (1) the first 1x1 layer of the score head, applied per branch before the upsampling
    first, *rest = detector.score_head
    weights = first.weight.split([y.shape[1] for y in ys], dim=1)
    logits = F.conv2d(ys[0], weights[0])  # the first branch is at the padded size
    for y, w in zip(ys[1:], weights[1:]):
        projected = F.conv2d(y, w)
        if channels_last:
            # (3) branches 3 and 4 come NCHW out of the deformable blocks: upsampled in that
            # layout they would be added to the channels-last logits across layouts (a strided
            # pass); their 8-channel projections are tiny to convert
            projected = projected.contiguous(memory_format=torch.channels_last)
        logits.add_(branches.upsample(projected))  # in place: the same sums as ``sum``
    if first.bias is not None:  # ALIKED's has none; a bias would pass through the upsampling
        logits = logits + first.bias.view(-1, 1, 1)
    for layer in rest:
        logits = layer(logits)
    return branches, padder.unpad(torch.sigmoid(logits))


def aliked_dense_maps(
    detector: nn.Module, images: Tensor, channels_last: bool | None = None
) -> tuple[Tensor, Tensor]:
    """ALIKED's L2-normalised feature map and score map, as ``extract_dense_map`` returns them.

    Args:
        detector, images, channels_last: as ``aliked_branches``; with ``channels_last`` the
            feature map is assembled channels-last and normalised in place (rewrite 2).

    Returns:
        ``feature_map`` ``[B,dim,H,W]`` (channels-last strides with ``channels_last``) and
        ``score_map`` ``[B,1,H,W]`` in (0, 1).
    """
    branches, score_map = aliked_branches(detector, images, channels_last)
    return branches.dense(), score_map
