"""Ground-truth keypoint correspondences from the left disparity (the paper's ``P^gt``, ``U^gt``).

Rules (one image pair; keypoints are (x, y) input pixels, integer = pixel centre):

- The disparity at a left keypoint is read at its NEAREST pixel, not bilinearly: interest points
  sit on edges and corners, i.e. on depth discontinuities, where a bilinear blend gives a
  disparity of neither surface, and ``valid`` / ``occ`` are per-pixel statements. A keypoint whose
  nearest pixel has no valid GT is IGNORED (neither matched nor unmatched).
- A valid left keypoint is UNMATCHED if it is occluded (``occ`` at its pixel) or its warp
  ``(x - d, y)`` leaves the image (``x - d < -0.5`` or ``> W - 0.5``).
- Otherwise let ``j`` be the right keypoint nearest (Euclidean) to the warp, at distance ``e``:
  MATCH ``(i, j)`` if ``e <= match_tol`` and ``i`` is also the warped left keypoint nearest to
  ``j`` (mutual); UNMATCHED if ``e > unmatched_tol`` (or there is no right keypoint); IGNORED
  in between, or when within ``match_tol`` but not mutual (ambiguous).
- A right keypoint is UNMATCHED if no warped left keypoint of the previous step lies within
  ``unmatched_tol`` of it and none without valid GT could be its partner (such a keypoint is
  seen somewhere on the half-line ``(x - d, y)``, ``d >= 0``: a right keypoint within
  ``unmatched_tol`` of it is not proven unmatched; the paper's ``U_r`` warps left points, and
  these cannot be warped), but ONLY when the GT is
  dense: with sparse GT (KITTI's LiDAR) the left point that sees it may simply carry no label.
  (Before 2026-12-21 the partner of such a left keypoint, e.g. on a SceneFlow object at
  ``d >= 192``, was labelled unmatched and pushed to the dustbin by the hard loss.) Dense is given, or derived per image as
  ``valid.mean() >= dense_threshold`` (0.9: SceneFlow's ``disp < 192`` mask is ~all pixels,
  KITTI's is ~20-35 %).

Default tolerances 2 px / 5 px: stereo GT at a detector's keypoint is accurate to about a pixel,
so a true correspondence misses its warp mainly by the detector's repeatability (1-2 px); 5 px
matches SuperGlue/glue-factory's negative threshold and stays at or above the NMS spacing of the
teachers (SuperPoint: radius 4), so a point beyond it really has no partner.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["batched_ground_truth", "ground_truth_matches", "left_occlusion", "target_to_indices"]


def left_occlusion(sample: Mapping[str, Any]) -> Tensor | None:
    """The left pixels that the right view cannot see (bool, ``valid``'s shape), or None.

    The data contract states occlusion in one of two ways: SceneFlow and the synthetic set give
    ``occ`` itself (from their two disparities), KITTI (``disp_noc``) and Middlebury
    (``mask0nocc``) give ``noc_valid``, the non-occluded part of ``valid``; there the occluded
    pixels are ``valid & ~noc_valid``. None when the sample says neither (Motorcycle), so no
    keypoint is unmatched for being occluded. ``occ`` wins when both are given.
    """
    if sample.get("occ") is not None:
        return sample["occ"].bool()
    if sample.get("noc_valid") is not None:
        return sample["valid"].bool() & ~sample["noc_valid"].bool()
    return None


def ground_truth_matches(
    kpts_l: Tensor,
    kpts_r: Tensor,
    disp_l: Tensor,
    valid_l: Tensor,
    occ_l: Tensor | None = None,
    match_tol: float = 2.0,
    unmatched_tol: float = 5.0,
    dense: bool | None = None,
    dense_threshold: float = 0.9,
    right_shift_y: float = 0.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Matches and unmatched keypoints of ONE pair (rules in the module docstring).

    Args:
        kpts_l: ``[K, 2]`` left keypoints (x, y).
        kpts_r: ``[N, 2]`` right keypoints (x, y).
        disp_l: ``[H, W]`` left disparity, ``x_right = x_left - disp``.
        valid_l: ``[H, W]`` bool.
        occ_l: optional ``[H, W]`` bool, left pixels not visible in the right view.
        match_tol: max distance (px) of a match.
        unmatched_tol: min distance (px) that proves a keypoint unmatched.
        dense: whether the GT is dense; ``None`` derives it from ``valid_l``.
        dense_threshold: valid fraction from which GT counts as dense.
        right_shift_y: vertical offset of the right view (augmentation), see
            :func:`batched_ground_truth`.

    Returns:
        ``matches`` LongTensor ``[M, 2]`` (left index, right index), ``unmatched_l``
        LongTensor ``[U]``, ``unmatched_r`` LongTensor ``[V]``, all sorted.
    """
    target = batched_ground_truth(
        kpts_l[None],
        kpts_r[None],
        torch.ones(1, kpts_l.shape[0], dtype=torch.bool, device=kpts_l.device),
        torch.ones(1, kpts_r.shape[0], dtype=torch.bool, device=kpts_r.device),
        disp_l[None],
        valid_l[None],
        None if occ_l is None else occ_l[None],
        match_tol=match_tol,
        unmatched_tol=unmatched_tol,
        dense=dense,
        dense_threshold=dense_threshold,
        right_shift_y=right_shift_y,
    )
    return target_to_indices(target[0])


def target_to_indices(target: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``[K+1, N+1]`` bool target of one pair -> ``(matches [M,2], unmatched_l [U], unmatched_r [V])``."""
    matches = target[:-1, :-1].nonzero()
    unmatched_l = target[:-1, -1].nonzero()[:, 0]
    unmatched_r = target[-1, :-1].nonzero()[:, 0]
    return matches, unmatched_l, unmatched_r


def batched_ground_truth(
    kpts_l: Tensor,
    kpts_r: Tensor,
    mask_l: Tensor,
    mask_r: Tensor,
    disp: Tensor,
    valid: Tensor,
    occ: Tensor | None = None,
    match_tol: float = 2.0,
    unmatched_tol: float = 5.0,
    dense: bool | Tensor | None = None,
    dense_threshold: float = 0.9,
    right_shift_y: Tensor | float | None = None,
) -> Tensor:
    """Ground truth of a padded batch as a dense target in the layout of ``P'``.

    Args:
        kpts_l, kpts_r: ``[B, K, 2]``, ``[B, N, 2]`` keypoints (x, y), padded.
        mask_l, mask_r: ``[B, K]``, ``[B, N]`` bool, False on padding.
        disp: ``[B, 1, H, W]`` or ``[B, H, W]`` left disparity.
        valid: same shape, bool.
        occ: optional, same shape, bool.
        match_tol, unmatched_tol, dense_threshold: see :func:`ground_truth_matches`.
        dense: bool for the whole batch, ``[B]`` bool, or ``None`` (derived per image).
        right_shift_y: vertical offset of the right view, a float or ``[B]`` (the augmentation's
            ``meta["right_shift_y"]``): left pixel ``(x, y)`` is seen at ``(x - d, y + shift)``.

    Returns:
        bool ``[B, K+1, N+1]``: ``[b, i, j]`` GT match, ``[b, i, N]`` left ``i`` unmatched,
        ``[b, K, j]`` right ``j`` unmatched; False everywhere else (ignored or padding).
    """
    if match_tol > unmatched_tol:
        raise ValueError(f"match_tol {match_tol} must not exceed unmatched_tol {unmatched_tol}")
    disp, valid = _squeeze_channel(disp), _squeeze_channel(valid).bool()
    occ = None if occ is None else _squeeze_channel(occ).bool()
    b, k, n = kpts_l.shape[0], kpts_l.shape[1], kpts_r.shape[1]
    height, width = disp.shape[-2:]
    device = kpts_l.device

    # Nearest-pixel lookup of the GT at each left keypoint.
    col = torch.floor(kpts_l[..., 0] + 0.5).long()
    row = torch.floor(kpts_l[..., 1] + 0.5).long()
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    flat = (row.clamp(0, height - 1) * width + col.clamp(0, width - 1)).view(b, k)
    gt_disp = disp.reshape(b, -1).gather(1, flat).to(kpts_l.dtype)
    labelled = mask_l & inside & valid.reshape(b, -1).gather(1, flat)
    occluded = torch.zeros_like(labelled) if occ is None else occ.reshape(b, -1).gather(1, flat)

    shift = torch.zeros(b, 1, dtype=kpts_l.dtype, device=device)
    if right_shift_y is not None:
        shift = shift + torch.as_tensor(right_shift_y, dtype=kpts_l.dtype, device=device).reshape(
            -1, 1
        )
    warped = torch.stack([kpts_l[..., 0] - gt_disp, kpts_l[..., 1] + shift], dim=-1)
    # seen outside the right image: beside it (x - d), or above / below it (y + shift)
    leaves = (warped[..., 0] < -0.5) | (warped[..., 0] > width - 0.5)
    leaves = leaves | (warped[..., 1] < -0.5) | (warped[..., 1] > height - 0.5)
    candidate = labelled & ~occluded & ~leaves

    inf = torch.tensor(float("inf"), dtype=kpts_l.dtype, device=device)
    # Exact differences, not the matrix-product form torch.cdist takes above 25 points: in float32
    # that form errs by up to 0.4 px at full-frame coordinates, near the tolerances themselves.
    dist = (
        torch.cdist(warped, kpts_r.to(kpts_l.dtype), compute_mode="donot_use_mm_for_euclid_dist")
        if k and n
        else warped.new_zeros(b, k, n)
    )
    dist = torch.where(candidate[:, :, None] & mask_r[:, None, :], dist, inf)
    # One sentinel column / row of +inf so that argmin is defined even with no keypoints.
    dist_c = torch.cat([dist, inf.expand(b, k, 1)], dim=2)
    dist_r = torch.cat([dist, inf.expand(b, 1, n)], dim=1)
    nearest_dist, nearest_r = dist_c.min(dim=2)  # [B, K]
    nearest_l = dist_r.argmin(dim=1)  # [B, N]
    back = torch.cat([nearest_l, nearest_l.new_full((b, 1), k)], dim=1).gather(1, nearest_r)
    mutual = back == torch.arange(k, device=device)[None]

    matched = candidate & (nearest_dist <= match_tol) & mutual
    unmatched_l = (labelled & (occluded | leaves)) | (candidate & (nearest_dist > unmatched_tol))

    if dense is None:
        dense_t = valid.flatten(1).float().mean(1) >= dense_threshold
    else:
        dense_t = torch.as_tensor(dense, dtype=torch.bool, device=device).expand(b)
    reached = (dist <= unmatched_tol).any(dim=1)  # [B, N]
    # A left keypoint without valid GT (SceneFlow's d >= 192, a hole) warps to an unknown point
    # of the half-line (x - d, y + shift), d >= 0. A right keypoint within unmatched_tol of that
    # half-line may be its partner, so it is not proven unmatched.
    # The [B, K, N] distances only when there is such a keypoint (the synthetic set has GT
    # everywhere: every training step of the embedded default skips them).
    unknown = mask_l & ~labelled  # [B, K]
    unmatched_r = mask_r & ~reached & dense_t[:, None]
    if unknown.any():
        row_gap = kpts_r[..., 1][:, None, :] - (kpts_l[..., 1] + shift)[:, :, None]  # [B, K, N]
        past_end = (kpts_r[..., 0][:, None, :] - kpts_l[..., 0][:, :, None]).clamp(min=0)
        to_half_line = torch.hypot(row_gap, past_end.to(row_gap.dtype))
        maybe_partner = unknown[:, :, None] & (to_half_line <= unmatched_tol)
        unmatched_r = unmatched_r & ~maybe_partner.any(dim=1)

    target = torch.zeros(b, k + 1, n + 1, dtype=torch.bool, device=device)
    rows = torch.arange(k, device=device)[None].expand(b, k)
    batch = torch.arange(b, device=device)[:, None].expand(b, k)
    target[batch[matched], rows[matched], nearest_r[matched]] = True
    target[:, :k, n] = unmatched_l
    target[:, k, :n] = unmatched_r
    return target


def _squeeze_channel(x: Tensor) -> Tensor:
    """``[B, 1, H, W]`` -> ``[B, H, W]``; ``[B, H, W]`` unchanged."""
    if x.dim() == 4:
        if x.shape[1] != 1:
            raise ValueError(f"expected a [B,1,H,W] map, got {tuple(x.shape)}")
        return x[:, 0]
    if x.dim() != 3:
        raise ValueError(f"expected a [B,1,H,W] or [B,H,W] map, got {tuple(x.shape)}")
    return x
