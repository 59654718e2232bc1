"""D_intra and L_intra: hand-computed focal loss, shapes, parameter counts."""

import math

import pytest
import torch

from icg_lightning.icg import ICGHeads, IntraDecoder, focal_loss, intra_loss
from icg_lightning.icg.intra import check_resolution, focal_terms, keypoint_map


def _focal(p_t: float, alpha_t: float) -> float:
    return -alpha_t * (1 - p_t) ** 2 * math.log(p_t)


def test_focal_loss_matches_hand_computed_2x2():
    ln3 = math.log(3.0)
    logits = torch.tensor([[[[0.0, ln3], [-ln3, ln3]]]])
    target = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]]]])
    # sigmoid: 0.5, 0.75, 0.25, 0.75; alpha_t is 0.25 on positives, 0.75 on negatives.
    expected = (
        _focal(0.5, 0.25) + _focal(0.25, 0.75) + _focal(0.75, 0.75) + _focal(0.75, 0.25)
    ) / 4
    assert expected == pytest.approx(0.161536, abs=1e-6)
    assert focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)


def test_intra_loss_is_the_mean_of_both_views():
    logits_l = torch.zeros(1, 1, 2, 2)
    logits_r = torch.full((1, 1, 2, 2), 2.0)
    m_l = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    m_r = torch.ones(1, 1, 2, 2)
    left = (_focal(0.5, 0.25) + 3 * _focal(0.5, 0.75)) / 4
    p = 1 / (1 + math.exp(-2.0))
    right = _focal(p, 0.25)
    got = intra_loss(logits_l, logits_r, m_l, m_r)
    assert got.item() == pytest.approx(0.5 * left + 0.5 * right, rel=1e-6)


def test_focal_loss_shape_mismatch_names_shapes():
    with pytest.raises(ValueError, match=r"\(1, 1, 4, 4\) and \(1, 1, 2, 2\)"):
        focal_loss(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 2, 2))


@pytest.mark.parametrize("layers", [1, 2, 4])
@pytest.mark.parametrize("stride", [4, 2])
def test_decoder_predicts_at_input_resolution(layers, stride):
    dec = IntraDecoder(24, layers, stride)
    out = dec(torch.randn(2, 24, 3, 5))
    assert out.shape == (2, 1, 3 * stride, 5 * stride)


def test_decoder_parameter_count_and_prior():
    c, mid = 320, 80
    block = c * mid + mid + mid + 9 * mid * mid + 2 * mid + mid * c + 2 * c  # convs + BN affine
    head = c * 16 + 16
    assert sum(p.numel() for p in IntraDecoder(c, 2, 4).parameters()) == 2 * block + head == 224656
    assert sum(p.numel() for p in IntraDecoder(96, 2, 4).parameters()) == 21712
    dec = IntraDecoder(8, 0, 4).eval()
    prob = torch.sigmoid(dec(torch.zeros(1, 8, 2, 2)))
    assert torch.allclose(prob, torch.full_like(prob, 0.01))


def test_decoder_on_the_cpu_runs_nhwc_with_the_values_of_the_nchw_pass():
    """The CPU forward converts to channels_last; outputs and every gradient equal the plain
    NCHW composition of the same layers (training mode: batch statistics)."""
    torch.manual_seed(0)
    dec = IntraDecoder(32, 2, 4).train()
    feats = torch.randn(2, 32, 6, 10)
    grad_out = torch.randn(2, 1, 24, 40)

    def run(forward):
        x = feats.clone().requires_grad_()
        dec.zero_grad()
        out = forward(x)
        out.backward(grad_out)
        return out.detach(), x.grad, [p.grad.clone() for p in dec.parameters()], x

    layouts = []
    hook = dec.blocks[0].register_forward_pre_hook(
        lambda module, inputs: layouts.append(
            inputs[0].is_contiguous(memory_format=torch.channels_last)
        )
    )
    out, dx, grads, x = run(dec)
    ref_out, ref_dx, ref_grads, _ = run(lambda t: dec.shuffle(dec.head(dec.blocks(t))))
    hook.remove()
    assert layouts == [True, False]  # the blocks saw NHWC in the decoder, NCHW in the reference
    assert x.is_contiguous()  # the caller's tensor keeps its layout
    torch.testing.assert_close(out, ref_out, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dx, ref_dx, rtol=1e-4, atol=1e-5)
    for g, ref in zip(grads, ref_grads):
        torch.testing.assert_close(g, ref, rtol=1e-4, atol=1e-5)
    assert dx.abs().sum() > 0


def test_pixel_shuffle_places_cell_channels_row_major():
    dec = IntraDecoder(16, 0, 2)
    with torch.no_grad():
        dec.head.weight.zero_()
        dec.head.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    out = dec(torch.zeros(1, 16, 1, 1))
    assert out[0, 0].tolist() == [[1.0, 2.0], [3.0, 4.0]]


def test_resolution_check_message():
    with pytest.raises(ValueError, match=r"interest map is \(30, 64\).*give \(32, 64\)"):
        check_resolution(torch.zeros(1, 4, 8, 16), torch.zeros(1, 1, 30, 64), 4)


def test_focal_loss_normalised_by_positives_by_hand():
    ln3 = math.log(3.0)
    # image 0: the 2x2 of the test above (2 positives); image 1: all zero logits, no positive.
    logits = torch.tensor([[[[0.0, ln3], [-ln3, ln3]]], [[[0.0, 0.0], [0.0, 0.0]]]])
    target = torch.tensor([[[[1.0, 0.0], [0.0, 1.0]]], [[[0.0, 0.0], [0.0, 0.0]]]])
    image0 = _focal(0.5, 0.25) + _focal(0.25, 0.75) + _focal(0.75, 0.75) + _focal(0.75, 0.25)
    image1 = 4 * _focal(0.5, 0.75)
    per_pixel = focal_loss(logits, target, normalize="pixels").item()
    assert per_pixel == pytest.approx((image0 / 4 + image1 / 4) / 2, rel=1e-6)
    # RetinaNet: each image's sum over its positives, at least 1 (image 1 divides by 1).
    per_positive = focal_loss(logits, target, normalize="positives").item()
    assert per_positive == pytest.approx((image0 / 2 + image1 / 1) / 2, rel=1e-6)
    with pytest.raises(ValueError, match="normalize"):
        focal_loss(logits, target, normalize="anchors")


def test_keypoint_map_marks_rounded_valid_keypoints_once():
    kpts = torch.tensor([[[1.4, 0.6], [1.6, 0.6], [3.0, 2.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, True, True, False]])
    m = keypoint_map(kpts, mask, height=3, width=4)
    assert m.shape == (1, 1, 3, 4)
    # (1.4, 0.6) -> col 1 row 1; (1.6, 0.6) -> col 2 row 1; (3, 2); the padded one is not drawn.
    assert m[0, 0].nonzero().tolist() == [[1, 1], [1, 2], [2, 3]]
    assert m.max() == 1.0


@pytest.mark.parametrize("target", ["interest", "keypoints"])
def test_icg_intra_target_option(target):
    icg = ICGHeads(
        16, intra_layers=1, lambda_cross_soft=0, lambda_cross_hard=0, intra_target=target
    )
    interest = torch.zeros(1, 1, 16, 32)
    interest[0, 0, 2:6, 3:9] = 1.0  # a dense pre-NMS blob around the one keypoint (4, 5)
    teacher = {
        "interest_l": interest,
        "interest_r": interest,
        "keypoints_l": torch.tensor([[[5.0, 4.0]]]),
        "keypoints_r": torch.tensor([[[5.0, 4.0]]]),
        "kp_mask_l": torch.tensor([[True]]),
        "kp_mask_r": torch.tensor([[True]]),
    }
    target_l, _ = icg.intra_targets(teacher)
    expected = 24.0 if target == "interest" else 1.0
    assert target_l.sum().item() == expected
    _, stats = icg(torch.rand(1, 16, 4, 8), torch.rand(1, 16, 4, 8), teacher, {})
    assert stats["interest_fraction"].item() == pytest.approx(expected / (16 * 32))
    with pytest.raises(ValueError, match="intra_target"):
        ICGHeads(16, intra_target="nms")


@pytest.mark.parametrize("gamma", [2.0, 1.5, 0.0])
def test_closed_form_focal_gradient_equals_autograd_through_kornia(gamma):
    # focal_loss's closed-form forward + backward (_FocalSums) against autograd through
    # kornia's per-pixel expression (focal_terms), in float64 so that only the formulas are
    # compared: soft and hard targets, logits up to +-40 (p = 1 and p = 0 in float32).
    torch.manual_seed(0)
    logits = torch.cat([torch.randn(2, 1, 8, 8) * 4, torch.full((1, 1, 8, 8), 40.0)])
    logits[2, 0, :4] = -40.0
    target = torch.rand(3, 1, 8, 8)
    target[0] = (target[0] > 0.7).float()
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
        x = logits.to(dtype)
        ours = x.clone().requires_grad_()
        theirs = x.clone().requires_grad_()
        for normalize in ("pixels", "positives"):
            got = focal_loss(ours, target.to(dtype), 0.25, gamma, normalize)
            per_image = focal_terms(theirs, target.to(dtype), 0.25, gamma).flatten(1).sum(1)
            count = (
                torch.full_like(per_image, 64.0)
                if normalize == "pixels"
                else target.to(dtype).flatten(1).sum(1).clamp(min=1.0)
            )
            want = (per_image / count).mean()
            assert got.item() == pytest.approx(want.item(), rel=tol)
            (3.0 * got).backward()
            (3.0 * want).backward()
            assert torch.isfinite(ours.grad).all()
            torch.testing.assert_close(ours.grad, theirs.grad, rtol=tol, atol=tol * 1e-3)
            ours.grad, theirs.grad = None, None
    with torch.no_grad():  # without autograd: kornia's expression, summed
        value = focal_loss(logits, target, 0.25, gamma)
    assert value.item() == pytest.approx(
        (focal_terms(logits, target, 0.25, gamma).flatten(1).sum(1) / 64).mean().item(), rel=1e-7
    )


def test_bottleneck_in_place_sum_equals_the_plain_one():
    # relu(x + body(x)) computed in place on body's output: the same values and gradients
    # bit for bit as the out-of-place sum (and autograd accepts the in-place step).
    from icg_lightning.icg.intra import Bottleneck

    torch.manual_seed(0)
    block = Bottleneck(32)
    x = torch.randn(2, 32, 6, 10)
    results = []
    for forward in (block, lambda t: block.act(t + block.body(t))):
        leaf = x.clone().requires_grad_()
        out = forward(leaf)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        results.append((out.detach(), leaf.grad, block.body[0].weight.grad.clone()))
        block.zero_grad()
    for got, want in zip(*results):
        assert torch.equal(got, want)
