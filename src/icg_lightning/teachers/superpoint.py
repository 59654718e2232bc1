"""SuperPoint (DeTone et al., CVPRW 2018), laid out so magicleap's ``superpoint_v1.pth`` loads.

The parameter names and shapes are those of the official checkpoint (a VGG-style encoder
``conv1a..conv4b``, a detector head ``convPa/convPb`` with 65 = 8x8 + 1 "no point" channels and a
descriptor head ``convDa/convDb``; every conv has a bias). The detection recipe follows the
reference: softmax over the 65 channels, drop the dustbin, depth-to-space to full resolution,
NMS with radius ``nms_radius`` (two extra rounds that pick up maxima freed by suppressing the
first ones), threshold, border removal, top-k, and descriptors sampled bilinearly from the
L2-normalised 1/8 map at the keypoints.

Choice where the reference is silent: an image whose sides are not multiples of 8 is padded
with zeros at the bottom/right for the network and the score map is cropped back, so no
keypoint lies in the padding and ``remove_borders`` counts from the real border.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .base import LocalFeatures
from .weights import MAGICLEAP_URL, load_strict, read_state_dict

# (name, in, out, kernel) of every conv, in the checkpoint's order.
SUPERPOINT_LAYERS = (
    ("conv1a", 1, 64, 3),
    ("conv1b", 64, 64, 3),
    ("conv2a", 64, 64, 3),
    ("conv2b", 64, 64, 3),
    ("conv3a", 64, 128, 3),
    ("conv3b", 128, 128, 3),
    ("conv4a", 128, 128, 3),
    ("conv4b", 128, 128, 3),
    ("convPa", 128, 256, 3),
    ("convPb", 256, 65, 1),
    ("convDa", 128, 256, 3),
    ("convDb", 256, 256, 1),
)


def superpoint_nms(scores: Tensor, radius: int) -> Tensor:
    """Zero every score that is not a maximum of its ``(2r+1)^2`` window, SuperPoint's way.

    Plain max-pool NMS, then twice: suppress the windows around the maxima found so far and
    add the maxima of what is left, which recovers points that a stronger neighbour's window
    hid although they are far enough from every kept point.

    Args:
        scores: ``[B,H,W]``.
        radius: NMS radius ``r >= 0``.

    Returns:
        ``[B,H,W]``, the scores at the kept maxima and 0 elsewhere.
    """

    def window_max(x: Tensor) -> Tensor:
        return F.max_pool2d(x[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0]

    is_max = scores == window_max(scores)
    for _ in range(2):
        covered = window_max(is_max.float()) > 0
        rest = scores.masked_fill(covered, 0.0)
        is_max = is_max | ((rest == window_max(rest)) & ~covered)
    return scores * is_max


class SuperPoint(nn.Module):
    """SuperPoint detector + descriptor on grayscale images.

    Args:
        max_keypoints: keep at most this many keypoints (highest scores), ``-1`` = all.
        detection_threshold: a kept maximum must score above it (reference: 0.005).
        nms_radius: NMS radius in pixels (reference: 4).
        remove_borders: drop keypoints closer than this to the border (reference: 4).
        descriptor_dim: 256 in the released model.
    """

    def __init__(
        self,
        max_keypoints: int = -1,
        detection_threshold: float = 0.005,
        nms_radius: int = 4,
        remove_borders: int = 4,
        descriptor_dim: int = 256,
    ) -> None:
        super().__init__()
        self.max_keypoints = max_keypoints
        self.detection_threshold = detection_threshold
        self.nms_radius = nms_radius
        self.remove_borders = remove_borders
        for name, c_in, c_out, k in SUPERPOINT_LAYERS:
            c_out = descriptor_dim if name == "convDb" else c_out
            self.add_module(name, nn.Conv2d(c_in, c_out, k, padding=k // 2))

    def load_weights(self, path: str) -> SuperPoint:
        """Load magicleap's ``superpoint_v1.pth`` strictly; a missing file names where to get it."""
        hint = (
            f"SuperPoint's weights may not be redistributed: download superpoint_v1.pth from "
            f"{MAGICLEAP_URL} and set teacher.superpoint_weights=PATH."
        )
        load_strict(self, read_state_dict(path, hint), path)
        return self

    def dense(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Score map ``[B,H,W]`` (before NMS) and descriptor map ``[B,D,H/8,W/8]`` (normalised).

        Args:
            images: ``[B,1,H,W]`` grayscale in ``[0,1]``.
        """
        height, width = images.shape[-2:]
        x = F.pad(images, (0, -width % 8, 0, -height % 8))
        for stage in ("1", "2", "3", "4"):
            x = F.relu(getattr(self, f"conv{stage}a")(x))
            x = F.relu(getattr(self, f"conv{stage}b")(x))
            if stage != "4":
                x = F.max_pool2d(x, 2, 2)
        cells = F.softmax(self.convPb(F.relu(self.convPa(x))), dim=1)[:, :-1]
        scores = F.pixel_shuffle(cells, 8)[:, 0, :height, :width]
        desc = F.normalize(self.convDb(F.relu(self.convDa(x))), dim=1)
        return scores, desc

    def forward(self, images: Tensor) -> list[LocalFeatures]:
        """Detect and describe; ``images`` ``[B,1,H,W]`` -> one ``LocalFeatures`` per image."""
        height, width = images.shape[-2:]
        dense_scores, desc = self.dense(images)
        scores = superpoint_nms(dense_scores, self.nms_radius)
        inner = torch.ones_like(scores, dtype=torch.bool)
        border = self.remove_borders
        if border > 0:
            inner = torch.zeros_like(scores, dtype=torch.bool)
            inner[:, border : height - border, border : width - border] = True
            scores = scores * inner
        # The interest map before NMS: the heatmap above the threshold, inside the border.
        interest = (dense_scores > self.detection_threshold) & inner
        out = []
        for score_map, desc_map, mask in zip(scores, desc, interest):
            rows, cols = torch.nonzero(score_map > self.detection_threshold, as_tuple=True)
            values = score_map[rows, cols]
            if 0 <= self.max_keypoints < len(values):
                values, top = values.topk(self.max_keypoints)
                rows, cols = rows[top], cols[top]
            kpts = torch.stack([cols, rows], -1).to(images.dtype)
            out.append(LocalFeatures(kpts, values, self.sample(desc_map, kpts), mask))
        return out

    @staticmethod
    def sample(desc_map: Tensor, kpts: Tensor) -> Tensor:
        """Bilinear descriptors ``[N,D]`` at pixel keypoints ``[N,2]`` from a ``[D,h,w]`` map.

        Cell ``c`` of the 1/8 map is centred on pixel ``8c + 3.5``; the reference maps that
        centre to grid sampling with ``align_corners=True`` over ``[3.5, 8w - 4.5]``.
        """
        _, h, w = desc_map.shape
        last = kpts.new_tensor([8 * w - 4.5, 8 * h - 4.5])
        grid = (kpts - 3.5) / last * 2 - 1
        sampled = F.grid_sample(desc_map[None], grid[None, None], align_corners=True)
        return F.normalize(sampled[0, :, 0].t(), dim=-1)
