"""TinyStereo, the network of docs/own_network.md: its size, its contract, training with ICG."""

from __future__ import annotations

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from helpers import CONF_DIR, TINY_SYNTHETIC, compose_config
from icg_lightning.export import export
from icg_lightning.models import tiny_example, unary_features
from icg_lightning.models.tiny_example import TinyStereo, group_correlation_volume
from icg_lightning.train import build, train

# The docstring's table, layer by layer: 3x3 conv cin->cout = 9*cin*cout (no bias), 3x3x3 conv
# = 27*cin*cout, BatchNorm = 2*c.
STEM = (9 * 3 * 32 + 64) + (9 * 32 * 32 + 64) + (9 * 32 * 64 + 128)  # 28,768
BLOCKS = 2 * 2 * (9 * 64 * 64 + 128)  # 147,968
AGG = 2 * (27 * 16 * 16 + 32)  # 13,888 each for agg0 (16 groups in) and agg1
HEADS = 2 * ((27 * 16 * 16 + 32) + 27 * 16)  # 14,752
PARAMETERS = 219_264


def _net(**overrides) -> TinyStereo:
    """The network of conf/model/tiny_example.yaml (with ``overrides``)."""
    return hydra.utils.instantiate(
        OmegaConf.load(CONF_DIR / "model" / "tiny_example.yaml"), **overrides
    )


def test_parameter_count_is_the_docstring_table():
    net = _net()
    assert STEM + BLOCKS + 2 * AGG + HEADS == PARAMETERS
    assert sum(p.numel() for p in net.parameters()) == PARAMETERS
    assert sum(p.numel() for p in net.stem.parameters()) == STEM
    assert sum(p.numel() for p in net.blocks.parameters()) == BLOCKS
    assert sum(p.numel() for p in net.agg0.parameters()) == AGG
    assert sum(p.numel() for p in net.agg1.parameters()) == AGG
    heads = [*net.head0.parameters(), *net.head1.parameters()]
    assert sum(p.numel() for p in heads) == HEADS
    assert (
        "219,264" in tiny_example.__doc__
        and "219,264" in (CONF_DIR / "model" / "tiny_example.yaml").read_text()
    )


def test_contract():
    torch.manual_seed(0)
    net = _net()
    assert (net.max_disp, net.feature_channels, net.feature_stride) == (64, 64, 4)
    left, right = torch.rand(2, 3, 64, 128), torch.rand(2, 3, 64, 128)
    feats_l, feats_r = net.features(left, right)
    assert unary_features(feats_l).shape == feats_r.shape == (2, 64, 16, 32)
    out = net.decode(feats_l, feats_r, left, right)
    assert [p.shape for p in out["disp_preds"]] == [(2, 1, 64, 128)] * 2  # coarse, final
    assert out["disp"] is out["disp_preds"][-1]
    net.eval()
    with torch.no_grad():
        out = net(left, right)
        assert len(out["disp_preds"]) == 1 and out["disp"].shape == (2, 1, 64, 128)
        assert torch.equal(out["disp"], net.decode(*net.features(left, right), left, right)["disp"])
        assert out["disp"].min() >= 0 and out["disp"].max() <= 4 * (64 // 4 - 1)
    gt = torch.full((2, 1, 64, 128), 10.0)
    assert net.disparity_loss(out, gt, torch.ones_like(gt, dtype=torch.bool)) > 0
    none = net.disparity_loss(out, gt, torch.zeros_like(gt, dtype=torch.bool))
    assert none == 0
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.rand(1, 3, 62, 128), torch.rand(1, 3, 62, 128))
    with pytest.raises(ValueError, match="divisible by num_groups"):
        TinyStereo(num_groups=5)


def test_volume_compares_x_with_x_minus_d():
    gen = torch.Generator().manual_seed(0)
    left, right = torch.randn(1, 8, 3, 10, generator=gen), torch.randn(1, 8, 3, 10, generator=gen)
    volume = group_correlation_volume(left, right, num_disp=4, num_groups=2)
    assert volume.shape == (1, 2, 4, 3, 10)
    d, x = 3, 7
    expected = (left[0, :4, :, x] * right[0, :4, :, x - d]).mean(0)
    assert torch.allclose(volume[0, 0, d, :, x], expected)
    assert torch.equal(volume[:, :, d, :, :d], torch.zeros(1, 2, 3, d))  # no partner: zero


def test_one_batch_overfits_with_icg_full(tmp_path, data_dir):
    """Eight optimizer steps on one batch with every ICG term: all of L_total falls."""
    overrides = ["model=tiny_example", "icg=full", "test_benchmarks=[]", *TINY_SYNTHETIC]
    cfg = compose_config("train", overrides, tmp_path, data_dir)
    datamodule, module = build(cfg)
    datamodule.prepare_data()
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    module.train()
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-3)
    totals = []
    for _ in range(8):
        losses, stats, _ = module.compute_losses(batch)
        assert {"disp", "intra", "cross_soft", "cross_hard"} <= set(losses)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
        totals.append(float(losses["total"].detach()))
    assert totals[-1] < 0.8 * totals[0], totals


def test_short_run_with_icg_exports_the_bare_tiny_network(tmp_path, data_dir):
    overrides = [
        "model=tiny_example",
        "icg=full",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=3",
        "logger=csv",
        "test_benchmarks=[]",
        *TINY_SYNTHETIC,
    ]
    cfg = compose_config("train", overrides, tmp_path, data_dir)
    _, initial = build(cfg)  # the run's own initial weights (build seeds first)
    before = {k: v.clone() for k, v in initial.net.state_dict().items()}
    metrics = train(cfg)
    assert torch.isfinite(torch.tensor(metrics["train/loss_total"]))
    ckpt_path = tmp_path / "out" / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt_path, weights_only=False)["state_dict"]
    assert any(k.startswith("icg.") for k in state)  # the heads trained alongside
    after = {k[len("net.") :]: v for k, v in state.items() if k.startswith("net.")}
    changed = [
        k for k, v in before.items() if v.is_floating_point() and not torch.equal(v, after[k])
    ]
    assert "blocks.0.body.0.0.weight" in changed and "head1.2.weight" in changed
    result = export(ckpt_path, tmp_path / "net.pt", "weights")
    exported = torch.load(result["path"], weights_only=False)["state_dict"]
    assert exported.keys() == before.keys()  # no icg.* key
    assert result["parameters"] == PARAMETERS
