"""Ground-truth matches from disparity on hand-built pairs, and the batched form."""

import pytest
import torch

from icg_lightning.icg import (
    batched_ground_truth,
    ground_truth_matches,
    left_occlusion,
    target_to_indices,
)

H, W = 20, 40


def _scene(d=5.0):
    disp = torch.full((H, W), d)
    valid = torch.ones(H, W, dtype=torch.bool)
    return disp, valid


def _lists(result):
    matches, ul, ur = result
    return matches.tolist(), ul.tolist(), ur.tolist()


def test_constant_disparity_gives_exact_matches_with_permuted_right_list():
    disp, valid = _scene(5.0)
    kl = torch.tensor([[10.0, 5.0], [20.0, 8.0], [30.0, 12.0]])
    kr = kl[[2, 0, 1]] - torch.tensor([5.0, 0.0])
    assert _lists(ground_truth_matches(kl, kr, disp, valid)) == ([[0, 1], [1, 2], [2, 0]], [], [])


def test_disparity_is_read_at_the_nearest_pixel():
    disp, valid = _scene(5.0)
    disp[:, 11:] = 9.0  # a depth edge between columns 10 and 11
    # x = 10.4 rounds to column 10 (d = 5); bilinear would give 6.6 and miss.
    kl = torch.tensor([[10.4, 5.0]])
    kr = torch.tensor([[5.4, 5.0]])
    assert _lists(ground_truth_matches(kl, kr, disp, valid)) == ([[0, 0]], [], [])


def test_occluded_left_point_is_unmatched_and_its_partner_unreached():
    disp, valid = _scene(5.0)
    occ = torch.zeros(H, W, dtype=torch.bool)
    occ[8, 20] = True
    kl = torch.tensor([[10.0, 5.0], [20.0, 8.0]])
    kr = kl - torch.tensor([5.0, 0.0])
    assert _lists(ground_truth_matches(kl, kr, disp, valid, occ)) == ([[0, 0]], [1], [1])


def test_occlusion_is_read_from_occ_or_from_noc_valid():
    valid = torch.tensor([[True, True, True, False]])
    occ = torch.tensor([[False, True, False, False]])
    # KITTI / Middlebury: the non-occluded subset of valid; occluded = valid without it.
    noc_valid = torch.tensor([[True, False, False, False]])
    assert left_occlusion({"valid": valid, "occ": occ}).tolist() == [[False, True, False, False]]
    assert left_occlusion({"valid": valid, "noc_valid": noc_valid}).tolist() == [
        [False, True, True, False]
    ]
    both = {"valid": valid, "occ": occ, "noc_valid": noc_valid}
    assert torch.equal(left_occlusion(both), occ)  # the explicit statement wins
    assert left_occlusion({"valid": valid}) is None  # Motorcycle: nothing is known


def test_warp_leaving_the_image_is_unmatched_left():
    disp, valid = _scene(5.0)
    kl = torch.tensor([[3.0, 5.0], [4.6, 6.0], [20.0, 8.0]])  # 3 - 5 = -2 and 4.6 - 5 = -0.4
    kr = torch.tensor([[15.0, 8.0], [0.0, 6.0]])
    matches, ul, ur = _lists(ground_truth_matches(kl, kr, disp, valid))
    assert matches == [[1, 1], [2, 0]] and ul == [0] and ur == []


def test_unreached_right_point_is_unmatched_only_with_dense_gt():
    disp, valid = _scene(5.0)
    kl = torch.tensor([[10.0, 5.0]])
    kr = torch.tensor([[5.0, 5.0], [30.0, 15.0]])
    assert _lists(ground_truth_matches(kl, kr, disp, valid)) == ([[0, 0]], [], [1])
    # Sparse GT (KITTI-like): only a few pixels carry a label, derived density < 0.9.
    sparse = torch.zeros(H, W, dtype=torch.bool)
    sparse[::3, ::2] = True
    sparse[5, 10] = True
    assert _lists(ground_truth_matches(kl, kr, disp, sparse)) == ([[0, 0]], [], [])
    # The explicit flag wins over the derived density.
    assert _lists(ground_truth_matches(kl, kr, disp, sparse, dense=True)) == ([[0, 0]], [], [1])


def test_between_tolerances_and_invalid_gt_are_ignored():
    disp, valid = _scene(5.0)
    valid[12, 30] = False
    kl = torch.tensor([[10.0, 5.0], [20.0, 8.0], [30.0, 12.0]])
    # left 0: 3 px off (between 2 and 5: ignored); left 1: 12 px off (unmatched); left 2: no GT.
    kr = torch.tensor([[8.0, 5.0], [15.0, 20.0], [25.0, 12.0], [41.0, 12.0], [32.0, 15.0]])
    matches, ul, ur = _lists(ground_truth_matches(kl, kr, disp, valid))
    assert matches == [] and ul == [1]
    # right 0 is reached by left 0 (3 <= 5) -> ignored; right 1 by nobody, 8 rows from left 2
    # -> unmatched. Left 2 (no GT) is seen somewhere on (30 - d, 12), d >= 0: right 2 lies on
    # that half-line and right 4 3.6 px from its end, so either may be its partner -> ignored;
    # right 3 lies 11 px past its end, where no partner of it can be -> unmatched.
    assert ur == [1, 3]


def test_the_partner_of_a_keypoint_beyond_max_disp_valid_is_not_unmatched():
    # SceneFlow: valid = 0 < d < 192; a near object at d = 200 keeps the GT dense (99 %)
    disp = torch.full((256, 512), 20.0)
    disp[100:130, 220:260] = 200.0
    valid = disp < 192
    kl = torch.tensor([[240.0, 110.0], [100.0, 50.0]])  # on the object, on the background
    kr = torch.tensor([[40.0, 110.0], [80.0, 50.0], [300.0, 200.0]])  # their partners, a stray
    matches, ul, ur = _lists(ground_truth_matches(kl, kr, disp, valid))
    # right 0, left 0's partner, was unmatched (pushed to the dustbin by the hard loss)
    assert matches == [[1, 1]] and ul == [] and ur == [2]


def test_mutual_nearest_only():
    disp, valid = _scene(5.0)
    # Both left points warp within 2 px of right 0; only the nearer one is its match.
    kl = torch.tensor([[10.0, 5.0], [11.5, 5.0]])
    kr = torch.tensor([[5.2, 5.0]])
    assert _lists(ground_truth_matches(kl, kr, disp, valid)) == ([[0, 0]], [], [])


def test_tolerance_order_is_checked():
    disp, valid = _scene()
    with pytest.raises(ValueError, match="match_tol 3.0 must not exceed unmatched_tol 1.0"):
        ground_truth_matches(torch.zeros(1, 2), torch.zeros(1, 2), disp, valid, None, 3.0, 1.0)


def test_empty_keypoint_lists():
    disp, valid = _scene()
    kl = torch.tensor([[10.0, 5.0]])
    none = torch.zeros(0, 2)
    assert _lists(ground_truth_matches(kl, none, disp, valid)) == ([], [0], [])
    assert _lists(ground_truth_matches(none, kl, disp, valid)) == ([], [], [0])


def test_batched_form_equals_per_pair_form_with_padding():
    gen = torch.Generator().manual_seed(3)
    b, k = 3, 40
    disp = torch.rand(b, 1, H, W, generator=gen) * 8
    valid = torch.rand(b, 1, H, W, generator=gen) > 0.05
    valid[2] = torch.rand(1, H, W, generator=gen) > 0.7  # a sparse image
    occ = torch.rand(b, 1, H, W, generator=gen) > 0.9
    kl = torch.rand(b, k, 2, generator=gen) * torch.tensor([W - 1.0, H - 1.0])
    kr = kl.clone()
    for i in range(b):
        rows = (kl[i, :, 1] + 0.5).floor().long()
        cols = (kl[i, :, 0] + 0.5).floor().long()
        kr[i, :, 0] -= disp[i, 0, rows, cols]
    kr = kr[:, torch.randperm(k, generator=gen)] + torch.randn(b, k, 2, generator=gen)
    counts_l, counts_r = [40, 25, 31], [33, 40, 12]
    mask_l = torch.arange(k)[None] < torch.tensor(counts_l)[:, None]
    mask_r = torch.arange(k)[None] < torch.tensor(counts_r)[:, None]
    # Garbage at padded positions must not matter.
    kl = torch.where(mask_l[..., None], kl, torch.tensor([5.0, 5.0]))
    kr = torch.where(mask_r[..., None], kr, torch.tensor([0.0, 5.0]))
    target = batched_ground_truth(kl, kr, mask_l, mask_r, disp, valid, occ)
    assert target.shape == (b, k + 1, k + 1)
    total = 0
    for i in range(b):
        ml, mr = counts_l[i], counts_r[i]
        single = ground_truth_matches(kl[i, :ml], kr[i, :mr], disp[i, 0], valid[i, 0], occ[i, 0])
        padded = target_to_indices(target[i])
        for a, c in zip(single, padded):
            assert torch.equal(a, c)
        total += len(single[0])
    assert total > 20  # the random scene does produce matches


def test_recorded_vertical_shift_of_the_right_view_is_followed():
    # IGEV's y-jitter moves the right image 3 rows down: left (x, y) is seen at (x - d, y + 3).
    disp, valid = _scene(5.0)
    kl = torch.tensor([[10.0, 5.0], [20.0, 9.0], [30.0, 13.0]])
    kr = kl - torch.tensor([5.0, -3.0])
    assert _lists(ground_truth_matches(kl, kr, disp, valid, right_shift_y=3.0, dense=False)) == (
        [[0, 0], [1, 1], [2, 2]],
        [],
        [],
    )
    # ignoring the shift leaves every pair 3 px apart, beyond match_tol (2 px): no match
    matches, _, _ = ground_truth_matches(kl, kr, disp, valid, dense=False)
    assert matches.numel() == 0
    batched = batched_ground_truth(
        kl[None].repeat(2, 1, 1),
        kr[None].repeat(2, 1, 1),
        torch.ones(2, 3, dtype=torch.bool),
        torch.ones(2, 3, dtype=torch.bool),
        disp[None].repeat(2, 1, 1),
        valid[None].repeat(2, 1, 1),
        right_shift_y=torch.tensor([3.0, 0.0]),
        dense=False,
    )
    assert batched[0, :3, :3].diagonal().all() and not batched[1, :3, :3].any()


def test_a_point_the_shift_moves_above_the_right_image_is_unmatched():
    # right view 2 rows up: left (30, 0) is seen at (25, -2), outside the right image; the
    # right keypoint (25, 0), 2 px away, is another point's view (a review found them matched)
    disp, valid = _scene(5.0)
    kl, kr = torch.tensor([[30.0, 0.0], [10.0, 8.0]]), torch.tensor([[25.0, 0.0], [5.0, 6.0]])
    assert _lists(ground_truth_matches(kl, kr, disp, valid, right_shift_y=-2.0, dense=False)) == (
        [[1, 1]],
        [0],
        [],
    )
    # and below it, with the shift the other way
    low = torch.tensor([[30.0, float(disp.shape[-2] - 1)]])
    seen = low + torch.tensor([-5.0, 2.0])
    _, unmatched_l, _ = ground_truth_matches(
        low, seen - torch.tensor([0.0, 2.0]), disp, valid, right_shift_y=2.0, dense=False
    )
    assert unmatched_l.tolist() == [0]


def test_distances_are_exact_at_full_frame_coordinates():
    # Right keypoints 1.99 px from where the left ones are seen (tolerance 2 px), at KITTI
    # coordinates: torch.cdist's matrix-product form (taken above 25 points) errs by up to 0.03 px
    # here and lost 2 of the 64 matches; the exact differences keep all of them.
    torch.manual_seed(0)
    xs = torch.arange(64, dtype=torch.float32) * 18 + 30
    kl = torch.stack([xs, torch.randint(300, 370, (64,)).float()], -1)[None]
    kr = kl.clone()
    kr[..., 0] = kl[..., 0] - 10 + 1.99
    disp = torch.full((1, 1, 375, 1242), 10.0)
    mask = torch.ones(1, 64, dtype=torch.bool)
    target = batched_ground_truth(kl, kr, mask, mask, disp, torch.ones_like(disp, dtype=torch.bool))
    assert torch.equal(target[0, :-1, :-1], torch.eye(64, dtype=torch.bool))
