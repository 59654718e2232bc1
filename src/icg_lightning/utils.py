"""Glue shared by the entry points: instantiation, benchmarks, result files, pictures."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import json
import logging
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf, open_dict

from icg_lightning.data.io import write_image, write_pfm
from icg_lightning.viz import disparity_panel

log = logging.getLogger(__name__)

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"

__all__ = [
    "CONF_DIR",
    "flush_denormals",
    "keep_freed_memory",
    "tune_cpu",
    "task_wrapper",
    "entry_point",
    "library_notices_hidden",
    "user_error",
    "one_line",
    "instantiate_list",
    "benchmark_config",
    "data_option_config",
    "data_option_name",
    "eval_trainer_kwargs",
    "evaluate_benchmark",
    "run_benchmarks",
    "write_results",
    "save_prediction_picture",
    "named_test_loaders",
]


def flush_denormals() -> bool:
    """Treat denormal floats as zero on the CPU (no effect on GPUs).

    Denormals (|x| < 1.2e-38) appear in the backward pass of these networks on the CPU and
    make x86 arithmetic 10-100x slower: one IGEV-Stereo training step at 2x128x256 took 20.6 s
    with them and 8.1 s without (with ICG: 73.8 s and 7.9 s). Flushing them changes no value
    that matters to training. Called by every entry point.

    Returns:
        Whether the CPU supports it.
    """
    return torch.set_flush_denormal(True)


# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep the memory a training step frees, for the next step to reuse.

    By default glibc serves each allocation above its mmap threshold (at most 32 MiB) with a
    fresh ``mmap`` and unmaps it on free, and gives the heap's free top back to the system.
    A CPU training step allocates its activations and gradients anew, so every step then
    touches fresh pages: a training step of the embedded default (gwcnet_cpu, 4x128x256)
    took about 135,000 minor page faults, an ICG step with the teacher 300,000. With ``mmap``
    off (``M_MMAP_MAX`` 0) and a trim threshold of 2 GiB, freed memory stays in the heap and
    a step takes none. Measured side by side on 2 cores (``experiments/results/bench.md``,
    2026-12-15): the ``icg=none`` step 1.12-1.25 s -> 0.99-1.01 s, the teacher 0.55 s ->
    0.37-0.40 s; the process's peak RSS 1.46-1.49 GB -> 1.60-1.63 GB, since its resident
    memory stays near the peak instead of shrinking between steps. Values are unchanged
    (torch aligns its buffers itself). GPU memory is not touched (CUDA caches its own).

    A no-op, returning False, where the C library is not glibc. Called by every entry point
    unless ``keep_freed_memory=false``.

    Returns:
        Whether both settings were applied.
    """
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt, Windows)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt's value is an int: 2 GiB - 1 is the largest trim threshold it takes
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def tune_cpu(cfg: DictConfig) -> None:
    """What every entry point sets first: :func:`flush_denormals` and :func:`keep_freed_memory`,
    each unless ``cfg`` turns it off (``flush_denormals=false``, ``keep_freed_memory=false``)."""
    if cfg.get("flush_denormals", True):
        flush_denormals()
    if cfg.get("keep_freed_memory", True):
        keep_freed_memory()


def task_wrapper(task: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Log a failing job's exception and re-raise it (Hydra's multirun reports it per job).

    A user error (:func:`user_error`) is left to :func:`entry_point`, which reports it in one
    line; anything else is logged with its traceback.
    """

    @functools.wraps(task)
    def wrapped(cfg: DictConfig) -> Any:
        try:
            return task(cfg)
        except Exception as error:
            if user_error(error) is None:  # a user error is reported by entry_point
                log.exception("task failed")
            raise

    return wrapped


def _user_error_types() -> tuple[type[BaseException], ...]:
    from icg_lightning.checkpoints import CheckpointError
    from icg_lightning.data.io import StereoFileError
    from icg_lightning.teachers.weights import TeacherWeightsError

    # ValueError / FileNotFoundError: what the project raises for a bad option or a missing
    # path (every such message names the option or the path).
    return (StereoFileError, TeacherWeightsError, CheckpointError, ValueError, FileNotFoundError)


def user_error(error: BaseException) -> BaseException | None:
    """The project's own error behind ``error`` (Hydra wraps constructor errors), or ``None``.

    Follows ``__cause__`` through ``hydra.errors.InstantiationException`` and the like (never
    ``__context__``: an error handled on the way is not the cause); an error of another type (a
    bug, an out-of-memory) is not a user error.
    """
    types = _user_error_types()
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, types) and not type(error).__module__.startswith("hydra"):
            return error
        error = error.__cause__  # explicit `raise ... from`, as Hydra's instantiate does
    return None


def one_line(error: BaseException) -> str:
    """``"<message> [<Type> at <file>:<line>]"``: the message and where it was raised."""
    where = ""
    tb = error.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    if tb is not None:
        where = f" at {Path(tb.tb_frame.f_code.co_filename).name}:{tb.tb_lineno}"
    message = " ".join(str(error).split())
    return f"{message} [{type(error).__name__}{where}]"


def _in_multirun() -> bool:
    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # not inside a Hydra job
        return False


# Deprecation notices the installed libraries raise against each other on every run, about calls
# inside them that no user can change: torchdata 0.11's StatefulDataLoader calls
# ``torch.set_vital``, which torch 2.13 deprecates, and Lightning 2.6 builds torch's deprecated
# ``LeafSpec``. (category, message regex, regex of the module the warning is attributed to):
# matched by their text and origin, so every other warning still shows.
LIBRARY_NOTICES: tuple[tuple[type[Warning], str, str], ...] = (
    (UserWarning, r"'set_vital' is deprecated", r"torchdata\."),
    (FutureWarning, r"`isinstance\(treespec, LeafSpec\)` is deprecated", r"lightning\.pytorch\."),
)
# Lightning's advertisements ("💡 Tip: ... try installing litlogger", a cloud service) come
# through these loggers on every Trainer; the rest of what they log still shows.
LIGHTNING_TIP_LOGGERS = (
    "lightning.pytorch.utilities.rank_zero",
    "lightning.fabric.utilities.rank_zero",
)


def _not_a_tip(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("💡 Tip:")


@contextlib.contextmanager
def library_notices_hidden() -> Iterator[None]:
    """While inside: the warnings of :data:`LIBRARY_NOTICES` and Lightning's tips are not shown.

    The warning filters and the loggers are as before on leaving."""
    loggers = [logging.getLogger(name) for name in LIGHTNING_TIP_LOGGERS]
    with warnings.catch_warnings():
        for category, message, module in LIBRARY_NOTICES:
            warnings.filterwarnings("ignore", message=message, category=category, module=module)
        for logger in loggers:
            logger.addFilter(_not_a_tip)
        try:
            yield
        finally:
            for logger in loggers:
                logger.removeFilter(_not_a_tip)


def entry_point(main: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap an entry point's ``main``: a user error ends it with one line and exit status 1.

    Goes between ``@hydra.main`` and the function (Hydra's own handler would print a
    traceback first).

    The line goes to stderr as ``error: <message> [<Type> at <file>:<line>]``; nothing else is
    printed (no traceback from the task, none from Hydra). ``HYDRA_FULL_ERROR=1`` re-raises
    instead, with the whole traceback. Other exceptions (bugs) propagate as before.

    While ``main`` runs, the libraries' notices to each other (:data:`LIBRARY_NOTICES`) and
    Lightning's tips are not shown (:func:`library_notices_hidden`).
    """

    @functools.wraps(main)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            with library_notices_hidden():
                return main(*args, **kwargs)
        except Exception as error:
            cause = user_error(error)
            if cause is None or os.environ.get("HYDRA_FULL_ERROR") == "1" or _in_multirun():
                raise  # a sweep records the failed job and goes on
            message = f"error: {one_line(cause)}"
            print(message, file=sys.stderr)  # noqa: T201 - the CLI's message
            # the run's log file keeps it too (the console has it already)
            record = log.makeRecord(log.name, logging.ERROR, __file__, 0, message, None, None)
            for handler in logging.getLogger().handlers:
                if isinstance(handler, logging.FileHandler):
                    handler.handle(record)
            sys.exit(1)

    return wrapped


def instantiate_list(cfg: DictConfig | None) -> list[Any]:
    """Instantiate every ``_target_`` entry of a dict config (callbacks, loggers)."""
    if not cfg:
        return []
    return [hydra.utils.instantiate(c) for c in cfg.values() if c is not None and "_target_" in c]


def data_options() -> list[str]:
    """The names of the data options, ``conf/data/<name>.yaml``, sorted."""
    return sorted(p.stem for p in (CONF_DIR / "data").glob("*.yaml"))


def data_option_config(name: str) -> dict[str, Any]:
    """The data option ``conf/data/<name>.yaml`` as Hydra composes it, unresolved.

    Composed, not read with ``OmegaConf.load``: a data option may be a diff over another one
    (``sceneflow_igev``: ``defaults: [sceneflow]`` plus its augmentor from ``data/transform``),
    and only Hydra applies a defaults list. Its interpolations (``${paths.data_dir}``) are left
    for the caller's config to resolve.
    """
    path = CONF_DIR / "data" / f"{name}.yaml"
    if not path.is_file():
        raise ValueError(f"unknown data option {name!r}: no {path}; options: {data_options()}")
    overrides = [f"data={name}", "teacher=none", "icg=none"]  # build nothing else worth a look
    if GlobalHydra.instance().is_initialized():  # inside a Hydra app: its own config search path
        composed = compose(config_name="train", overrides=overrides)
    else:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            composed = compose(config_name="train", overrides=overrides)
    return OmegaConf.to_container(composed.data, resolve=False)


def benchmark_names(cfg: DictConfig) -> list[str]:
    """``cfg.test_benchmarks`` as a list of data options, each checked to exist.

    ``test_benchmarks=motorcycle`` (no brackets) arrives as a string: one name, not its letters.
    ``train`` calls this before it trains, so a misspelt name stops the run at once, not after
    hours of training with no figure written.

    Raises:
        ValueError: a name with no ``conf/data/<name>.yaml``, listing the options.
    """
    names = cfg.get("test_benchmarks") or []
    names = [names] if isinstance(names, str) else [str(name) for name in names]
    options = data_options()
    unknown = [name for name in names if name not in options]
    if unknown:
        raise ValueError(
            f"test_benchmarks: unknown data option(s) {unknown}: no conf/data/<name>.yaml; "
            f"options: {options}"
        )
    return names


def benchmark_config(cfg: DictConfig, name: str) -> DictConfig:
    """The data option ``name`` (:func:`data_option_config`), resolved against ``cfg`` (paths).

    Used to evaluate several benchmarks in one run without recomposing the whole config.
    """
    data = data_option_config(name)
    merged = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    with open_dict(merged):
        merged.data = data
    # Resolve the data node in the context of the full config (${paths.data_dir} ...).
    return OmegaConf.create(OmegaConf.to_container(merged.data, resolve=True))


def evaluate_benchmark(
    module: pl.LightningModule,
    data: DictConfig | pl.LightningDataModule,
    trainer_kwargs: dict[str, Any],
) -> tuple[dict[str, float], pl.LightningDataModule]:
    """Run ``trainer.test`` of ``module`` on a data module (or its config); the ``test*/`` metrics.

    ``trainer_kwargs`` may ask for several processes (``strategy="ddp"``, ``"ddp_spawn"``): the
    metrics are gathered over all of them, each sample counted once, and every process (the
    launching one under ``ddp_spawn``) gets the same figures.
    """
    datamodule = data if isinstance(data, pl.LightningDataModule) else hydra.utils.instantiate(data)
    trainer = pl.Trainer(logger=False, enable_checkpointing=False, **trainer_kwargs)
    with warnings.catch_warnings():
        # Lightning advises one device because its sampler repeats samples to pad the ranks:
        # the metrics count those once, so the advice does not apply here.
        warnings.filterwarnings("ignore", message="Using `DistributedSampler` with the dataloaders")
        results = trainer.test(module, datamodule=datamodule, verbose=False)
    # Lightning's teardown leaves the module on the CPU after a GPU test: back to the test's
    # device, so that the pictures drawn next (and the next benchmark's setup) run there.
    # Checked on the CPU with a stub Trainer only (tests/test_distributed_eval.py).
    module.to(trainer.strategy.root_device)
    merged: dict[str, float] = {}
    for r in results:
        merged.update({k: float(v) for k, v in r.items()})
    return merged, datamodule


def run_benchmarks(
    module: pl.LightningModule,
    cfg: DictConfig,
    first: DictConfig | pl.LightningDataModule | None,
    trainer_kwargs: dict[str, Any],
) -> tuple[dict[str, dict[str, float]], dict[str, pl.LightningDataModule]]:
    """Test ``module`` on the run's data and on each of ``cfg.test_benchmarks``.

    The one benchmark loop of ``train`` and ``eval``: names -> data config -> ``trainer.test``.
    Writing the results is left to the caller (under DDP only rank 0 writes).

    Args:
        module: the LightningModule whose ``test_step`` runs.
        cfg: the run's config; ``test_benchmarks`` lists data options (``conf/data/<name>``).
        first: the run's own data (``train`` passes the data module it trained on, ``eval`` its
            ``data`` config), tested first under the chosen ``data=`` option's name; ``None``
            tests only ``test_benchmarks``.
        trainer_kwargs: see :func:`eval_trainer_kwargs`.

    Returns:
        ``({name: metrics}, {name: datamodule})``, in test order.
    """
    plan: list[tuple[str, DictConfig | pl.LightningDataModule]] = []
    if first is not None:
        plan.append((data_option_name(), first))
    plan += [(name, benchmark_config(cfg, name)) for name in benchmark_names(cfg)]
    if not plan:
        raise ValueError("nothing to evaluate: give data=NAME and/or test_benchmarks=[NAME,...]")
    results: dict[str, dict[str, float]] = {}
    datamodules: dict[str, pl.LightningDataModule] = {}
    for name, data in plan:
        results[name], datamodules[name] = evaluate_benchmark(module, data, trainer_kwargs)
    return results, datamodules


def data_option_name() -> str:
    """The chosen ``data=`` option (e.g. ``synthetic``), or ``data`` outside a Hydra run."""
    try:
        return HydraConfig.get().runtime.choices.get("data") or "data"
    except ValueError:
        return "data"


def eval_trainer_kwargs(
    cfg: DictConfig, distributed: bool = False, device: torch.device | None = None
) -> dict[str, Any]:
    """Trainer arguments for testing: the run's hardware and limits.

    Args:
        cfg: the run's config (``cfg.trainer``, ``cfg.paths.output_dir``).
        distributed: keep the run's ``devices``, ``num_nodes``, ``strategy`` and
            ``use_distributed_sampler`` (``eval trainer=ddp``). The figures are those of one
            process: :class:`~icg_lightning.metrics.DisparityMetrics` counts the samples the
            distributed sampler repeats once. ``False``: one device, what ``train``'s final
            test uses (every process tests; rank 0 writes the result files and pictures).
        device: with ``distributed=False``, the device this process trained on
            (``trainer.strategy.root_device``). A CUDA device with an index is tested on that
            GPU (``devices=[index]``): ``devices=1`` would put every DDP rank's test on GPU 0.
            ``None`` or a CPU device: ``devices=1``.

    Returns:
        Keyword arguments for ``lightning.pytorch.Trainer``.
    """
    keys = ["accelerator", "precision", "limit_test_batches", "fast_dev_run"]
    if distributed:
        keys += ["devices", "num_nodes", "strategy", "use_distributed_sampler"]
    kwargs = {k: cfg.trainer[k] for k in keys if k in cfg.trainer}
    if not distributed:
        on_gpu = device is not None and device.type == "cuda" and device.index is not None
        kwargs["devices"] = [device.index] if on_gpu else 1
    kwargs["default_root_dir"] = cfg.paths.output_dir
    return kwargs


def write_results(results: dict[str, dict[str, float]], out_dir: str | Path) -> Path:
    """Write ``{benchmark: {metric: value}}`` as ``results.json`` and ``results.md``.

    ``results.json`` is strict JSON: a NaN (nothing evaluable) or infinite (a prediction that
    is not finite) value is written as ``null``, which Python's ``json`` would otherwise write
    as a bare ``NaN`` / ``Infinity`` that other readers (jq, JavaScript) refuse.
    ``results.md`` prints them as they are.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    strict = {
        bench: {
            k: v if not isinstance(v, float) or math.isfinite(v) else None for k, v in r.items()
        }
        for bench, r in results.items()
    }
    text = json.dumps(strict, indent=2, sort_keys=True, allow_nan=False)
    (out_dir / "results.json").write_text(text)
    columns = sorted({k for r in results.values() for k in r})
    lines = ["| benchmark | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for bench, r in results.items():
        cells = [f"{r[c]:.3f}" if c in r else "" for c in columns]
        lines.append(f"| {bench} | " + " | ".join(cells) + " |")
    table = "\n".join(lines) + "\n"
    (out_dir / "results.md").write_text(table)
    log.info("results:\n%s", table)
    return out_dir / "results.json"


def named_test_loaders(datamodule: pl.LightningDataModule) -> list[tuple[str | None, Any]]:
    """``[(name, loader)]`` of ``datamodule``'s test split: one ``(None, loader)`` for a single
    test set, one per entry (``test_names``) for a mapping of them (``kitti_mix``: KITTI 2012
    and 2015), whose ``test_dataloader()`` is a list."""
    loaders = datamodule.test_dataloader()
    if not isinstance(loaders, (list, tuple)):
        return [(None, loaders)]
    names = list(getattr(datamodule, "test_names", None) or range(len(loaders)))
    return [(str(name), loader) for name, loader in zip(names, loaders)]


def save_prediction_picture(
    module: pl.LightningModule, datamodule: pl.LightningDataModule, out_path: str | Path
) -> list[Path]:
    """Predict the first test sample and save ``left | GT | prediction | error`` as PNG.

    The raw prediction is written beside it as PFM (top row first). With several test sets,
    one picture each, named ``<stem>_<set>.png``.
    """
    out_path = Path(out_path)
    module.eval()
    device = module.device
    written = []
    for name, loader in named_test_loaders(datamodule):
        batch = next(iter(loader))
        with torch.no_grad():
            pred = module.predict_disparity(batch["left"].to(device), batch["right"].to(device))
        pred = pred[0, 0].cpu()
        picture = disparity_panel(batch["left"][0], pred, batch["disp"][0, 0], batch["valid"][0, 0])
        path = out_path if name is None else out_path.with_name(f"{out_path.stem}_{name}.png")
        write_image(path, picture)
        write_pfm(path.with_suffix(".pfm"), pred.numpy().astype(np.float32))
        log.info("disparity picture: %s", path)
        written.append(path)
    return written
