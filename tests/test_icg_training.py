"""A few hundred CPU steps of the real pipeline with icg=full lower all three ICG losses."""

from __future__ import annotations

import csv

import pytest

from helpers import TINY_SYNTHETIC, compose_config
from icg_lightning.train import train


@pytest.mark.slow
def test_icg_losses_decrease_on_the_synthetic_set(tmp_path, data_dir):
    steps = 240
    overrides = [
        "icg=full",
        "teacher=aliked_lightglue",
        "teacher.max_keypoints=128",
        "logger=csv",
        "callbacks=none",
        "test=false",
        f"trainer.max_steps={steps}",
        "trainer.max_epochs=1000",
        "trainer.log_every_n_steps=1",
        "trainer.limit_val_batches=0",
        *TINY_SYNTHETIC,
    ]
    cfg = compose_config("train", overrides, tmp_path, data_dir)
    train(cfg)
    with open(tmp_path / "out" / "csv" / "metrics.csv") as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/loss_intra")]
    assert len(rows) >= steps - 5
    window = 40
    for name in ("intra", "cross_soft", "cross_hard"):
        values = [float(r[f"train/loss_{name}"]) for r in rows]
        first = sum(values[:window]) / window
        last = sum(values[-window:]) / window
        # measured: see the closing note of the ICG issue; a drop of a quarter is required
        assert last < 0.75 * first, f"{name}: {first:.4f} -> {last:.4f}"
