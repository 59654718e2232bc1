"""Resumable runs: a CPU run killed with SIGKILL mid-epoch continues where it stopped."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from helpers import TINY_SYNTHETIC
from icg_lightning.callbacks import LastCheckpoint, find_last_checkpoint
from icg_lightning.study import keep_earlier_sitting, sitting_logs, summarise_training

REPO = Path(__file__).resolve().parents[1]


def _command(run_dir: Path, data_dir: Path, *extra: str, every: int = 4) -> list[str]:
    overrides = [
        *TINY_SYNTHETIC,
        "data.num_workers=2",  # worker processes: their random state must come back too
        "data.train_dataset.transform.height=48",  # random crops of the 64x128 pairs
        "data.train_dataset.transform.width=96",
        "icg=none",
        "seed=5",
        "trainer.max_steps=12",  # 4 epochs of 3 batches: the kill and the resume cross epochs
        "trainer.max_epochs=-1",
        "trainer.limit_val_batches=0",
        "test=false",
        "logger=csv",
        "trainer.log_every_n_steps=1",
        "+logger.csv.flush_logs_every_n_steps=1",  # a killed sitting keeps what it logged
        f"callbacks.last_checkpoint.every_n_train_steps={every}",
        "module.stream_record_batches=100",
        "module.image_log_every_n_steps=0",
        f"paths.data_dir={data_dir}",
        f"hydra.run.dir={run_dir}",
    ]
    return [sys.executable, "-m", "icg_lightning.train", *overrides, *extra]


def _run(command: list[str]) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


def _logged_steps(metrics_csv: Path) -> set[int]:
    """The steps with a ``train/epe`` row in a running sitting's CSV log (a line being written
    when it is read is skipped, or the read is tried again at the next poll)."""
    try:
        with metrics_csv.open() as f:
            return {int(r["step"]) for r in csv.DictReader(f) if r.get("train/epe")}
    except (OSError, ValueError, KeyError, TypeError):
        return set()


def _final_state(run_dir: Path) -> dict:
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return {
        "step": ckpt["global_step"],
        "lr": ckpt["optimizer_states"][0]["param_groups"][0]["lr"],
        "weights": ckpt["state_dict"],
    }


@pytest.mark.slow
@pytest.mark.parametrize("every", [4, 3], ids=["mid-epoch", "epoch-boundary"])
def test_sigkill_then_resume_matches_the_uninterrupted_run(tmp_path, data_dir, every):
    """Killed after a checkpoint mid-epoch (every 4 steps, epochs of 3), or after one written at
    the end of an epoch (every 3: the study's case, 100-step epochs and checkpoints).

    The kill comes once the sitting has logged the step after its first checkpoint, not as soon
    as ``last.ckpt`` appears: Lightning writes a step's log row after ``on_train_batch_end``,
    where the checkpoint is saved, so a kill in the milliseconds between loses that one row,
    which no later sitting replays (a kill timed by the checkpoint's appearance fell there in
    one ``make test-full`` of 2026-12-21: ``train/epe/first`` was the mean of steps 0-2, 29.5
    against 25.8). Training resumes exactly either way (``LastCheckpoint``)."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    _run(_command(whole, data_dir, every=every))

    env = dict(os.environ, OMP_NUM_THREADS="1")
    victim = subprocess.Popen(
        _command(killed, data_dir, every=every),
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    last = killed / "checkpoints" / "last.ckpt"
    log = killed / "csv" / "metrics.csv"
    deadline = time.time() + 300
    while every not in _logged_steps(log) and time.time() < deadline and victim.poll() is None:
        time.sleep(0.05)
    assert last.is_file(), "the run never wrote last.ckpt"
    assert every in _logged_steps(log), "the run never logged the step after its checkpoint"
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    saved_step = torch.load(last, map_location="cpu", weights_only=False)["global_step"]
    if every == 4:
        assert saved_step in (4, 8)  # mid-epoch (epoch 1 after its first batch, or epoch 2)
    else:
        assert saved_step in (3, 6, 9)  # the last batch of an epoch

    keep_earlier_sitting(killed)  # what the study's runner does before it resumes a run
    _run(_command(killed, data_dir, "ckpt_path=last", every=every))

    a, b = _final_state(whole), _final_state(killed)
    assert a["step"] == b["step"] == 12
    assert b["lr"] == pytest.approx(a["lr"], rel=1e-12)
    # The steps after the resume saw the batches the uninterrupted run saw at those steps.
    stream_a = {r["step"]: r for r in json.loads((whole / "data_stream.json").read_text())}
    stream_b = json.loads((killed / "data_stream.json").read_text())
    # the record made before the kill came back with the checkpoint: the whole run's stream
    assert [r["step"] for r in stream_b] == list(range(12))
    for r in stream_b:
        assert r["id"] == stream_a[r["step"]]["id"] and r["crop"] == stream_a[r["step"]]["crop"]
    for name, value in a["weights"].items():
        assert torch.allclose(value.float(), b["weights"][name].float(), atol=1e-5), name

    # The training log: Lightning's CSV logger rewrote metrics.csv from the resumed step on;
    # with the earlier sitting kept aside, the run's summary is the uninterrupted run's.
    assert summarise_training(killed / "csv" / "metrics.csv")["steps/first"] == saved_step
    summary_a = summarise_training(whole / "csv" / "metrics.csv", last=4)
    summary_b = summarise_training(sitting_logs(killed), last=4)
    assert summary_a["steps/first"] == summary_b["steps/first"] == 0
    assert summary_a["steps/last"] == summary_b["steps/last"] == 11
    assert summary_b.keys() == summary_a.keys()
    for key, value in summary_a.items():
        assert summary_b[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key


def test_find_last_checkpoint_newest_and_message(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no last.ckpt under .*hydra.run.dir="):
        find_last_checkpoint(tmp_path)
    old = tmp_path / "a" / "last.ckpt"
    new = tmp_path / "b" / "checkpoints" / "last.ckpt"
    for path in (old, new):
        path.parent.mkdir(parents=True)
        path.write_bytes(b"x")
    os.utime(old, (1, 1))
    assert find_last_checkpoint(tmp_path) == new
    with pytest.raises(ValueError, match="every_n_train_steps"):
        LastCheckpoint(tmp_path, every_n_train_steps=-1)
