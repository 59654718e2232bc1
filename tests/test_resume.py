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

import lightning.pytorch as pl
import pytest
import torch

from helpers import TINY_SYNTHETIC
from icg_lightning.callbacks import LastCheckpoint, find_last_checkpoint
from icg_lightning.study import keep_earlier_sitting, sitting_logs, summarise_training

REPO = Path(__file__).resolve().parents[1]


# By epochs, validated after each, with GwcNet's epoch-wise MultiStepLR halving after epochs
# 2 and 3: what the experiments run (a lost or repeated scheduler step shows in the final LR).
BY_EPOCHS = (
    "trainer.max_steps=-1",
    "trainer.max_epochs=4",
    "trainer.limit_val_batches=1",
    "optim=gwcnet",
    "optim.scheduler.milestones=[2,3]",
)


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


def _validations(logs: list[Path]) -> dict[int, float]:
    """``val/epe`` by step, over a run's sittings' CSV logs."""
    rows = {}
    for log in logs:
        with log.open() as f:
            rows.update(
                {int(r["step"]): float(r["val/epe"]) for r in csv.DictReader(f) if r.get("val/epe")}
            )
    return rows


@pytest.mark.slow
@pytest.mark.parametrize(
    "every, by_epochs",
    [(4, False), (3, False), (3, True)],
    ids=["mid-epoch", "epoch-boundary", "epoch-boundary-by-epochs"],
)
def test_sigkill_then_resume_matches_the_uninterrupted_run(tmp_path, data_dir, every, by_epochs):
    """Killed after a checkpoint mid-epoch (every 4 steps, epochs of 3), or after one written at
    the end of an epoch (every 3: the study's case, 100-step epochs and checkpoints).

    The kill comes once the sitting has logged the step after its first checkpoint, not as soon
    as ``last.ckpt`` appears: Lightning writes a step's log row after ``on_train_batch_end``,
    where the checkpoint is saved, so a kill in the milliseconds between loses that one row,
    which no later sitting replays (a kill timed by the checkpoint's appearance fell there in
    one ``make test-full`` of 2026-12-21: ``train/epe/first`` was the mean of steps 0-2, 29.5
    against 25.8). Training resumes exactly either way (``LastCheckpoint``).

    By epochs (``max_steps=-1``, what the experiments run), Lightning gives the loader's state
    back only inside an epoch: before the data module kept it too, the epoch after a resume at
    an epoch's end repeated the first epoch's order (and a kill during the validation that
    followed the checkpoint skipped that validation on resume)."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    extra = BY_EPOCHS if by_epochs else ()
    _run(_command(whole, data_dir, *extra, every=every))

    env = dict(os.environ, OMP_NUM_THREADS="1")
    victim = subprocess.Popen(
        _command(killed, data_dir, *extra, every=every),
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
    _run(_command(killed, data_dir, *extra, "ckpt_path=last", every=every))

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
    if by_epochs:  # every epoch's validation ran once, with the same result
        val_a = _validations([whole / "csv" / "metrics.csv"])
        val_b = _validations(sitting_logs(killed))
        assert sorted(val_a) == sorted(val_b) == [2, 5, 8, 11]
        assert val_b == pytest.approx(val_a, rel=1e-5)
        assert a["lr"] == pytest.approx(0.25 * 0.001)  # two epoch steps past the milestones


def test_final_last_checkpoint_is_written_after_the_final_validation(tmp_path, data_dir):
    """Every 3 steps in epochs of 3: the final step is due for a save. The save waits for the
    epoch's validation, and training's end saves again, so the final ``last.ckpt`` names the
    best checkpoint that is on disk (it named the one ``save_top_k=1`` had deleted, and a run
    resumed from it with ``test_weights=best`` then failed)."""
    run_dir = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "icg_lightning.train",
        *TINY_SYNTHETIC,
        "icg=none",
        "trainer.max_epochs=2",
        "trainer.limit_val_batches=1",
        "callbacks.last_checkpoint.every_n_train_steps=3",
        "module.image_log_every_n_steps=0",
        "logger=csv",
        f"paths.data_dir={data_dir}",
        f"hydra.run.dir={run_dir}",
    ]
    _run([*command, "test=false"])
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 6
    (best,) = [v for k, v in ckpt["callbacks"].items() if k.startswith("ModelCheckpoint")]
    assert Path(best["best_model_path"]).name == "epoch_001.ckpt"
    assert Path(best["best_model_path"]).is_file()
    # a finished run resumed (e.g. killed in its final test) tests its best checkpoint
    _run([*command, "ckpt_path=last", "test_weights=best", "test_benchmarks=[]"])
    assert json.loads((run_dir / "results.json").read_text())["synthetic"]["test/epe"] > 0
    # the first sitting's CSV log is kept: Lightning's logger overwrote it in a resumed run
    first = list(csv.DictReader((run_dir / "csv" / "metrics.sitting0.csv").open()))
    assert [r["step"] for r in first if r.get("val/epe")] == ["2", "5"]  # its two validations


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


@pytest.mark.slow
def test_two_process_run_resumed_at_an_epoch_end_trains_as_if_uninterrupted(tmp_path, data_dir):
    """DDP on 2 gloo processes with loader workers and random crops: a run of one epoch,
    resumed for a second, ends with the weights of a run of two epochs. Before 2026-12-22
    every rank resumed rank 0's loader state and drew the first epoch's order again."""
    common = [
        *TINY_SYNTHETIC,
        "data.prepare.num_train=12",
        "data.num_workers=2",
        "data.train_dataset.transform.height=48",
        "data.train_dataset.transform.width=96",
        "model=tiny_example",
        "icg=none",
        "teacher=none",
        "seed=3",
        "optim.scheduler=null",  # the same learning rates in a run of one or of two epochs
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "trainer.precision=32-true",
        "trainer.sync_batchnorm=false",
        "trainer.max_steps=-1",
        "trainer.limit_val_batches=0",
        "test=false",
        "logger=csv",
        f"paths.data_dir={data_dir}",
    ]
    command = [sys.executable, "-m", "icg_lightning.train", *common]
    _run([*command, "trainer.max_epochs=1", f"hydra.run.dir={tmp_path / 'first'}"])
    first = tmp_path / "first" / "checkpoints" / "last.ckpt"
    _run(
        [*command, "trainer.max_epochs=2", f"ckpt_path={first}", f"hydra.run.dir={tmp_path / 'b'}"]
    )
    _run([*command, "trainer.max_epochs=2", f"hydra.run.dir={tmp_path / 'whole'}"])
    resumed, whole = _final_state(tmp_path / "b"), _final_state(tmp_path / "whole")
    assert resumed["step"] == whole["step"] == 6  # 12 pairs, 2 ranks of batch 2: 3 steps an epoch
    assert resumed["weights"].keys() == whole["weights"].keys()
    for name, value in whole["weights"].items():
        assert torch.equal(resumed["weights"][name], value), name


class _LinearModule(pl.LightningModule):
    """One linear layer on random pairs, batch 1: records its validations in ``events`` (not the
    sanity check's) and logs ``val/epe`` from ``scores`` by global step (9 elsewhere)."""

    def __init__(self, events: list | None = None, scores: dict | None = None, pairs: int = 8):
        super().__init__()
        self.layer, self.events, self.scores, self.pairs = (
            torch.nn.Linear(2, 1),
            events,
            scores,
            pairs,
        )

    def training_step(self, batch, index):
        return self.layer(batch).pow(2).mean()

    def validation_step(self, batch, index):
        if self.events is not None and not self.trainer.sanity_checking:
            self.events.append(("val", self.global_step))
        if self.scores is not None:
            self.log("val/epe", self.scores.get(self.global_step, 9.0))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), 0.1)

    def train_dataloader(self):
        return torch.utils.data.DataLoader(torch.randn(self.pairs, 2), batch_size=1)

    def val_dataloader(self):
        return torch.utils.data.DataLoader(torch.randn(1, 2), batch_size=1)


def test_a_save_due_before_a_mid_epoch_validation_waits_for_it(tmp_path):
    """With ``trainer.val_check_interval``, a save at the step a validation follows held the
    state before that validation, and a run resumed from it never ran it."""
    import shutil

    class Recording(LastCheckpoint):
        def save(self, trainer, force=False):
            super().save(trainer, force)
            trainer.lightning_module.events.append(("save", trainer.global_step))
            if trainer.global_step == 3 and not force:
                shutil.copy(self.path, self.dirpath / "at3.ckpt")

    def trainer(callback):
        return pl.Trainer(
            max_epochs=1, val_check_interval=3, callbacks=[callback], logger=False,
            enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
            accelerator="cpu", num_sanity_val_steps=0,
        )  # fmt: skip

    events: list = []
    trainer(Recording(tmp_path, 3)).fit(_LinearModule(events))
    assert events[:4] == [("val", 3), ("save", 3), ("val", 6), ("save", 6)]
    resumed: list = []
    trainer(LastCheckpoint(tmp_path / "r", 3)).fit(
        _LinearModule(resumed), ckpt_path=tmp_path / "at3.ckpt"
    )
    assert resumed == [("val", 6)]  # the step-3 validation is not run twice, step 6's is run


def test_a_save_after_a_mid_epoch_validation_records_that_validation_s_best(tmp_path):
    """Lightning runs ModelCheckpoint after every plain callback: a last.ckpt saved at the
    validation's end before it named the previous best, a file ModelCheckpoint then deleted."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    best = ModelCheckpoint(
        dirpath=tmp_path, filename="step{step}", monitor="val/epe", save_top_k=1,
        save_on_train_epoch_end=False, auto_insert_metric_name=False,
    )  # fmt: skip
    last = LastCheckpoint(tmp_path, every_n_train_steps=6)
    trainer = pl.Trainer(
        max_steps=7, val_check_interval=3, callbacks=[last, best], logger=False,
        enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
        num_sanity_val_steps=0,
    )  # fmt: skip
    kept = []

    original = last.save

    def save_and_keep(trainer, force=False):
        original(trainer, force)
        if trainer.global_step == 6 and not force:
            kept.append(torch.load(last.path, weights_only=False)["callbacks"])

    last.save = save_and_keep
    trainer.fit(_LinearModule(scores={3: 5.0, 6: 4.0}, pairs=12))
    (saved,) = kept
    state = next(v for k, v in saved.items() if k.startswith("ModelCheckpoint"))
    assert Path(state["best_model_path"]).name == "step6.ckpt" and state["best_model_score"] == 4.0
    assert trainer.callbacks[-1] is last and trainer.checkpoint_callback is best
