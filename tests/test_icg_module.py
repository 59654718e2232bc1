"""The ICG module: construction from weights, contract of forward, configs, and learning."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from icg_lightning.icg import ICGHeads, batched_ground_truth

CONF = Path(__file__).resolve().parents[1] / "conf"


def _n(module):
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def _fabricate(b=2, c=16, d=6.0, seed=0):
    """Features plus a fabricated teacher output and batch of a constant-disparity pair."""
    gen = torch.Generator().manual_seed(seed)
    k, h, w = 12, 8, 16
    height, width = 4 * h, 4 * w
    # 12 keypoints on a grid 14 px apart (so labels are unambiguous), in a random order.
    grid = torch.tensor([[x, y] for y in (4.0, 14.0, 24.0) for x in (10.0, 24.0, 38.0, 52.0)])
    kl = torch.stack([grid[torch.randperm(12, generator=gen)[:k]] for _ in range(b)])
    kr = kl - torch.tensor([d, 0.0])
    # The partners of left 10 and 11 are replaced by points > 5 px from every warp.
    kr[:, 10:] = torch.tensor([[60.0, 9.0], [25.0, 30.0]])
    mask = torch.ones(b, k, dtype=torch.bool)
    if b > 1:
        mask[1, -3:] = False  # image 1 has 3 padded keypoints
    interest_l = torch.zeros(b, 1, height, width)
    interest_r = torch.zeros(b, 1, height, width)
    for i in range(b):
        interest_l[i, 0, kl[i, :, 1].long(), kl[i, :, 0].long()] = 1.0
        interest_r[i, 0, kr[i, :, 1].long(), kr[i, :, 0].long()] = 1.0
    batch = {
        "disp": torch.full((b, 1, height, width), d),
        "valid": torch.ones(b, 1, height, width, dtype=torch.bool),
    }
    target = batched_ground_truth(kl, kr, mask, mask, batch["disp"], batch["valid"])
    # A teacher that is mostly right: 0.9 on the GT cell, the rest on the dustbin.
    assignment = torch.where(target, 0.9, 0.0)
    assignment[:, :-1, -1] += 0.1 * mask
    assignment[:, -1, :-1] += 0.1 * mask
    assignment = assignment * torch.cat([mask, mask.new_ones(b, 1)], 1)[:, :, None]
    assignment = assignment * torch.cat([mask, mask.new_ones(b, 1)], 1)[:, None, :]
    teacher = {
        "keypoints_l": kl,
        "keypoints_r": kr,
        "kp_mask_l": mask,
        "kp_mask_r": mask.clone(),
        "scores_l": torch.rand(b, k, generator=gen),
        "scores_r": torch.rand(b, k, generator=gen),
        "interest_l": interest_l,
        "interest_r": interest_r,
        "assignment": assignment,
    }
    feats_l = torch.randn(b, c, h, w, generator=gen)
    feats_r = torch.randn(b, c, h, w, generator=gen)
    return feats_l, feats_r, teacher, batch


def test_weights_decide_heads_and_parameters():
    full = ICGHeads(320)
    assert full.weights == {"intra": 100.0, "cross_soft": 0.5, "cross_hard": 0.5}
    assert full.needs_teacher
    assert (_n(full.intra), _n(full.cross)) == (224656, 1390977)
    assert (_n(ICGHeads(96).intra), _n(ICGHeads(96).cross)) == (21712, 1361857)
    intra_only = ICGHeads(96, lambda_cross_soft=0, lambda_cross_hard=0)
    assert intra_only.cross is None and _n(intra_only) == 21712
    cross_only = ICGHeads(96, lambda_intra=0)
    assert cross_only.intra is None and _n(cross_only) == 1361857
    nothing = ICGHeads(96, lambda_intra=0, lambda_cross_soft=0, lambda_cross_hard=0)
    assert not nothing.needs_teacher and nothing.weights == {} and _n(nothing) == 0
    with pytest.raises(ValueError, match="lambda_intra must be >= 0, got -1"):
        ICGHeads(96, lambda_intra=-1)


def test_forward_contract_and_stats():
    fl, fr, teacher, batch = _fabricate()
    icg = ICGHeads(16, intra_layers=1, cross_layers=1, descriptor_dim=16, num_heads=2)
    losses, stats = icg(fl, fr, teacher, batch)
    assert set(losses) == {"intra", "cross_soft", "cross_hard"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    assert stats["keypoints"].item() == pytest.approx((12 + 9) / 2)
    # image 0: 10 matches, 2 + 2 unmatched; image 1 (9 real keypoints): 9 matches, none.
    assert stats["gt_matches"].item() == pytest.approx(9.5)
    assert stats["gt_unmatched_l"].item() == pytest.approx(1.0)
    assert stats["gt_unmatched_r"].item() == pytest.approx(1.0)
    assert stats["teacher_precision"].item() == 1.0 and stats["teacher_recall"].item() == 1.0
    assert not any(v.requires_grad for v in stats.values())
    only_soft, _ = ICGHeads(16, lambda_intra=0, lambda_cross_hard=0, cross_layers=0)(
        fl, fr, teacher, batch
    )
    assert set(only_soft) == {"cross_soft"}


def test_ground_truth_reads_the_occlusion_of_noc_valid_as_of_occ():
    # KITTI and Middlebury state occlusion as noc_valid, SceneFlow as occ: the heads' GT
    # matches must treat an occluded left keypoint as unmatched under either.
    _, _, teacher, batch = _fabricate(b=1)
    icg = ICGHeads(16, intra_layers=1, cross_layers=1, descriptor_dim=16, num_heads=2)
    x, y = teacher["keypoints_l"][0, 0].long().tolist()
    occ = torch.zeros_like(batch["valid"])
    occ[0, 0, y, x] = True
    plain = icg.ground_truth(teacher, batch)
    with_occ = icg.ground_truth(teacher, {**batch, "occ": occ})
    with_noc = icg.ground_truth(teacher, {**batch, "noc_valid": batch["valid"] & ~occ})
    assert plain[0, 0, :-1].any() and not plain[0, 0, -1]  # visible: left 0 has its match
    assert torch.equal(with_noc, with_occ)
    assert with_occ[0, 0, -1] and not with_occ[0, 0, :-1].any()  # occluded: unmatched
    partner = plain[0, 0, :-1].nonzero().item()
    assert with_occ[0, -1, partner]  # and its right partner, reached by no one, too (dense GT)


@pytest.mark.parametrize("term", ["intra", "cross_soft", "cross_hard"])
def test_every_loss_reaches_the_features(term):
    fl, fr, teacher, batch = _fabricate()
    fl.requires_grad_(True)
    fr.requires_grad_(True)
    icg = ICGHeads(16, intra_layers=1, cross_layers=1, descriptor_dim=16, num_heads=2)
    losses, _ = icg(fl, fr, teacher, batch)
    losses[term].backward()
    assert fl.grad.abs().sum() > 0 and fr.grad.abs().sum() > 0
    assert torch.isfinite(fl.grad).all() and torch.isfinite(fr.grad).all()


def test_missing_teacher_key_is_named():
    fl, fr, teacher, batch = _fabricate()
    del teacher["assignment"]
    with pytest.raises(KeyError, match="assignment"):
        ICGHeads(16, lambda_intra=0, cross_layers=0)(fl, fr, teacher, batch)


def test_configs_compose_and_override():
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose(overrides=["+icg=full", "icg.cross_layers=6", "icg.lambda_intra=50"])
        icg = instantiate(cfg.icg)(feature_channels=96, feature_stride=4)
        assert isinstance(icg, ICGHeads) and len(icg.cross.self_blocks) == 6
        assert icg.weights == {"intra": 50.0, "cross_soft": 0.5, "cross_hard": 0.5}
        intra = instantiate(compose(overrides=["+icg=intra"]).icg)(feature_channels=96)
        assert intra.weights == {"intra": 100.0} and intra.cross is None
        soft = instantiate(compose(overrides=["+icg=intra_soft"]).icg)(feature_channels=96)
        assert soft.weights == {"intra": 100.0, "cross_soft": 0.5}
        assert compose(overrides=["+icg=none"]).icg is None


def test_learning_lowers_all_three_losses():
    torch.manual_seed(0)
    fl, fr, teacher, batch = _fabricate(b=1)
    feats_l, feats_r = torch.nn.Parameter(fl * 0.1), torch.nn.Parameter(fr * 0.1)
    icg = ICGHeads(
        16, intra_layers=1, cross_layers=1, descriptor_dim=32, num_heads=2, sinkhorn_iters=10
    )
    opt = torch.optim.Adam([feats_l, feats_r, *icg.parameters()], lr=3e-3)
    first = None
    for _ in range(120):  # ~1 s on an idle core; the losses fall ~50x by then
        losses, stats = icg(feats_l, feats_r, teacher, batch)
        first = first or {k: v.item() for k, v in losses.items()}
        opt.zero_grad()
        sum(icg.weights[k] * v for k, v in losses.items()).backward()
        opt.step()
    last = {k: v.item() for k, v in losses.items()}
    for key in first:
        assert last[key] < 0.2 * first[key], (key, first[key], last[key])
    assert stats["student_precision"].item() == 1.0


def _pad_teacher(teacher, extra):
    """The same teacher output with ``extra`` more padded keypoint slots per image."""
    out = dict(teacher)
    b = teacher["keypoints_l"].shape[0]
    for side in ("l", "r"):
        out[f"keypoints_{side}"] = torch.cat(
            [teacher[f"keypoints_{side}"], torch.zeros(b, extra, 2)], 1
        )
        out[f"kp_mask_{side}"] = torch.cat(
            [teacher[f"kp_mask_{side}"], torch.zeros(b, extra, dtype=torch.bool)], 1
        )
        out[f"scores_{side}"] = torch.cat([teacher[f"scores_{side}"], torch.zeros(b, extra)], 1)
    p = teacher["assignment"]
    k = p.shape[1] - 1
    padded = torch.zeros(b, k + extra + 1, k + extra + 1)
    padded[:, :k, :k] = p[:, :k, :k]
    padded[:, :k, -1] = p[:, :k, -1]
    padded[:, -1, :k] = p[:, -1, :k]
    out["assignment"] = padded
    return out


def test_trimming_the_padding_changes_no_loss():
    from icg_lightning.icg import trim_keypoint_padding

    fl, fr, teacher, batch = _fabricate()
    padded = _pad_teacher(teacher, 20)
    trimmed = trim_keypoint_padding(padded)
    assert trimmed["keypoints_l"].shape == (2, 12, 2) and trimmed["assignment"].shape == (2, 13, 13)
    assert torch.equal(trimmed["assignment"], teacher["assignment"])
    torch.manual_seed(0)
    icg = ICGHeads(16, intra_layers=1, cross_layers=1, descriptor_dim=16, num_heads=2).eval()
    with torch.no_grad():
        a, _ = icg(fl, fr, teacher, batch)
        b, _ = icg(fl, fr, padded, batch)
    for name in a:
        assert b[name].item() == pytest.approx(a[name].item(), rel=1e-5, abs=1e-6)


def test_a_checkpoint_with_the_heads_old_key_names_resumes():
    """Heads saved before ``qkv_q`` / ``qkv_kv`` became ``to_q`` / ``to_kv``: the resume check
    mapped the names, but Lightning's strict load right after ``on_load_checkpoint`` did not."""
    from torch import nn

    from icg_lightning.models.tiny_example import TinyStereo
    from icg_lightning.module import StereoLitModule

    torch.manual_seed(0)
    net = TinyStereo()
    module = StereoLitModule(net, teacher=nn.Identity(), icg=ICGHeads(net.feature_channels))
    state = module.state_dict()
    old = {
        k.replace(".to_q.", ".qkv_q.").replace(".to_kv.", ".qkv_kv."): v for k, v in state.items()
    }
    assert sum(k not in state for k in old) >= 4
    checkpoint = {"state_dict": old}
    module.on_load_checkpoint(checkpoint)
    fresh = StereoLitModule(TinyStereo(), teacher=nn.Identity(), icg=ICGHeads(net.feature_channels))
    fresh.load_state_dict(checkpoint["state_dict"], strict=True)
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in state.items())
