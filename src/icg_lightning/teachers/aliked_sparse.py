"""ALIKED's descriptor head (SDDH) reading the feature map only where it looks.

kornia's ``SDDH`` takes the dense, normalised 128-channel feature map of ``extract_dense_map``
and reads it at a few pixels per keypoint: a ``K x K`` window around it (from which a small
network predicts ``M`` sampling offsets) and the 4 neighbours of each of the ``M`` bilinear
samples. For the bench's 8 views of 128x256 that is about a fifth of the map's pixels, yet
building the map (upsampling three branches, concatenating, normalising: 134 MB written and
read) was most of the dense-map time after the rewrites of ``aliked_dense``.

``sparse_descriptors`` computes the same descriptors from the branch maps: each pixel the head
reads is computed alone (``AlikedBranches.at``: the 4 branches upsampled at that pixel,
concatenated, normalised), then the head's steps follow kornia's ``SDDH.forward``: the window
(kornia's own ``get_patches``, run on a map of pixel indices, so its clamping at the border is
ALIKED's), the offset network, the offsets' clamp at a quarter of the long side, the samples
(``grid_sample``'s bilinear weights with ``align_corners=True`` and zeros outside, restated on
the gathered neighbours), the optional DCNv2 mask, ``sf_conv``, the aggregation and the final
normalisation. All keypoints of all images go through each step together (kornia loops over
the images), since every step after the sampling works on each keypoint alone.

The descriptors equal kornia's up to rounding (``tests/test_teachers.py``, against ``SDDH`` on
the dense map, with keypoints at the border and an image with one keypoint).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature.aliked.aliked import get_patches
from torch import Tensor, nn

from .aliked_dense import AlikedBranches, weighted_rows

__all__ = ["sparse_descriptors"]


def sparse_descriptors(
    head: nn.Module, branches: AlikedBranches, keypoints: list[Tensor]
) -> list[Tensor]:
    """kornia ``SDDH.forward(feature_map, keypoints)[0]`` without the dense feature map.

    Args:
        head: the detector's ``desc_head`` (a kornia ``SDDH``).
        branches: ``aliked_branches``' maps of the same images.
        keypoints: per image ``[N_i,2]`` (x, y) in [-1, 1], as DKD returns them.

    Returns:
        Per image ``[N_i,dim]`` L2-normalised descriptors.
    """
    height, width = branches.image_size
    counts = [len(k) for k in keypoints]
    kpts = torch.cat(keypoints).float()
    device = kpts.device
    if not kpts.numel():
        return [kpts.new_zeros(0, head.sf_conv.out_channels) for _ in counts]
    image = torch.arange(len(counts), device=device).repeat_interleave(
        torch.tensor(counts, device=device)
    )
    first_pixel = (image * (height * width))[:, None]  # flat index of each keypoint's image
    wh = torch.tensor([[width - 1, height - 1]], dtype=torch.float32, device=device)
    max_offset = max(height, width) / 4.0
    kpts_wh = (kpts / 2 + 0.5) * wh  # [N,2] pixels
    n = len(kpts)

    # The window: its pixel indices from kornia's own window extraction.
    k = head.kernel_size
    pixel_map = torch.arange(height * width, device=device).view(1, height, width)
    if k > 1:
        window = get_patches(pixel_map, kpts_wh.long(), k).flatten(1)  # [N,k*k], (row, col)
    else:
        xy = kpts_wh.long()
        window = pixel_map[0, xy[:, 1], xy[:, 0]][:, None]
    patch = branches.at((window + first_pixel).flatten()).view(n, k * k, -1)
    patch = patch.transpose(1, 2).flatten(1)  # [N, C*k*k], the order of the conv's weights

    conv_offset, gate, conv_offset_1x1 = head.offset_conv
    offset = F.linear(patch, conv_offset.weight.flatten(1), conv_offset.bias)
    offset = gate(offset[:, :, None, None]).flatten(1)
    offset = F.linear(offset, conv_offset_1x1.weight.flatten(1), conv_offset_1x1.bias)
    offset = offset.clamp(-max_offset, max_offset)
    mask_w = None
    if head.mask:
        offset = offset.view(n, 3, head.n_pos).permute(0, 2, 1)
        mask_w, offset = torch.sigmoid(offset[:, :, -1]), offset[:, :, :-1]
    else:
        offset = offset.view(n, 2, head.n_pos).permute(0, 2, 1)

    # The samples, as grid_sample(bilinear, align_corners=True, zeros) places them.
    grid = 2.0 * (kpts_wh[:, None] + offset) / wh - 1  # [N,M,2] in [-1, 1]
    x = (grid[..., 0] + 1) / 2 * (width - 1)
    y = (grid[..., 1] + 1) / 2 * (height - 1)
    x0, y0 = x.floor(), y.floor()
    corners = []
    for cy, wy in ((y0, y0 + 1 - y), (y0 + 1, y - y0)):
        for cx, wx in ((x0, x0 + 1 - x), (x0 + 1, x - x0)):
            inside = (cx >= 0) & (cx <= width - 1) & (cy >= 0) & (cy <= height - 1)
            index = cy.clamp(0, height - 1).long() * width + cx.clamp(0, width - 1).long()
            corners.append((index + first_pixel, torch.where(inside, wx * wy, 0.0)))
    index = torch.stack([c for c, _ in corners], -1).flatten()  # [N*M*4]
    weight = torch.stack([w for _, w in corners], -1).flatten()
    values, inverse = branches.distinct_at(index)
    # Each sample is a weighted sum of 4 distinct pixels (``weighted_rows``; gathering the 4
    # pixels of every sample and summing them took 9 ms more of the 28 ms this head saves on
    # the bench's batch).
    features = weighted_rows(inverse.view(-1, 4), weight.view(-1, 4), values)
    features = features.view(n, head.n_pos, -1)  # [N,M,C]

    if mask_w is not None:
        features = features * mask_w[:, :, None]
    features = torch.selu_(F.linear(features, head.sf_conv.weight.flatten(1), head.sf_conv.bias))
    if not head.conv2d:
        descriptors = features.flatten(1) @ head.agg_weights.flatten(0, 1)
    else:
        descriptors = F.linear(features.transpose(1, 2).flatten(1), head.convM.weight.flatten(1))
    return list(F.normalize(descriptors, p=2.0, dim=1).split(counts))
