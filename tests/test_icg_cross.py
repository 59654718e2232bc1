"""D_cross: descriptor sampling, assignment layouts, masking, layer counts."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch.autograd import gradcheck

from icg_lightning.icg import make_cross_decoder, sample_descriptors
from icg_lightning.icg.assignment import SinkhornPotentials, log_dual_softmax, log_sinkhorn
from icg_lightning.icg.cross import ViewTokens

_LAYOUTS = [torch.contiguous_format, torch.channels_last]  # the CPU heads hand channels-last


@pytest.mark.parametrize("layout", _LAYOUTS)
def test_sampling_hits_cell_centres_and_interpolates(layout):
    # two channels (the second the negative of the first), so the layouts differ in memory
    feats = torch.arange(8.0).view(1, 1, 2, 4) * torch.tensor([1.0, -1.0]).view(1, 2, 1, 1)
    feats = feats.contiguous(memory_format=layout)
    # cell (u=1, v=0) centre is at x = 4*1 + 1.5, y = 1.5; halfway to cell 2 is x = 7.5.
    kpts = torch.tensor([[[5.5, 1.5], [7.5, 1.5], [5.5, 3.5], [0.0, 0.0], [40.0, 9.0]]])
    out = sample_descriptors(feats, kpts, 4)
    assert out.shape == (1, 5, 2)
    # border padding: left of the first centre stays at the first value, right of the last
    # centre (and below the last row) at the last value
    assert out[0, :, 0].tolist() == pytest.approx([1.0, 1.5, 3.0, 0.0, 7.0])
    assert out[0, :, 1].tolist() == pytest.approx([-1.0, -1.5, -3.0, 0.0, -7.0])


@pytest.mark.parametrize("layout", _LAYOUTS)
def test_sampling_gradcheck_float64(layout):
    feats = torch.randn(1, 3, 3, 4, dtype=torch.float64)
    feats = feats.clone(memory_format=layout).requires_grad_()
    kpts = torch.tensor([[[1.3, 2.2], [9.9, 6.1], [14.0, 0.4]]], dtype=torch.float64)
    assert gradcheck(lambda f: sample_descriptors(f, kpts, 4), (feats,))


@pytest.mark.parametrize("k", [0, 1, 57])
def test_sampling_is_the_same_in_both_layouts(k):
    """Channels-last maps (what ``ICGHeads`` hands on the CPU) give the NCHW descriptors and
    feature gradients, keypoints on the borders and outside the map included."""
    gen = torch.Generator().manual_seed(k)
    b, c, h, w, stride = 2, 16, 5, 7, 4
    feats = torch.randn(b, c, h, w, generator=gen)
    kpts = torch.rand(b, k, 2, generator=gen) * torch.tensor([w * stride + 6.0, h * stride + 6.0])
    kpts = kpts - 3.0  # some keypoints up to 3 px outside the image
    edges = torch.tensor([[-0.5, -0.5], [w * stride - 0.5, h * stride - 0.5], [1.5, 9.5]])
    kpts[:, : min(k, 3)] = edges[: min(k, 3)]  # the outer edges and an exact cell centre
    out, grads = [], []
    for layout in _LAYOUTS:
        leaf = feats.clone(memory_format=layout).requires_grad_()
        desc = sample_descriptors(leaf, kpts, stride)
        (desc * torch.linspace(-1, 1, c)).sum().backward()
        out.append(desc)
        # K = 0: the empty output does not reach the map (grad None)
        grads.append(torch.zeros_like(feats) if leaf.grad is None else leaf.grad)
    assert out[0].shape == out[1].shape == (b, k, c)
    torch.testing.assert_close(out[1], out[0], rtol=0, atol=1e-6)
    torch.testing.assert_close(grads[1], grads[0], rtol=0, atol=1e-6)
    if k:
        assert grads[0].abs().sum() > 0


def _inputs(b=2, k=6, n=5, c=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    feats_l = torch.randn(b, c, 4, 8, generator=gen)
    feats_r = torch.randn(b, c, 4, 8, generator=gen)
    kl = torch.rand(b, k, 2, generator=gen) * torch.tensor([31.0, 15.0])
    kr = torch.rand(b, n, 2, generator=gen) * torch.tensor([31.0, 15.0])
    ml = torch.ones(b, k, dtype=torch.bool)
    mr = torch.ones(b, n, dtype=torch.bool)
    ml[1, 4:] = False
    mr[1, 3:] = False
    sl, sr = torch.rand(b, k, generator=gen), torch.rand(b, n, generator=gen)
    return feats_l, feats_r, kl, kr, ml, mr, sl, sr


@pytest.mark.parametrize("layers", [0, 4, 6])
def test_shapes_masking_and_row_sums(layers):
    dec = make_cross_decoder(8, layers, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    log_p = dec(fl, fr, kl, kr, ml, mr, 4, sl, sr)
    assert log_p.shape == (2, 7, 6)
    assert torch.isinf(log_p[1, 4:6]).all() and torch.isinf(log_p[1, :, 3:5]).all()
    assert torch.isinf(log_p[:, -1, -1]).all()
    valid = torch.isfinite(log_p)
    assert valid[0, :6].all() and valid[1, :4, [0, 1, 2, 5]].all()
    if layers:  # Sinkhorn: every real row sums to 1 over its n + 1 entries
        rows = log_p[1, :4].exp().sum(-1)
        assert torch.allclose(rows, torch.ones(4), atol=1e-3)


def test_layer_counts_and_parameters():
    dec0 = make_cross_decoder(320, 0)
    assert sum(p.numel() for p in dec0.parameters()) == 2  # temperature and dustbin score
    dec4, dec6 = make_cross_decoder(320, 4), make_cross_decoder(320, 6)
    assert len(dec4.self_blocks) == len(dec4.cross_blocks) == 4
    d = 128
    block = (d * d + d) + (d * 2 * d + 2 * d) + (d * d + d) + (2 * d * 2 * d + 2 * d)
    block += 2 * 2 * d + (2 * d * d + d)  # LayerNorm + last linear
    delta = sum(p.numel() for p in dec6.parameters()) - sum(p.numel() for p in dec4.parameters())
    assert delta == 2 * 2 * block
    assert sum(p.numel() for p in dec4.parameters()) == 1390977


def test_padded_keypoints_do_not_change_real_entries():
    dec = make_cross_decoder(8, 2, dim=16, num_heads=2).eval()
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    base = dec(
        fl[1:], fr[1:], kl[1:, :4], kr[1:, :3], ml[1:, :4], mr[1:, :3], 4, sl[1:, :4], sr[1:, :3]
    )
    padded = dec(fl[1:], fr[1:], kl[1:], kr[1:], ml[1:], mr[1:], 4, sl[1:], sr[1:])
    rows = [0, 1, 2, 3, 6]
    cols = [0, 1, 2, 5]
    assert torch.allclose(padded[0][rows][:, cols][:-1], base[0][:-1], atol=1e-5)
    assert torch.allclose(padded[0][6, [0, 1, 2]], base[0][4, :3], atol=1e-5)


def test_empty_side_sends_everything_to_the_dustbin():
    scores = torch.zeros(1, 3, 2)
    mask_l = torch.ones(1, 3, dtype=torch.bool)
    mask_r = torch.zeros(1, 2, dtype=torch.bool)
    log_p = log_sinkhorn(scores, torch.tensor(0.0), mask_l, mask_r, iters=5)
    assert torch.allclose(log_p[0, :3, 2].exp(), torch.ones(3))
    assert torch.isinf(log_p[0, :, :2]).all()


def _unrolled_potentials(couplings, log_mu, log_nu, iters):
    """The Sinkhorn iterations as plain autograd operations: the reference of the hand-written
    backward."""
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return u, v


def test_sinkhorn_potentials_gradcheck_float64():
    torch.manual_seed(0)
    couplings = torch.randn(2, 4, 5, dtype=torch.float64, requires_grad=True)
    log_mu = torch.randn(2, 4, dtype=torch.float64, requires_grad=True)
    log_nu = torch.randn(2, 5, dtype=torch.float64, requires_grad=True)
    for iters in (1, 3):

        def potentials(c, a, b, iters=iters):
            return SinkhornPotentials.apply(c, a, b, iters)

        assert gradcheck(potentials, (couplings, log_mu, log_nu))


def test_sinkhorn_potentials_equal_the_autograd_unrolled_iterations(monkeypatch):
    """On a padded batch like the decoder's (a padded row and column block, an image with no
    right keypoint), in float32: the same potentials, and the gradient of a loss on ``log P'``
    equal to autograd's through the unrolled loop."""
    torch.manual_seed(0)
    scores = 3 * torch.randn(3, 9, 11)
    mask_l = torch.arange(9)[None] < torch.tensor([[9], [5], [4]])
    mask_r = torch.arange(11)[None] < torch.tensor([[11], [7], [0]])
    bin_score = torch.tensor(0.7)
    weights = torch.randn(3, 10, 12)

    def grads(potentials):
        leaf = scores.clone().requires_grad_()
        with monkeypatch.context() as patch:
            patch.setattr(SinkhornPotentials, "apply", potentials)
            log_p = log_sinkhorn(leaf, bin_score, mask_l, mask_r, iters=20)
        finite = torch.where(log_p.isfinite(), log_p, 0.0)
        (finite * weights).sum().backward()
        return log_p.detach(), leaf.grad

    ref_log_p, ref_grad = grads(_unrolled_potentials)
    log_p, grad = grads(SinkhornPotentials.apply)
    assert torch.equal(log_p, ref_log_p)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-4, atol=1e-5 * ref_grad.abs().max())
    assert grad[1, 5:].abs().max() == 0 and grad[1, :, 7:].abs().max() == 0  # padding
    assert grad[2].abs().max() == 0  # no right keypoint: every left one is in the dustbin


def test_logsumexp_equals_torchs_on_masked_scores():
    """``assignment.logsumexp`` (exponentials clamped where they underflow, which PyTorch's
    CPU ``exp`` computes slowly) against ``torch.logsumexp`` on scores masked with ``_FILL``
    and a slice of ``-inf``: the same values bit for bit, gradients within rounding, and 0
    gradient on the clamped entries; ``exp_floored`` is ``exp`` wherever that is a normal float."""
    from icg_lightning.icg.assignment import _FILL, exp_floor, exp_floored, logsumexp

    torch.manual_seed(0)
    x = 5 * torch.randn(3, 7, 9)
    x[0, 5:] = _FILL
    x[1, :, 6:] = _FILL
    x[2, :, 3] = -30.0 - 100 * torch.rand(7)  # ordinary entries whose exp underflows
    inf = x.clone()
    inf[2, 4] = float("-inf")
    for dim in (1, 2):
        for keepdim in (False, True):
            ours = logsumexp(inf, dim, keepdim)
            assert torch.equal(ours, torch.logsumexp(inf, dim, keepdim)), (dim, keepdim)
    assert logsumexp(inf, 2)[2, 4] == float("-inf")
    for dim in (1, 2):
        # the reference in float64: in float32, torch's gradient of an all-masked slice reads
        # exp(x - lse) with lse near -1e4, rounded to 1e-3, off by 4e-4 relative
        leaf, ref = x.clone().requires_grad_(), x.double().requires_grad_()
        weights = torch.randn(3, 9 if dim == 1 else 7)
        (logsumexp(leaf, dim) * weights).sum().backward()
        (torch.logsumexp(ref, dim) * weights.double()).sum().backward()
        torch.testing.assert_close(leaf.grad, ref.grad.float(), rtol=0, atol=1e-6)
        # masked entries next to real ones in their slice: 0, not exp(-1e4) computed slowly
        masked = leaf.grad[0, 5:] if dim == 1 else leaf.grad[1, :, 6:]
        assert masked.abs().max() == 0
    floor = exp_floor(torch.float32)
    assert -87.0 < floor < -86.0 and torch.finfo(torch.float32).tiny < math.exp(floor)
    values = torch.tensor([0.0, -10.0, -86.0, -87.0, -200.0, _FILL, float("-inf")])
    expected = torch.tensor([1.0, math.exp(-10.0), math.exp(-86.0), 0, 0, 0, 0])
    expected[3:] = math.exp(floor)
    torch.testing.assert_close(exp_floored(values.clone()), expected, rtol=1e-5, atol=0)


def test_dual_softmax_hand_computed():
    # m = 1, n = 1, score s = ln 2, bin score 0: row softmax over [2, 1] / 3, same for column.
    scores = torch.tensor([[[torch.log(torch.tensor(2.0))]]])
    ones = torch.ones(1, 1, dtype=torch.bool)
    p = log_dual_softmax(scores, torch.tensor(0.0), ones, ones).exp()[0]
    assert p[0, 0].item() == pytest.approx(4 / 9)
    assert p[0, 1].item() == pytest.approx(1 / 3) and p[1, 0].item() == pytest.approx(1 / 3)
    assert p[1, 1].item() == 0.0


def test_gradients_reach_both_feature_maps():
    dec = make_cross_decoder(8, 1, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    fl.requires_grad_(True)
    fr.requires_grad_(True)
    log_p = dec(fl, fr, kl, kr, ml, mr, 4, sl, sr)
    log_p[0, :6, :5].sum().backward()
    assert fl.grad[0].abs().sum() > 0 and fr.grad[0].abs().sum() > 0
    assert torch.isfinite(fl.grad).all()


def _padded_reference(dec, fl, fr, kl, kr, ml, mr, stride, sl, sr):
    """``dec`` computed view by view on the padded ``[B, K, dim]`` layout, padded rows and all:
    the plain form of the decoder, which the packed one (``ViewTokens``) must equal."""

    def block(blk, x, source, source_mask):
        b, k, d = x.shape
        heads = blk.num_heads
        q = blk.to_q(x).view(b, k, heads, d // heads).transpose(1, 2)
        kv = blk.to_kv(source).view(b, source.shape[1], 2, heads, d // heads)
        key, value = kv.permute(2, 0, 3, 1, 4)
        message = F.scaled_dot_product_attention(
            q, key, value, attn_mask=source_mask[:, None, None, :]
        )
        message = blk.merge(message.transpose(1, 2).reshape(b, k, d))
        return x + blk.mlp(torch.cat([x, message], dim=-1))

    height, width = fl.shape[-2] * stride, fl.shape[-1] * stride
    x_l = dec._embed(sample_descriptors(fl, kl, stride), kl, sl, height, width)
    x_r = dec._embed(sample_descriptors(fr, kr, stride), kr, sr, height, width)
    for self_block, cross_block in zip(dec.self_blocks, dec.cross_blocks):
        x_l, x_r = block(self_block, x_l, x_l, ml), block(self_block, x_r, x_r, mr)
        x_l, x_r = block(cross_block, x_l, x_r, mr), block(cross_block, x_r, x_l, ml)
    scores = dec.final_proj(x_l) @ dec.final_proj(x_r).transpose(1, 2) / math.sqrt(dec.dim)
    return log_sinkhorn(scores, dec.bin_score, ml, mr, dec.sinkhorn_iters)


def test_packed_decoder_equals_the_padded_view_by_view_pass():
    # K = 6 left and N = 5 right slots, image 1 with padding on both sides: the packed layout
    # pads both views to T = 6 and runs the per-keypoint layers on the 6+5+4+3 real ones only.
    torch.manual_seed(0)
    dec = make_cross_decoder(8, 2, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    grads = []
    outputs = []
    for forward in (dec, lambda *args: _padded_reference(dec, *args)):
        feats_l, feats_r = fl.clone().requires_grad_(), fr.clone().requires_grad_()
        log_p = forward(feats_l, feats_r, kl, kr, ml, mr, 4, sl, sr)
        finite = torch.isfinite(log_p)
        (log_p[finite] * torch.linspace(-1, 1, int(finite.sum()))).sum().backward()
        outputs.append(log_p.detach())
        grads.append((feats_l.grad, feats_r.grad, dec.cross_blocks[1].to_kv.weight.grad.clone()))
        dec.zero_grad()
    packed, reference = outputs
    assert torch.equal(torch.isfinite(packed), torch.isfinite(reference))
    finite = torch.isfinite(reference)
    assert torch.allclose(packed[finite], reference[finite], atol=1e-5)
    for got, want in zip(*grads):
        assert want.abs().max() > 0
        assert torch.allclose(got, want, atol=1e-6, rtol=1e-4)


def test_packed_decoder_with_a_view_without_keypoints():
    # Image 1's right view has none: its left keypoints attend to padding (no NaN) and all of
    # their mass goes to the dustbin; image 0 is unaffected by image 1.
    dec = make_cross_decoder(8, 1, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    mr[1] = False
    log_p = dec(fl, fr, kl, kr, ml, mr, 4, sl, sr)
    assert not torch.isnan(log_p).any()
    assert torch.allclose(log_p[1, :4, -1].exp(), torch.ones(4), atol=1e-5)
    alone = dec(fl[:1], fr[:1], kl[:1], kr[:1], ml[:1], mr[:1], 4, sl[:1], sr[:1])
    assert torch.allclose(log_p[0], alone[0], atol=1e-5)


@pytest.mark.parametrize("empty", [None, "right", "left"])
def test_per_image_attention_equals_the_padded_one(empty):
    # The CPU's image-by-image attention on the packed keypoints against the one masked call on
    # the padded [2B, T] layout (the other devices' path): values and gradients, also with a
    # view that has no keypoint (its partner's queries then get zero messages in both).
    torch.manual_seed(0)
    dec = make_cross_decoder(8, 2, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    if empty == "right":
        mr[1] = False
    elif empty == "left":
        ml[1] = False
    outputs, grads = [], []
    for per_image in (True, False):
        dec.per_image_attention = per_image
        feats_l, feats_r = fl.clone().requires_grad_(), fr.clone().requires_grad_()
        log_p = dec(feats_l, feats_r, kl, kr, ml, mr, 4, sl, sr)
        finite = torch.isfinite(log_p)
        (log_p[finite] * torch.linspace(-1, 1, int(finite.sum()))).sum().backward()
        outputs.append(log_p.detach())
        grads.append(
            (
                feats_l.grad,
                feats_r.grad,
                dec.self_blocks[0].to_q.weight.grad.clone(),
                dec.cross_blocks[1].to_kv.weight.grad.clone(),
            )
        )
        dec.zero_grad()
    per_image, padded = outputs
    assert torch.equal(torch.isfinite(per_image), torch.isfinite(padded))
    finite = torch.isfinite(padded)
    assert not torch.isnan(per_image).any()
    assert torch.allclose(per_image[finite], padded[finite], atol=1e-5)
    for got, want in zip(*grads):
        assert want.abs().max() > 0
        assert torch.allclose(got, want, atol=1e-6, rtol=1e-4)


def test_view_tokens_pick_the_attention_by_device():
    ml = torch.tensor([[True, True, False]])
    mr = torch.tensor([[True, False, False]])
    tokens = ViewTokens(ml, mr)
    assert tokens.per_image and tokens.counts == [2, 1]
    assert [tokens.source(i, cross) for cross in (False, True) for i in (0, 1)] == [0, 1, 1, 0]
    assert not ViewTokens(ml, mr, per_image=False).per_image


def test_sinkhorn_forward_in_place_and_general_paths_equal_the_plain_loop():
    # Finite couplings take the in-place CPU path, couplings with -inf the general one: both
    # give the potentials of the plain torch.logsumexp loop bit for bit.
    torch.manual_seed(0)
    couplings = 4 * torch.randn(2, 6, 7)
    couplings[1, 4:] = -1e4  # the heads' masked fill
    log_mu, log_nu = torch.randn(2, 6), torch.randn(2, 7)
    with_inf = couplings.clone()
    with_inf[0, 2, 3] = float("-inf")
    for c in (couplings, with_inf):
        got = SinkhornPotentials.apply(c, log_mu, log_nu, 7)
        want = _unrolled_potentials(c, log_mu, log_nu, 7)
        assert all(torch.equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("empty", ["left", "both"])
def test_per_image_attention_gives_every_parameter_a_gradient_like_the_padded_one(empty):
    # A whole side of the batch without keypoints: the padded call still reaches every
    # projection (with zero gradients); the per-image path must too, or Adam, which skips a
    # parameter whose gradient is None but steps one whose gradient is 0, trains the two apart.
    torch.manual_seed(0)
    dec = make_cross_decoder(8, 2, dim=16, num_heads=2)
    fl, fr, kl, kr, ml, mr, sl, sr = _inputs()
    ml[:] = False
    if empty == "both":
        mr[:] = False
    without = {}
    for per_image in (True, False):
        dec.per_image_attention = per_image
        dec.zero_grad(set_to_none=True)
        log_p = dec(fl, fr, kl, kr, ml, mr, 4, sl, sr)
        finite = torch.isfinite(log_p)
        log_p[finite].sum().backward()
        without[per_image] = [n for n, q in dec.named_parameters() if q.grad is None]
        grads = {n: q.grad.clone() for n, q in dec.named_parameters() if q.grad is not None}
        without[(per_image, "grads")] = grads
    assert without[True] == without[False]
    for name, want in without[(False, "grads")].items():
        assert torch.allclose(without[(True, "grads")][name], want, atol=1e-6), name
