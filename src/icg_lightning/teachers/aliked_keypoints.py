"""ALIKED's keypoints (kornia's ``DKD``) with the sub-pixel step read only at the keypoints.

``DKD.forward`` picks the keypoints at pixels (strict maxima of a ``2r+1`` window away from the
border, then its threshold or top-K and its keypoint limit), then refines each one by a
soft-argmax over its ``2r+1`` window of scores and reads its score bilinearly at the refined
position. For the windows it unfolds the whole score map (``nn.Unfold``: 25 values for each of
the 8 x 128 x 256 pixels of a training batch, of which it reads a few hundred rows), and it does
the refinement image by image. On 2 CPU threads, the 8 views of the bench's batch, the unfold
alone was 5 of DKD's 10 ms.

``dkd_keypoints`` leaves the choice of the pixels to kornia (``DKD.forward(sub_pixel=False)``,
whose keypoints are those pixels in [-1, 1]) and restates the refinement on the keypoints of all
images at once: each window gathered from the zero-padded map (the unfold's padding), the
soft-argmax with DKD's ``temperature`` and ``hw_grid``, and the score by ``grid_sample`` on the
whole batch with the keypoints of each image padded to the longest list (each output point of
``grid_sample`` is computed alone, so the padding changes nothing). The same arithmetic in the
same order as kornia's; ``tests/test_teachers.py`` compares it with ``DKD.forward``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.rnn import pad_sequence

__all__ = ["dkd_keypoints"]


def dkd_keypoints(dkd: nn.Module, score_map: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """``DKD.forward(score_map)[:2]``: the keypoints and their scores, per image.

    Args:
        dkd: the detector's ``dkd`` (a kornia ``DKD``).
        score_map: ``[B,1,H,W]`` ALIKED scores.

    Returns:
        ``keypoints`` per image ``[N_i,2]`` (x, y) in [-1, 1] and ``scores`` per image ``[N_i]``.
    """
    b, _, h, w = score_map.shape
    pixel_keypoints, _, _ = dkd(score_map, sub_pixel=False)  # kornia's choice of pixels
    counts = [len(k) for k in pixel_keypoints]
    if not sum(counts):
        return list(pixel_keypoints), [score_map.new_zeros(0) for _ in counts]
    device = score_map.device
    wh = torch.tensor([w - 1, h - 1], device=device, dtype=torch.float32)
    # the pixels back from [-1, 1] (kornia made them as pixel / wh * 2 - 1: exact after rounding)
    xy = torch.round((torch.cat(pixel_keypoints).float() + 1.0) / 2.0 * wh).long()
    image = torch.arange(b, device=device).repeat_interleave(torch.tensor(counts, device=device))

    # each keypoint's window, in the unfold's order (row offset major) and with its zero padding
    r, size = dkd.radius, dkd.kernel_size
    padded = F.pad(score_map.detach(), (r, r, r, r))
    pw = w + 2 * r
    offsets = torch.arange(size, device=device)
    window = (offsets[:, None] * pw + offsets[None, :]).reshape(-1)  # [k*k]
    corner = (image * (h + 2 * r) + xy[:, 1]) * pw + xy[:, 0]  # window's top-left, padded map
    patch = padded.reshape(-1)[corner[:, None] + window[None, :]]  # [P, k*k]

    # DKD's soft-argmax, as kornia writes it
    max_v = patch.max(dim=1).values[:, None]
    x_exp = ((patch - max_v) / dkd.temperature).exp()
    x_sum = x_exp.sum(dim=1, keepdim=True)
    residual = x_exp @ dkd.hw_grid / x_sum
    keypoints = (xy.to(torch.float32) + residual) / wh * 2 - 1

    # the scores at the refined keypoints, one grid_sample for the batch
    per_image = list(keypoints.split(counts))
    grid = pad_sequence(per_image, batch_first=True)  # [B, longest, 2], zeros after each list
    sampled = F.grid_sample(
        score_map, grid[:, None].to(score_map.dtype), mode="bilinear", align_corners=True
    )[:, 0, 0]  # [B, longest]
    return per_image, [sampled[i, :n] for i, n in enumerate(counts)]
