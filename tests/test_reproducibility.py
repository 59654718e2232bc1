"""Seeded, deterministic CPU runs repeat bit for bit; each run records what made it."""

from __future__ import annotations

import csv
import json

import yaml

from helpers import TINY_SYNTHETIC, compose_config
from icg_lightning.train import train


def _losses(out_dir):
    with (out_dir / "csv" / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("train/loss_total")]
    return [
        (r["step"], r["train/loss_total"], r["train/loss_intra"], r["train/loss_cross_hard"])
        for r in rows
    ]


def test_two_deterministic_runs_give_bit_identical_losses(tmp_path, data_dir):
    overrides = [
        *TINY_SYNTHETIC,
        "data.train_dataset.transform.height=48",
        "data.train_dataset.transform.width=96",
        "icg=full",
        "teacher.max_keypoints=32",
        "seed=11",
        "trainer.deterministic=true",
        "trainer.max_steps=3",
        "trainer.max_epochs=-1",
        "trainer.limit_val_batches=0",
        "trainer.log_every_n_steps=1",
        "test=false",
        "logger=csv",
        "callbacks=none",
    ]
    runs = []
    for name in ("a", "b"):
        cfg = compose_config("train", overrides, tmp_path / name, data_dir)
        train(cfg)
        runs.append(tmp_path / name / "out")
    first, second = _losses(runs[0]), _losses(runs[1])
    assert len(first) == 3 and first == second  # the logged strings, digit for digit
    info = json.loads((runs[0] / "run_info.json").read_text())
    assert info["seed"] == 11 and info["deterministic"] is True
    assert set(info["git"]) == {"commit", "dirty"}
    resolved = yaml.safe_load((runs[0] / "config_resolved.yaml").read_text())
    # resolved: the module's icg node is the icg option's values, not "${icg}"
    assert resolved["seed"] == 11 and resolved["module"]["icg"]["lambda_intra"] == 100.0
