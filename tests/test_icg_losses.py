"""L_cross_soft (eq. 2), L_cross_hard (eq. 3) and match precision on hand-built matrices."""

import math

import pytest
import torch

from icg_lightning.icg import cross_hard_loss, cross_soft_loss, match_precision_recall

# m = 2 left keypoints, n = 1 right keypoint; last row / column are the dustbins.
P = torch.tensor([[[0.8, 0.2], [0.1, 0.9], [0.1, 0.0]]])
P_STUDENT = torch.tensor([[[0.5, 0.5], [0.25, 0.75], [0.25, 0.3]]])
MASK_L = torch.tensor([[True, True]])
MASK_R = torch.tensor([[True]])


def _kl(p, q):
    p = [x / sum(p) for x in p]
    q = [x / sum(q) for x in q]
    return sum(a * math.log(a / b) for a, b in zip(p, q) if a > 0)


def test_soft_loss_matches_hand_computed_m2_n1():
    row0 = _kl([0.8, 0.2], [0.5, 0.5])
    row1 = _kl([0.1, 0.9], [0.25, 0.75])
    col0 = _kl([0.8, 0.1, 0.1], [0.5, 0.25, 0.25])
    expected = (row0 + row1) / 2 + col0 / 1
    got = cross_soft_loss(P_STUDENT.log(), P, MASK_L, MASK_R)
    assert got.item() == pytest.approx(expected, rel=1e-6)
    assert expected == pytest.approx(0.325347, abs=1e-5)  # (0.19274 + 0.07246) / 2 + 0.19274


def test_soft_loss_normalises_rows_and_columns():
    # The corner is in no row/column; rescaling P or P' as a whole changes nothing.
    scaled = P_STUDENT.clone() * 3.0
    scaled[0, 2, 1] = 123.0
    a = cross_soft_loss(P_STUDENT.log(), P, MASK_L, MASK_R)
    b = cross_soft_loss(scaled.log(), 7.0 * P, MASK_L, MASK_R)
    assert b.item() == pytest.approx(a.item(), rel=1e-6)


def test_soft_loss_is_zero_when_student_equals_teacher():
    gen = torch.Generator().manual_seed(0)
    ref = torch.rand(2, 6, 5, generator=gen)
    mask_l = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    mask_r = torch.tensor([[True] * 4, [True, True, False, False]])
    loss = cross_soft_loss(ref.log(), ref, mask_l, mask_r)
    assert abs(loss.item()) < 1e-6


def _pad(x, k, n, value):
    out = torch.full((x.shape[0], k + 1, n + 1), value)
    m0, n0 = x.shape[1] - 1, x.shape[2] - 1
    out[:, :m0, :n0] = x[:, :-1, :-1]
    out[:, :m0, n] = x[:, :-1, -1]
    out[:, k, :n0] = x[:, -1, :-1]
    out[:, k, n] = x[:, -1, -1]
    return out


def test_padding_does_not_change_the_losses():
    log_q = P_STUDENT.log()
    target = torch.tensor([[[True, False], [False, True], [False, False]]])
    soft = cross_soft_loss(log_q, P, MASK_L, MASK_R)
    hard = cross_hard_loss(log_q, target)
    # Two padded left and two padded right keypoints, with garbage in the teacher and -inf or
    # random finite values in the student.
    mask_l = torch.tensor([[True, True, False, False]])
    mask_r = torch.tensor([[True, False, False]])
    ref_pad = _pad(P, 4, 3, 5.0)
    for fill in (float("-inf"), 0.7):
        log_pad = _pad(log_q, 4, 3, fill)
        target_pad = _pad(target, 4, 3, False)
        assert cross_soft_loss(log_pad, ref_pad, mask_l, mask_r).item() == pytest.approx(
            soft.item(), rel=1e-6
        )
        assert cross_hard_loss(log_pad, target_pad).item() == pytest.approx(hard.item(), rel=1e-6)


def test_hard_loss_matches_hand_computed_and_skips_empty_sets():
    # m = 2, n = 1: match (0, 0), left 1 unmatched, no unmatched right keypoint (term skipped).
    target = torch.tensor([[[True, False], [False, True], [False, False]]])
    got = cross_hard_loss(P_STUDENT.log(), target)
    assert got.item() == pytest.approx(-math.log(0.5) - math.log(0.75), rel=1e-6)
    # m = 2, n = 2: matches (0, 1); left 1 unmatched; right 0 unmatched; each term a mean.
    q = torch.tensor([[[0.1, 0.6, 0.3], [0.2, 0.1, 0.7], [0.4, 0.3, 0.0]]])
    t = torch.zeros(1, 3, 3, dtype=torch.bool)
    t[0, 0, 1] = t[0, 1, 2] = t[0, 2, 0] = True
    expected = -math.log(0.6) - math.log(0.7) - math.log(0.4)
    assert cross_hard_loss(q.log(), t).item() == pytest.approx(expected, rel=1e-6)
    # Two matches: the match term is their mean, not their sum.
    t2 = torch.zeros(1, 3, 3, dtype=torch.bool)
    t2[0, 0, 1] = t2[0, 1, 0] = True
    expected2 = -(math.log(0.6) + math.log(0.2)) / 2
    assert cross_hard_loss(q.log(), t2).item() == pytest.approx(expected2, rel=1e-6)


def test_batch_reduction_is_mean_over_labelled_images():
    q = torch.tensor([[[0.1, 0.6, 0.3], [0.2, 0.1, 0.7], [0.4, 0.3, 0.0]]]).log()
    log_p = torch.cat([q, q, q])
    t = torch.zeros(3, 3, 3, dtype=torch.bool)
    t[0, 0, 1] = True  # -log 0.6
    t[1, 1, 2] = True  # -log 0.7
    # image 2 has no label at all: it neither adds nor dilutes
    expected = -(math.log(0.6) + math.log(0.7)) / 2
    assert cross_hard_loss(log_p, t).item() == pytest.approx(expected, rel=1e-6)


def test_no_label_at_all_gives_graph_connected_zero():
    log_p = torch.full((1, 3, 3), -1.0, requires_grad=True)
    loss = cross_hard_loss(log_p, torch.zeros(1, 3, 3, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and log_p.grad is not None and log_p.grad.abs().sum() == 0


def test_soft_loss_gradient_is_finite_with_inf_padding():
    log_p = _pad(P_STUDENT.log(), 3, 2, float("-inf")).requires_grad_(True)
    mask_l, mask_r = torch.tensor([[True, True, False]]), torch.tensor([[True, False]])
    cross_soft_loss(log_p, _pad(P, 3, 2, 0.0), mask_l, mask_r).backward()
    assert torch.isfinite(log_p.grad).all()
    assert log_p.grad[0, 2].abs().sum() == 0 and log_p.grad[0, :, 1].abs().sum() == 0


def test_layout_error_names_expected_shape():
    with pytest.raises(ValueError, match=r"\(1, 3, 2\)"):
        cross_soft_loss(torch.zeros(1, 4, 2), P, MASK_L, MASK_R)


def test_match_precision_mutual_argmax():
    # 3 left, 2 right. GT: (0, 0) match, (1, 1) match, left 2 unmatched.
    target = torch.zeros(1, 4, 3, dtype=torch.bool)
    target[0, 0, 0] = target[0, 1, 1] = target[0, 2, 2] = True
    a = torch.tensor(
        [
            [
                [0.9, 0.05, 0.05],  # -> 0, mutual: correct
                [0.6, 0.3, 0.1],  # -> 0, but column 0 prefers row 0: no prediction
                [0.1, 0.8, 0.1],  # -> 1, column 1 prefers row 2: a wrong prediction
                [0.0, 0.1, 0.0],
            ]
        ]
    )
    masks = torch.ones(1, 3, dtype=torch.bool), torch.ones(1, 2, dtype=torch.bool)
    precision, recall = match_precision_recall(a, target, *masks)
    assert precision.item() == pytest.approx(0.5)
    assert recall.item() == pytest.approx(0.5)
