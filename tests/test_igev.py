"""IGEV-Stereo: parameter counts, timm/official key layouts, contract, loss, frozen BN, overfit."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
from torch import nn

from icg_lightning.models import unary_features
from icg_lightning.models.backbones.mobilenetv2 import (
    MobileNetV2Features,
    load_timm_weights,
    select_feature_keys,
)
from icg_lightning.models.igev import IGEVStereo, convert_official_state_dict, igev_sequence_loss
from icg_lightning.models.igev.geometry import CombinedGeoEncodingVolume, context_upsample
from icg_lightning.module import StereoLitModule
from icg_lightning.padding import pad_to_multiple, unpad

CPU_KW = {"max_disp": 96, "train_iters": 4, "valid_iters": 8, "hidden_dims": (64, 64, 64)}
OVERFIT_EPE = 1.0  # px, after 200 steps of the CPU config on one pair (slow test)
# Smallest legal model for the contract tests: the full feature network, a 32 px volume.
TINY_KW = {"max_disp": 32, "train_iters": 2, "valid_iters": 2, "hidden_dims": (32, 32, 32)}

# Real key names and shapes of timm's ``mobilenetv2_100`` state dict (stem, each block type,
# first/last stage, and the classifier part that select_feature_keys drops).
TIMM_KEYS = {
    "conv_stem.weight": (32, 3, 3, 3),
    "bn1.running_var": (32,),
    "blocks.0.0.conv_dw.weight": (32, 1, 3, 3),
    "blocks.0.0.conv_pw.weight": (16, 32, 1, 1),
    "blocks.0.0.bn2.bias": (16,),
    "blocks.1.0.conv_pw.weight": (96, 16, 1, 1),
    "blocks.1.0.conv_dw.weight": (96, 1, 3, 3),
    "blocks.1.0.conv_pwl.weight": (24, 96, 1, 1),
    "blocks.3.3.conv_pw.weight": (384, 64, 1, 1),
    "blocks.4.0.conv_pwl.weight": (96, 384, 1, 1),
    "blocks.5.0.conv_dw.weight": (576, 1, 3, 3),
    "blocks.5.2.conv_pwl.weight": (160, 960, 1, 1),
    "blocks.5.2.bn3.num_batches_tracked": (),
    "blocks.6.0.conv_pwl.weight": (320, 960, 1, 1),
}
TIMM_HEAD = {
    "conv_head.weight": (1280, 320, 1, 1),
    "bn2.weight": (1280,),
    "classifier.weight": (1000, 1280),
    "classifier.bias": (1000,),
}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # One intra-op thread: on a shared 2-core machine, 2 OpenMP threads that get descheduled at
    # every barrier made these small convolutions 5-20x slower than one thread.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(scope="module")
def tiny_net() -> IGEVStereo:
    torch.manual_seed(0)
    return IGEVStereo(**TINY_KW)


def test_parameter_counts():
    net = IGEVStereo()
    assert _count(net) == 12_598_114
    assert _count(net.feature.backbone) == 1_337_792  # stages 0..5, what IGEV runs
    assert _count(MobileNetV2Features(num_stages=7)) == 1_811_712  # timm features_only model
    assert _count(IGEVStereo(**CPU_KW)) == 8_449_378
    assert (net.max_disp, net.feature_channels, net.feature_stride) == (192, 96, 4)
    assert (net.train_iters, net.valid_iters) == (22, 32)


def test_backbone_has_timm_layout():
    state = MobileNetV2Features(num_stages=7).state_dict()
    for key, shape in TIMM_KEYS.items():
        assert tuple(state[key].shape) == shape, key
    assert len(state) == 306  # 51 convs + 51 BNs x 5 entries


def _timm_checkpoint(seed: int = 3) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    full = {k: v.clone() for k, v in MobileNetV2Features(num_stages=7).state_dict().items()}
    full.update({k: torch.zeros(s) for k, s in TIMM_HEAD.items()})
    for value in full.values():
        if value.is_floating_point():
            value.uniform_(0.5, 1.5, generator=gen)
    return full


def test_timm_checkpoint_loads_strictly(tmp_path, caplog):
    full = _timm_checkpoint()
    kept = select_feature_keys({"module." + k: v for k, v in full.items()})
    assert not any(k.startswith(("blocks.6.", "conv_head", "bn2.", "classifier")) for k in kept)
    assert len(kept) == len(full) - 4 - 18  # the 4 head tensors, stage 6: 3 convs + 3 BNs x 5

    path = tmp_path / "mobilenetv2_100.pth"
    torch.save({"state_dict": full}, path)
    with caplog.at_level(logging.WARNING):
        net = IGEVStereo(**TINY_KW, backbone_weights=str(path))
    assert "random weights" not in caplog.text
    loaded = net.feature.backbone.state_dict()
    assert torch.equal(loaded["blocks.5.2.conv_pwl.weight"], full["blocks.5.2.conv_pwl.weight"])
    assert torch.equal(loaded["bn1.running_var"], full["bn1.running_var"])

    full7 = MobileNetV2Features(num_stages=7)
    torch.save({"model": full}, path)
    load_timm_weights(full7, path)  # stage 6 kept for the 7-stage module
    assert torch.equal(full7.blocks[6][0].conv_pwl.weight, full["blocks.6.0.conv_pwl.weight"])


def test_wrong_or_missing_checkpoint_fails(tmp_path, caplog):
    full = _timm_checkpoint()
    full["blocks.2.0.conv_pwll.weight"] = full.pop("blocks.2.0.conv_pwl.weight")
    path = tmp_path / "bad.pth"
    torch.save(full, path)
    with pytest.raises(RuntimeError, match=r"conv_pwll"):
        load_timm_weights(MobileNetV2Features(), path)
    with pytest.raises(FileNotFoundError, match=r"nowhere\.pth"):
        load_timm_weights(MobileNetV2Features(), tmp_path / "nowhere.pth")
    with caplog.at_level(logging.WARNING):
        IGEVStereo(**TINY_KW)
    assert "accuracy will be lower" in caplog.text


def test_official_checkpoint_keys_convert():
    official = {
        "module.feature.conv_stem.weight": 0,
        "module.feature.bn1.running_mean": 1,
        "module.feature.block0.0.0.conv_dw.weight": 2,
        "module.feature.block3.0.3.conv_pwl.weight": 3,
        "module.feature.block3.1.0.conv_pw.weight": 4,
        "module.feature.block4.0.2.bn3.bias": 5,
        "module.feature.deconv32_16.conv1.conv.weight": 6,
        "module.cnet.layer2.0.norm3.weight": 7,
        "module.cnet.layer2.0.downsample.1.weight": 8,
        "module.update_block.gru04.convz.weight": 9,
    }
    assert convert_official_state_dict(official) == {
        "feature.backbone.conv_stem.weight": 0,
        "feature.backbone.bn1.running_mean": 1,
        "feature.backbone.blocks.0.0.conv_dw.weight": 2,
        "feature.backbone.blocks.3.3.conv_pwl.weight": 3,
        "feature.backbone.blocks.4.0.conv_pw.weight": 4,
        "feature.backbone.blocks.5.2.bn3.bias": 5,
        "feature.deconv32_16.conv1.conv.weight": 6,
        "cnet.layer2.0.downsample.1.weight": 8,
        "update_block.gru04.convz.weight": 9,
    }
    keys = set(IGEVStereo(**TINY_KW).state_dict())
    assert set(convert_official_state_dict(official)) <= keys


def test_eval_odd_size_and_decode_equals_forward(tiny_net):
    net = tiny_net.eval()
    torch.manual_seed(1)
    left, right = torch.rand(1, 3, 45, 70), torch.rand(1, 3, 45, 70)
    with pytest.raises(ValueError, match=r"divisible by 32, got 45x70"):
        net(left, right)  # the network pads nothing: the LightningModule does
    padded_l, pads = pad_to_multiple(left, 32)
    padded_r, _ = pad_to_multiple(right, 32)
    assert pads == (0, 26, 19, 0)  # to 64x96, on the top and the right
    with torch.no_grad():
        out = net(padded_l, padded_r)
        feats_l, feats_r = net.features(padded_l, padded_r)
        again = net.decode(feats_l, feats_r, padded_l, padded_r)
        predicted = StereoLitModule(net).predict_disparity(left, right)
    assert set(out) == {"disp"} and set(feats_l) == {"unary", "pyramid", "stem_2x"}
    assert torch.equal(out["disp"], again["disp"])
    assert predicted.shape == (1, 1, 45, 70)
    assert torch.equal(predicted, unpad(out["disp"], pads))
    assert unary_features(feats_l).shape == (1, 96, 16, 24)
    assert unary_features(feats_r).shape == (1, 96, 16, 24)
    assert feats_l["stem_2x"].shape == (1, 32, 32, 48)


def test_train_outputs_and_size_check(tiny_net):
    net = tiny_net.train()
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    out = net(left, right)
    assert len(out["disp_preds"]) == TINY_KW["train_iters"] + 1
    assert all(p.shape == (2, 1, 32, 64) for p in out["disp_preds"])
    assert out["disp"] is out["disp_preds"][-1]
    out["disp"].mean().backward()  # the last prediction reaches the match features
    assert net.desc.weight.grad is not None and net.desc.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=r"divisible by 32, got 64x100"):
        net(torch.rand(1, 3, 64, 100), torch.rand(1, 3, 64, 100))


def test_sequence_loss_hand_computed():
    gt = torch.tensor([1.0, 1.0, 1.0, 250.0, 5.0]).view(1, 1, 1, 5)
    valid = torch.tensor([True, True, True, True, False]).view(1, 1, 1, 5)
    init = torch.tensor([1.0, 2.0, 4.0, 0.0, 0.0]).view(1, 1, 1, 5)
    p0 = torch.tensor([2.0, 2.0, 2.0, 0.0, 9.0]).view(1, 1, 1, 5)
    p1 = torch.tensor([1.0, 1.5, 1.0, 0.0, 9.0]).view(1, 1, 1, 5)
    # valid & gt < 192 keeps pixels 0..2. smooth-L1 of |0|,|1|,|3| = 0, 0.5, 2.5 -> mean 1.
    # L1 p0 = 1, p1 = 0.5/3; N=2 -> decay 0.9**15 on p0.
    expected = 1.0 + 0.9**15 * 1.0 + 0.5 / 3
    loss = igev_sequence_loss(init, [p0, p1], gt, valid)
    assert math.isclose(loss.item(), expected, rel_tol=1e-6)
    # float valid map (the official convention: >= 0.5 is valid) gives the same
    loss_float_mask = igev_sequence_loss(init, [p0, p1], gt, valid.float())
    assert math.isclose(loss_float_mask.item(), expected, rel_tol=1e-6)
    # N=22: the first prediction weighs 0.9**15 exactly
    preds = [p0] + [gt.clone() for _ in range(21)]
    first = igev_sequence_loss(init, preds, gt, valid).item() - 1.0
    assert math.isclose(first, 0.9**15 * 1.0, rel_tol=1e-5)
    # N=1 weighs 1; no valid pixel -> exact zero with a graph
    assert math.isclose(igev_sequence_loss(init, [p1], gt, valid).item(), 1 + 0.5 / 3, rel_tol=1e-6)
    empty = igev_sequence_loss(init.requires_grad_(), [p1], gt, torch.zeros_like(valid))
    assert empty.item() == 0.0 and empty.requires_grad


def test_frozen_batchnorm(tiny_net):
    net = tiny_net.train()
    bn2d = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    bn3d = [m for m in net.modules() if isinstance(m, nn.BatchNorm3d)]
    assert len(bn2d) == 89 and len(bn3d) == 16
    assert not any(m.training for m in bn2d) and all(m.training for m in bn3d)
    before = net.feature.backbone.bn1.running_mean.clone()
    net(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64), iters=1)
    assert torch.equal(before, net.feature.backbone.bn1.running_mean)
    # trainer=ddp's sync_batchnorm turns every BatchNorm into a SyncBatchNorm: the 2-D ones
    # stay frozen (the official freeze_bn checks for SyncBatchNorm too)
    synced = nn.SyncBatchNorm.convert_sync_batchnorm(IGEVStereo(**TINY_KW)).train()
    states = [m.training for m in synced.modules() if isinstance(m, nn.SyncBatchNorm)]
    assert len(states) == 105 and states.count(False) == 89
    assert not synced.feature.backbone.bn1.training and synced.cost_agg.conv1[0].bn.training
    unfrozen = IGEVStereo(**TINY_KW, freeze_bn=False).train()
    assert all(m.training for m in unfrozen.modules() if isinstance(m, nn.BatchNorm2d))
    assert not any(m.training for m in net.eval().modules())


def test_batchnorm_stays_frozen_through_a_lightning_fit(tmp_path):
    """Lightning (>= 2.2) does not call ``.train()`` when fitting, so the freeze must hold from
    the constructor on: one fitted step leaves every 2-D BatchNorm's statistics unchanged, while
    the 3-D ones (trained in the official recipe) move. Fails on a network that froze only in
    ``train()``."""
    import lightning.pytorch as pl

    torch.manual_seed(0)
    net = IGEVStereo(**TINY_KW)
    assert not any(m.training for m in net.modules() if isinstance(m, nn.BatchNorm2d))
    before = {k: v.clone() for k, v in net.state_dict().items() if "running_mean" in k}
    disp = torch.rand(1, 64, 64) * 20 + 1
    sample = {
        "left": torch.rand(3, 64, 64),
        "right": torch.rand(3, 64, 64),
        "disp": disp,
        "valid": torch.ones_like(disp, dtype=torch.bool),
    }
    trainer = pl.Trainer(
        max_steps=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    module = StereoLitModule(net, optimizer=lambda params: torch.optim.SGD(params, lr=1e-3))
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader([sample]))
    after = net.state_dict()
    moved = {k for k, v in before.items() if not torch.equal(v, after[k])}
    bn3d = {f"{n}.running_mean" for n, m in net.named_modules() if isinstance(m, nn.BatchNorm3d)}
    assert moved and moved <= bn3d
    assert after["feature.backbone.bn1.num_batches_tracked"] == 0


@pytest.mark.parametrize("layers", [1, 2])
def test_fewer_gru_layers_leave_no_trainable_parameter_without_gradient(layers):
    """DDP stops at the second step on a trainable parameter that got no gradient; the levels
    that fewer GRU layers skip keep their keys (official checkpoints map) but are not trained."""
    torch.manual_seed(0)
    net = IGEVStereo(**TINY_KW, n_gru_layers=layers).train()
    left, right = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    gt = torch.rand(1, 1, 64, 64) * 20 + 1
    net.disparity_loss(net(left, right), gt, torch.ones_like(gt, dtype=torch.bool)).backward()
    missing = [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    frozen = {
        n.split(".")[0] + "." + n.split(".")[1]
        for n, p in net.named_parameters()
        if not p.requires_grad
    }
    expected = {"cnet.layer5", "cnet.outputs16", "update_block.gru16", "cost_agg.conv1_up"}
    if layers == 1:
        expected |= {"cnet.layer4", "cnet.outputs08", "update_block.gru08"}
    assert frozen == expected
    # only the per-level context convolutions are built per layer, as in the official code
    three = set(IGEVStereo(**TINY_KW).state_dict())
    assert {k.split(".")[0] for k in three ^ set(net.state_dict())} == {"context_zqr_convs"}


@pytest.mark.parametrize("option", ["train_iters", "valid_iters"])
def test_iteration_counts_below_one_are_refused(option):
    with pytest.raises(ValueError, match=f"{option} must be at least 1 GRU iteration, got 0"):
        IGEVStereo(**{**TINY_KW, option: 0})


def test_geometry_lookup_and_upsample():
    torch.manual_seed(0)
    f1, f2 = torch.randn(1, 4, 2, 8), torch.randn(1, 4, 2, 8)
    geo = torch.randn(1, 3, 8, 2, 8)
    lookup = CombinedGeoEncodingVolume(f1, f2, geo, num_levels=2, radius=1)
    disp = torch.full((1, 1, 2, 8), 2.0)
    coords = torch.arange(8.0).view(1, 1, 8, 1).expand(1, 2, 8, 1)
    out = lookup(disp, coords)
    assert out.shape == (1, 2 * 3 * (3 + 1), 2, 8)
    y, x = 1, 5
    # level 0: geometry channel c at disparities 1,2,3, then correlation with right x-3, x-2, x-1
    assert torch.allclose(out[0, 3:6, y, x], geo[0, 1, 1:4, y, x])
    dots = torch.stack([(f1[0, :, y, x] * f2[0, :, y, x - d]).sum() for d in (3, 2, 1)])
    assert torch.allclose(out[0, 9:12, y, x], dots, atol=1e-5)
    up = context_upsample(torch.full((1, 1, 2, 3), 7.0), torch.full((1, 9, 8, 12), 1 / 9))
    # the border's zero padding enters the 3x3 mix: corner 4/9, edge 6/9, interior 1
    assert up.shape == (1, 1, 8, 12)
    assert math.isclose(up[0, 0, 0, 0].item(), 7 * 4 / 9, rel_tol=1e-6)
    assert math.isclose(up[0, 0, 0, 5].item(), 7 * 6 / 9, rel_tol=1e-6)


def _overfit(kwargs: dict, steps: int, size: tuple[int, int], max_disp: float, lr: float):
    """Train on one synthetic pair; return the eval EPE (valid pixels) before and after."""
    synthetic = pytest.importorskip("icg_lightning.data.synthetic")
    pair = synthetic.make_pair(0, size[0], size[1], max_disp)
    left = torch.from_numpy(np.ascontiguousarray(pair["left"])).permute(2, 0, 1)[None]
    right = torch.from_numpy(np.ascontiguousarray(pair["right"])).permute(2, 0, 1)[None]
    gt = torch.from_numpy(pair["disp_left"])[None, None].float()
    valid = gt > 0
    torch.manual_seed(0)
    net = IGEVStereo(**kwargs)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-5)

    def epe() -> float:
        with torch.no_grad():
            return (net.eval()(left, right)["disp"] - gt).abs()[valid].mean().item()

    start = epe()
    for _ in range(steps):
        net.train()
        loss = net.disparity_loss(net(left, right), gt, valid)
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
    return start, epe()


def test_overfit_short():
    # 32x64 pair, disparities 2.8..15.2 px (std 3.4): 12 steps take the EPE from 9.0 to 2.3 px
    # (measured), i.e. past the scale of the disparities and below the spread of a constant guess.
    start, end = _overfit(TINY_KW, 12, (32, 64), 16.0, lr=5e-4)
    assert start > 6.0
    assert end < 3.0


@pytest.mark.slow
def test_overfit_cpu_config():
    # The CPU configuration on a 64x128 pair with disparities 8.6..45.3 px.
    start, end = _overfit(CPU_KW, 200, (64, 128), 48.0, lr=1e-3)
    assert start > 20.0
    assert end < OVERFIT_EPE


def test_configs_instantiate():
    from pathlib import Path

    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[1] / "conf"
    net = instantiate(OmegaConf.load(conf / "model" / "igev_cpu.yaml"))
    assert isinstance(net, IGEVStereo) and _count(net) == 8_449_378
    assert (net.max_disp, net.train_iters, net.valid_iters) == (96, 4, 8)
    default = OmegaConf.load(conf / "model" / "igev_stereo.yaml")
    assert default.max_disp == 192 and list(default.hidden_dims) == [128, 128, 128]
    # the group's file as Hydra places it (its values interpolate ${optim.lr})
    optim = OmegaConf.create({"optim": OmegaConf.load(conf / "optim" / "igev.yaml")}).optim
    assert (optim.interval, optim.gradient_clip_val) == ("step", 1.0)
    opt = instantiate(optim.optimizer)(net.parameters())
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.defaults["weight_decay"] == 1e-5 and opt.defaults["eps"] == 1e-8
    sched = instantiate(optim.scheduler)(opt, total_steps=1000)
    lrs = []
    for _ in range(12):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    # linear warm-up over 1% of the steps from max_lr/25 to 2e-4, then linear decay
    assert math.isclose(lrs[0], 2e-4 / 25, rel_tol=1e-6)
    assert math.isclose(max(lrs), 2e-4, rel_tol=1e-6) and lrs.index(max(lrs)) == 9


def test_every_trainable_parameter_reaches_the_training_loss(tiny_net):
    """DDP (trainer=ddp, find_unused_parameters=False) stops at the second step on a trainable
    parameter without a gradient; the official layout's unused BatchNorm is frozen."""
    net = tiny_net.train()
    net.zero_grad(set_to_none=True)
    left, right = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    gt = torch.rand(1, 1, 64, 64) * 20 + 1
    net.disparity_loss(net(left, right), gt, torch.ones_like(gt, dtype=torch.bool)).backward()
    missing = [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    frozen = [n for n, p in net.named_parameters() if not p.requires_grad]
    assert frozen == ["cost_agg.conv1_up.bn.weight", "cost_agg.conv1_up.bn.bias"]
