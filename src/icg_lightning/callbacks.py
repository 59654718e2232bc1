"""Callbacks: the resumable ``last.ckpt`` and finding it again.

Two checkpoints serve two purposes and are kept apart (``conf/callbacks/default.yaml``):

* the best one by ``val/epe``, written by Lightning's ``ModelCheckpoint`` only after a validation,
  so an unvalidated state can never become "best";
* ``last.ckpt`` (:class:`LastCheckpoint`), written every ``every_n_train_steps`` steps (at an
  epoch's last step: after the epoch's validation) and at the end of training whatever the
  metric does: a killed run loses at most N steps and a validation, and the final weights of a
  run are always on disk.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

log = logging.getLogger(__name__)

__all__ = ["LastCheckpoint", "find_last_checkpoint"]

LAST_NAME = "last.ckpt"


class LastCheckpoint(Callback):
    """Write ``<dirpath>/last.ckpt`` every N training steps and when training ends.

    The file is written beside itself and renamed into place, so a run killed while saving
    leaves the previous ``last.ckpt`` whole. It holds everything ``trainer.fit(ckpt_path=...)``
    needs to continue at the same global step: weights, optimizer, scheduler, the loops'
    progress and the training loader's state (``StatefulDataLoader``).

    A save due at an epoch's last step waits for ``on_train_epoch_end``, after the epoch's
    validation: saved at that step, the file held the state before the validation (the
    Lightning version here then skipped that validation on resume, and the file of a run
    whose last step is such a step named a best checkpoint ``save_top_k`` had deleted). The
    loader's state saved there is the data module's to give back (``StereoDataModule
    .state_dict``). A save due at a step after which a mid-epoch validation runs
    (``trainer.val_check_interval``) waits for that validation's end likewise. Training's end
    always saves, so the final file is the final state.

    Other saves happen in ``on_train_batch_end``, where Lightning's own ``ModelCheckpoint``
    saves too, and Lightning hands the step's metrics to the loggers only after that hook: a run killed in
    the milliseconds between keeps a checkpoint of a step it never logged, and the resumed
    sitting starts after that step, so the rows the logger still held are lost (that step's
    alone when the CSV logger writes every step; with its default of every 100 steps, the last
    100 steps'). The training itself resumes exactly; ``tests/test_resume.py`` times its kill
    outside that window.

    Args:
        dirpath: the folder (the run's ``checkpoints/``).
        every_n_train_steps: save when the global step is a multiple of it (0: only at the end).
    """

    def __init__(self, dirpath: str | Path, every_n_train_steps: int = 100) -> None:
        if every_n_train_steps < 0:
            raise ValueError(f"every_n_train_steps must be >= 0, got {every_n_train_steps}")
        self.dirpath = Path(dirpath)
        self.every_n_train_steps = int(every_n_train_steps)
        self._saved_step: int | None = None
        self._due_at_epoch_end = False
        self._due_after_validation = False

    @property
    def path(self) -> Path:
        return self.dirpath / LAST_NAME

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        # Last among the callbacks: Lightning runs its ModelCheckpoint after every plain
        # callback, so a save at a validation's end taken before it held the best checkpoint of
        # the validation before (a file ModelCheckpoint then deleted), and a resume tracked it.
        if trainer.callbacks and trainer.callbacks[-1] is not self and self in trainer.callbacks:
            trainer.callbacks.remove(self)
            trainer.callbacks.append(self)

    def save(self, trainer: pl.Trainer, force: bool = False) -> None:
        # fast_dev_run is a smoke test: Lightning suppresses checkpointing there, and a
        # last.ckpt left behind would be a real resume point for ckpt_path=last
        if trainer.fast_dev_run:
            return
        if self._saved_step == trainer.global_step and not force:
            return
        tmp = self.dirpath / f".{LAST_NAME}.tmp"
        # every rank takes part, rank 0 writes; the whole state (optimizer, loops, callbacks):
        # resuming needs it (said explicitly, Lightning logs a line on every save otherwise)
        trainer.save_checkpoint(tmp, weights_only=False)
        if trainer.is_global_zero:
            os.replace(tmp, self.path)
        self._saved_step = trainer.global_step

    def on_train_batch_end(self, trainer: pl.Trainer, *args) -> None:
        every = self.every_n_train_steps
        if every and trainer.global_step % every == 0:
            if trainer.fit_loop.epoch_loop.batch_progress.is_last_batch:
                self._due_at_epoch_end = True
            elif _validation_follows(trainer):
                # a mid-epoch validation (trainer.val_check_interval) runs after this hook:
                # saved now, the file would hold the state before it, and a resume skip it
                self._due_after_validation = True
            else:
                self.save(trainer)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._due_after_validation and not trainer.sanity_checking:
            self._due_after_validation = False
            self.save(trainer)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._due_at_epoch_end or self._due_after_validation:
            self._due_at_epoch_end = self._due_after_validation = False
            self.save(trainer)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.save(trainer, force=True)


def _validation_follows(trainer: pl.Trainer) -> bool:
    """Whether Lightning validates right after this training batch (inside the epoch).

    Asks the epoch loop's own rule (a private method of Lightning 2.x); where it is missing or
    fails, answers False, and the save happens at once, as before.
    """
    loop = trainer.fit_loop.epoch_loop
    if getattr(loop, "_skip_next_val", False):
        return False
    try:
        return bool(loop._should_check_val_fx(trainer.fit_loop._data_fetcher))
    except Exception:  # noqa: BLE001 - another Lightning: keep the plain behaviour
        return False


def find_last_checkpoint(run_dir: str | Path) -> Path:
    """The newest ``last.ckpt`` under ``run_dir`` (``ckpt_path=last``).

    Raises:
        FileNotFoundError: naming the folder searched and how to point at the killed run.
    """
    run_dir = Path(run_dir)
    found = sorted(run_dir.rglob(LAST_NAME), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(
            f"ckpt_path=last: no {LAST_NAME} under {run_dir}; resume a run by giving its folder, "
            f"e.g. hydra.run.dir=logs/train/runs/<date>_<time> ckpt_path=last"
        )
    log.info("resuming from %s", found[-1])
    return found[-1]
