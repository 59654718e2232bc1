"""User errors end an entry point with one line naming the file or option, and exit status 1;
the entry points show every warning but the libraries' notices to each other."""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from hydra.errors import InstantiationException

from helpers import compose_config
from icg_lightning.checkpoints import CheckpointError, load_checkpoint
from icg_lightning.data.io import StereoFileError
from icg_lightning.utils import (
    LIBRARY_NOTICES,
    LIGHTNING_TIP_LOGGERS,
    entry_point,
    library_notices_hidden,
    one_line,
    run_benchmarks,
    user_error,
)

REPO = Path(__file__).resolve().parents[1]


def _run(module: str, *overrides: str, full_error: bool = False) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    if full_error:
        env["HYDRA_FULL_ERROR"] = "1"
    command = [sys.executable, "-m", f"icg_lightning.{module}", *overrides]
    return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)


def test_corrupt_checkpoint_is_one_line_naming_the_file(tmp_path):
    bad = tmp_path / "half.ckpt"
    bad.write_bytes(b"PK\x03\x04 not a whole checkpoint")
    done = _run("eval", f"ckpt_path={bad}", "data=motorcycle", f"hydra.run.dir={tmp_path / 'run'}")
    assert done.returncode == 1
    assert "Traceback" not in done.stdout + done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(bad) in errors[0] and "CheckpointError" in errors[0]
    assert str(bad) in (tmp_path / "run" / "eval.log").read_text()  # the run's log keeps it


def test_full_error_keeps_the_traceback(tmp_path):
    done = _run(
        "export",
        f"ckpt_path={tmp_path / 'missing.ckpt'}",
        f"hydra.run.dir={tmp_path / 'run'}",
        full_error=True,
    )
    assert done.returncode == 1 and "Traceback" in done.stderr and "CheckpointError" in done.stderr


def test_missing_dataset_root_one_line(tmp_path):
    done = _run(
        "train",
        "data=kitti15",
        f"data.root={tmp_path / 'nowhere'}",
        "debug=fdr",
        "icg=none",
        f"hydra.run.dir={tmp_path / 'run'}",
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("error: KITTI 2015 root does not exist")


def test_user_error_unwraps_hydra_and_ignores_context():
    inner = StereoFileError("truncated PFM: a.pfm")
    try:
        try:
            raise inner
        except StereoFileError as e:
            raise InstantiationException("Error in call to target 'X'") from e
    except InstantiationException as wrapped:
        assert user_error(wrapped) is inner
    try:
        try:
            raise ValueError("handled on the way")
        except ValueError:
            raise RuntimeError("a bug") from None
    except RuntimeError as bug:
        assert user_error(bug) is None  # only __cause__ counts, and a RuntimeError is not ours
    assert one_line(inner).startswith("truncated PFM: a.pfm [StereoFileError at test_errors.py:")
    assert one_line(ValueError("bad\n  option")) == "bad option [ValueError]"  # never raised


def test_entry_point_exit_status_and_passthrough(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)

    @entry_point
    def bad_checkpoint():
        load_checkpoint(tmp_path / "nope.ckpt")

    with pytest.raises(SystemExit) as exit_info:
        bad_checkpoint()
    assert exit_info.value.code == 1
    line = capsys.readouterr().err.strip()
    assert line.startswith("error: checkpoint not found:") and "nope.ckpt" in line
    assert "CheckpointError at checkpoints.py:" in line

    @entry_point
    def bug():
        raise RuntimeError("not a user error")

    with pytest.raises(RuntimeError):
        bug()
    assert issubclass(CheckpointError, ValueError)


def _notices(hidden: bool, tmp_path: Path) -> tuple[list[str], list[str]]:
    """The warnings and the Lightning log lines of building a StatefulDataLoader, Lightning's
    pytree flattening and a Trainer, with :func:`library_notices_hidden` or without."""
    from lightning.pytorch import Trainer
    from lightning.pytorch.loggers import CSVLogger
    from lightning.pytorch.utilities._pytree import _tree_flatten
    from torchdata.stateful_dataloader import StatefulDataLoader

    lines: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: lines.append(record.getMessage())
    lightning_log = logging.getLogger("lightning.pytorch")  # it does not propagate to the root
    lightning_log.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with library_notices_hidden() if hidden else contextlib.nullcontext():
                StatefulDataLoader([1, 2, 3])
                _tree_flatten(1.0)
                Trainer(logger=CSVLogger(tmp_path), enable_progress_bar=False, max_steps=1)
                # the same text from another module still shows
                warnings.warn_explicit("'set_vital' is deprecated", UserWarning, "m.py", 1, "m")
    finally:
        lightning_log.removeHandler(handler)
    return [f"{w.category.__name__}: {w.message}" for w in caught], lines


@pytest.mark.parametrize("hidden", [False, True])
def test_entry_points_hide_only_the_libraries_notices_and_tips(tmp_path, hidden):
    """Without the filters the notices and the tip appear (when a library stops raising one,
    this fails and its filter can go); with them only the look-alike from another module and
    Lightning's other lines are left."""
    shown, lines = _notices(hidden, tmp_path)
    mine = "UserWarning: 'set_vital' is deprecated"
    notices = [
        "UserWarning: 'set_vital' is deprecated, please do not call",
        "FutureWarning: `isinstance(treespec, LeafSpec)` is deprecated, use"
        " `isinstance(treespec, TreeSpec) and treespec.is_leaf()` instead.",
    ]
    assert shown == ([mine] if hidden else [*notices, mine])
    tips = [line for line in lines if line.startswith("💡 Tip:")]
    assert len(tips) == (0 if hidden else 1), lines
    assert "GPU available: False, used: False" in lines


def test_entry_point_restores_the_warning_filters_and_loggers():
    filters = list(warnings.filters)
    loggers = [logging.getLogger(name) for name in LIGHTNING_TIP_LOGGERS]
    log_filters = [list(g.filters) for g in loggers]
    during, during_logs = entry_point(
        lambda: (list(warnings.filters), [list(g.filters) for g in loggers])
    )()
    # installed while it runs: one warning filter per notice in front, one log filter per logger
    added = during[: len(during) - len(filters)]
    assert during[len(added) :] == filters
    assert [f[0] for f in added] == ["ignore"] * len(LIBRARY_NOTICES)
    assert [len(f) for f in during_logs] == [len(f) + 1 for f in log_filters]
    assert warnings.filters == filters
    assert [list(g.filters) for g in loggers] == log_filters


def test_eval_with_nothing_to_evaluate_says_what_to_give(tmp_path):
    cfg = compose_config("eval", ["ckpt_path=unused.ckpt", "~data"], tmp_path)
    with pytest.raises(ValueError, match=r"give data=NAME and/or test_benchmarks=\[NAME"):
        run_benchmarks(None, cfg, cfg.get("data"), {})
