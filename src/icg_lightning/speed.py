"""The bench: speed and memory of the networks, of a training step with and without ICG, and of
the teacher.

``python -m icg_lightning.bench`` (``make bench``) runs this module's ``main``; the module keeps
the name ``speed`` (``python -m icg_lightning.speed`` is the same command).

    python -m icg_lightning.speed                                  # gwcnet_cpu and igev_cpu
    python -m icg_lightning.speed models=[gwcnet_g,igev_stereo] sizes=[[256,512]]
    python -m icg_lightning.speed device=cuda precision=bf16-mixed fast.channels_last=true

For each model of ``models`` (options of ``conf/model/``):

* the forward pass (eval mode, no grad, batch ``forward_batch``) at each of ``sizes``;
* one training step (forward, losses, backward, optimizer step) on ``train_batch`` x
  ``train_size`` with ``icg=none`` (no teacher) and with the configured ``icg`` + ``teacher``,
  their ratio, and the time the teacher takes inside the ICG step.

Each timing is ``warmup`` untimed calls then ``repeats`` timed ones: median, min, max and the
quartiles are kept, with the first call's time (compilation with ``fast.compile``). Peak memory
is measured around the same calls (:class:`PeakMemory`). The fast paths are those of training
(:func:`icg_lightning.train.apply_fast_paths`) plus ``precision`` (Lightning's spelling).

Everything goes into one record: ``speed.json`` in the run folder, and a Markdown block
appended to ``results_md`` (``experiments/results/bench.md``) naming the machine. Inputs are
random images with a random disparity map: timings do not depend on content, except the
teacher's (it finds ``max_keypoints`` points on random texture, a worst case).
"""

from __future__ import annotations

import ctypes
import datetime
import logging
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext, suppress
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf
from torch import nn

from icg_lightning import provenance
from icg_lightning.data.geometry import geometry_of
from icg_lightning.module import StereoLitModule
from icg_lightning.provenance import git_revision
from icg_lightning.teacher_cache import entry_from_output, sample_teacher_output
from icg_lightning.train import apply_fast_paths
from icg_lightning.utils import (
    CONF_DIR,
    data_option_config,
    entry_point,
    tune_cpu,
)

log = logging.getLogger(__name__)

__all__ = [
    "HEAD_PARTS",
    "PartTimes",
    "PeakMemory",
    "machine_info",
    "heads_cost",
    "markdown_block",
    "model_config_path",
    "run_speed",
    "teacher_summary",
    "timing_stats",
    "write_record",
]

PRECISIONS = ("32-true", "bf16-mixed")


# ---------------------------------------------------------------------------------- measuring
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timing_stats(times: list[float], first: float) -> dict[str, Any]:
    """Median, spread and raw values (seconds) of ``times``; ``first`` is the first call's time."""
    ordered = sorted(times)
    if len(ordered) > 1:
        q1, _, q3 = statistics.quantiles(ordered, n=4, method="inclusive")
    else:
        q1 = q3 = ordered[0]
    return {
        "median_s": statistics.median(ordered),
        "min_s": ordered[0],
        "max_s": ordered[-1],
        "q1_s": q1,
        "q3_s": q3,
        "first_s": first,
        "repeats": len(ordered),
        "times_s": times,
    }


def paired_ratio(arm: dict[str, Any], baseline: dict[str, Any]) -> dict[str, float]:
    """The ratio of two arms timed in turn, round by round: median and quartiles of
    ``arm["times_s"][i] / baseline["times_s"][i]``.

    Steps of one round ran within seconds of each other, so a change of the machine's speed
    between rounds cancels in each round's ratio; the ratio of the two medians
    (``icg_over_none``) only cancels it on average. On the 2-core CPU the medians' ratio of the
    cached arm moved between 1.18 and 1.28 over seven runs of one command.
    """
    ratios = [a / b for a, b in zip(arm["times_s"], baseline["times_s"], strict=True)]
    stats = timing_stats(ratios, ratios[0])
    return {"median": stats["median_s"], "q1": stats["q1_s"], "q3": stats["q3_s"]}


def _time(fn: Callable[[], object], warmup: int, repeats: int, device: torch.device) -> dict:
    """``warmup`` untimed calls, then ``repeats`` timed calls of ``fn`` (at least one)."""
    times = []
    first = None
    for i in range(warmup + max(repeats, 1)):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        elapsed = time.perf_counter() - start
        first = elapsed if first is None else first
        if i >= warmup:
            times.append(elapsed)
    return timing_stats(times, first)


def _proc_status_kib(field: str) -> int | None:
    """``VmRSS`` / ``VmHWM`` of this process in KiB, from ``/proc/self/status`` (Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


class PeakMemory:
    """Peak memory of the code run inside ``with PeakMemory(device) as peak:``.

    On CUDA: ``torch.cuda.max_memory_allocated`` after ``reset_peak_memory_stats``, minus what
    was allocated on entry (``delta_mb``); ``peak_mb`` is the absolute peak. Tensors only, not
    the caching allocator's reserve.

    On the CPU (Linux): the process's resident set. On entry, freed heap memory is returned to
    the system (glibc ``malloc_trim``), then the kernel's high-water mark is reset to the
    current resident size (``echo 5 > /proc/self/clear_refs``); on exit ``VmHWM`` is the peak
    resident size inside the block: a fresh peak, not the process's lifetime one.
    ``delta_mb = peak - resident size on entry``, what the block needed on top of what was
    already resident (weights, inputs, the Python runtime). ``method`` says which was used;
    without ``clear_refs`` it falls back to the lifetime ``VmHWM`` (``delta_mb`` then only
    counts growth beyond the earlier peak: a lower bound).
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.peak_mb = self.delta_mb = float("nan")
        self.method = ""

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._start = torch.cuda.memory_allocated(self.device)
            self.method = "torch.cuda.max_memory_allocated - memory_allocated on entry"
            return self
        # glibc only; elsewhere the freed memory simply stays resident
        with suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self.method = "VmHWM after clear_refs reset - VmRSS on entry (after malloc_trim)"
        except OSError:
            self.method = "lifetime VmHWM - VmRSS on entry (lower bound: no clear_refs)"
        self._start = (_proc_status_kib("VmRSS") or 0) * 1024
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        else:
            peak = (_proc_status_kib("VmHWM") or 0) * 1024
        self.peak_mb = peak / 2**20
        self.delta_mb = max(peak - self._start, 0) / 2**20

    def record(self) -> dict[str, float]:
        return {"peak_mb": self.peak_mb, "peak_delta_mb": self.delta_mb}


def _precision_context(precision: str, device: torch.device) -> AbstractContextManager:
    """What Lightning's ``trainer.precision`` wraps the forward in: autocast for bf16-mixed,
    with autocast's weight cache off as Lightning's ``MixedPrecision`` has it (with the cache, a
    weight used many times, IGEV's GRU over 22 iterations, is cast once instead of each time)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "bf16-mixed":
        return torch.autocast(device.type, dtype=torch.bfloat16, cache_enabled=False)
    return nullcontext()


def _random_batch(b: int, h: int, w: int, max_disp: int, device: torch.device) -> dict:
    gen = torch.Generator().manual_seed(0)
    batch = {
        "left": torch.rand(b, 3, h, w, generator=gen),
        "right": torch.rand(b, 3, h, w, generator=gen),
        "disp": torch.rand(b, 1, h, w, generator=gen) * (max_disp - 1) + 0.5,
    }
    batch["valid"] = torch.ones_like(batch["disp"], dtype=torch.bool)
    return {k: v.to(device) for k, v in batch.items()}


# ---------------------------------------------------------------------------------- stages
def _forward(net: nn.Module, cfg: DictConfig, device: torch.device) -> dict[str, dict]:
    """Forward time and peak memory at each of ``cfg.sizes`` (eval mode, no grad)."""
    net.eval()
    results = {}
    for h, w in cfg.sizes:
        batch = _random_batch(cfg.forward_batch, h, w, net.max_disp, device)
        precision = _precision_context(cfg.precision, device)
        with torch.no_grad(), PeakMemory(device) as memory, precision:
            timing = _time(
                lambda b=batch: net(b["left"], b["right"]), cfg.warmup, cfg.repeats, device
            )
        results[f"{h}x{w}"] = {**timing, **memory.record(), "memory_method": memory.method}
        log.info("forward %dx%dx%d: %.3f s", cfg.forward_batch, h, w, timing["median_s"])
    return results


class PartTimes:
    """Seconds spent in named parts of each timed call, for the step's breakdown.

    :meth:`wrap` replaces a callable attribute of an object by a timed one (an instance
    attribute; :meth:`restore` puts back what the instance held before, e.g. the compiled
    ``features`` that ``fast.compile`` stores there, or removes it); :meth:`add` records a part timed by the
    caller. Calls are kept per arm: :meth:`end_call` closes one call of the arm set in
    ``arm``, so arms that share a network can be timed in turn. With CUDA every boundary
    synchronises, so the parts add up to the step (and the step is slower than unmeasured).
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.arm = ""
        self.calls: dict[str, list[dict[str, float]]] = {}
        self._current: dict[str, float] = {}
        # (owner, attribute, the instance's own value before: None when it had none)
        self._wrapped: list[tuple[object, str, Any]] = []

    def add(self, label: str, seconds: float) -> None:
        self._current[label] = self._current.get(label, 0.0) + seconds

    def wrap(self, owner: object, attr: str, label: str) -> None:
        if any(o is owner and a == attr for o, a, _ in self._wrapped):
            return  # wrapped already (an object two arms share)
        original = getattr(owner, attr)
        before = vars(owner).get(attr)

        def timed(*args: Any, **kwargs: Any) -> Any:
            _sync(self.device)
            start = time.perf_counter()
            out = original(*args, **kwargs)
            _sync(self.device)
            self.add(label, time.perf_counter() - start)
            return out

        object.__setattr__(owner, attr, timed)
        self._wrapped.append((owner, attr, before))

    def restore(self) -> None:
        for owner, attr, before in reversed(self._wrapped):
            if before is None:
                owner.__dict__.pop(attr, None)
            else:
                object.__setattr__(owner, attr, before)
        self._wrapped.clear()

    def end_call(self) -> None:
        self.calls.setdefault(self.arm, []).append(self._current)
        self._current = {}

    def medians(self, arm: str, last: int) -> dict[str, float]:
        """Median seconds of each part over ``arm``'s ``last`` calls (0 where a call lacks it)."""
        calls = self.calls[arm][-last:]
        labels = dict.fromkeys(label for call in calls for label in call)
        return {k: statistics.median(call.get(k, 0.0) for call in calls) for k in labels}


def _train_step(
    module: StereoLitModule,
    opt: torch.optim.Optimizer,
    batch: dict,
    ctx,
    parts: PartTimes | None = None,
) -> None:
    """One step as Lightning runs it: the losses under the precision context, backward outside."""
    with ctx():
        losses, _, _ = module.compute_losses(batch)
    opt.zero_grad(set_to_none=True)
    for label, run in (("backward", losses["total"].backward), ("optimizer", opt.step)):
        _sync(module.device)
        start = time.perf_counter()
        run()
        _sync(module.device)
        if parts is not None:
            parts.add(label, time.perf_counter() - start)
    if parts is not None:
        parts.end_call()


def _wrap_parts(parts: PartTimes, module: StereoLitModule) -> None:
    """Time the parts of ``module``'s step (see :func:`_time_arms`)."""
    parts.wrap(module.net, "features", "network forward")
    parts.wrap(module.net, "decode", "network forward")
    parts.wrap(module.net, "disparity_loss", "disparity loss")
    if module.teacher is not None:
        parts.wrap(module, "run_teacher", "teacher")
    heads = module.icg
    if heads is not None:
        parts.wrap(heads, "forward", "ICG heads: all")
        for attr, label in (("intra", "intra decoder"), ("cross", "cross decoder")):
            if getattr(heads, attr) is not None:
                parts.wrap(getattr(heads, attr), "forward", label)
        parts.wrap(heads, "ground_truth", "GT matches")


def _time_arms(
    arms: dict[str, tuple[StereoLitModule, dict]],
    cfg: DictConfig,
    device: torch.device,
    apart: bool | None = None,
) -> dict[str, dict[str, Any]]:
    """Time the training step of each arm ``name -> (module, batch)``, the arms in turn.

    Round ``i`` runs one step of every arm, so a change of the machine's speed during the
    measurement (other processes, clock) falls on all arms alike and the ratios hold. Each
    result has the timing, ``parts`` (median seconds of each part of the step, with
    ``other`` = the time outside them, :func:`outside_parts`) and the peak memory of one more
    step of that arm alone.

    On CUDA every part boundary synchronises, which takes away the overlap of the host's and
    the GPU's work, and the ICG arm has more boundaries than ``icg=none``: its ratio would come
    out too high. There (``apart``, default: on CUDA) the timed rounds run unwrapped, and
    ``repeats`` further rounds, wrapped, give the parts (their ``other`` from those rounds' own
    step times). On the CPU synchronising does nothing, and one pass gives both.
    """
    optimizers: dict[int, torch.optim.Optimizer] = {}
    for module, _ in arms.values():
        module.train()
        if id(module) not in optimizers:
            optimizers[id(module)] = hydra.utils.instantiate(cfg.optim.optimizer)(
                params=module.parameters()
            )
    parts = PartTimes(device)
    if apart is None:  # time whole steps without the parts' synchronisations
        apart = device.type == "cuda"

    def ctx() -> AbstractContextManager:
        return _precision_context(cfg.precision, device)

    def rounds(
        count: int, timed: dict[str, list[float]], with_parts: bool, warmup: int = 0
    ) -> None:
        for i in range(count):
            for name, (module, batch) in arms.items():
                parts.arm = name
                _sync(device)
                start = time.perf_counter()
                _train_step(
                    module, optimizers[id(module)], batch, ctx, parts if with_parts else None
                )
                _sync(device)
                elapsed = time.perf_counter() - start
                first.setdefault(name, elapsed)
                if i >= warmup:
                    timed[name].append(elapsed)

    times: dict[str, list[float]] = {name: [] for name in arms}
    part_times: dict[str, list[float]] = {name: [] for name in arms}
    first: dict[str, float] = {}
    try:
        if not apart:
            for module, _ in arms.values():
                _wrap_parts(parts, module)
        rounds(cfg.warmup + max(cfg.repeats, 1), times, not apart, warmup=cfg.warmup)
        if apart:
            for module, _ in arms.values():
                _wrap_parts(parts, module)
            rounds(max(cfg.repeats, 1), part_times, True)
    finally:
        parts.restore()
    results = {}
    for name, (module, batch) in arms.items():
        timing = timing_stats(times[name], first[name])
        medians = parts.medians(name, timing["repeats"])
        if "ICG heads: all" in medians:  # the rest of the heads: targets, losses, statistics
            rest = medians.pop("ICG heads: all") - sum(medians.get(k, 0.0) for k in NESTED_PARTS)
            medians["ICG targets, losses, statistics"] = max(rest, 0.0)
        step_times = part_times[name] if apart else times[name]
        medians["other"] = outside_parts(step_times, parts.calls[name][-timing["repeats"] :])
        with PeakMemory(device) as memory:
            _train_step(module, optimizers[id(module)], batch, ctx)
        results[name] = {
            **timing,
            **memory.record(),
            "memory_method": memory.method,
            "parts": medians,
        }
    return results


# The parts timed inside the heads' forward ("ICG heads: all", ``_wrap_parts``).
NESTED_PARTS = ("intra decoder", "cross decoder", "GT matches")


def outside_parts(steps_s: list[float], calls: list[dict[str, float]]) -> float:
    """The median over calls of a step's time outside its timed parts (the ``other`` part).

    ``steps_s[i]`` is call ``i``'s whole step and ``calls[i]`` its parts as :class:`PartTimes`
    records them; the parts of :data:`NESTED_PARTS` lie inside ``"ICG heads: all"`` and are not
    counted twice. Call by call, because the median step minus the sum of the parts' medians
    (what the bench took before 2026-12-21) is not the time outside the parts: a median of sums
    is not the sum of medians. In the bench of 2026-12-21 08:51 (AMD EPYC, 40 rounds) that
    difference was 0.077 s for the ICG step, while call by call the time outside the parts was
    1.2-3.0 ms in every arm (12 rounds of the same code just after).
    """
    if len(steps_s) != len(calls):
        raise ValueError(f"{len(steps_s)} step times for {len(calls)} calls")
    outside = [
        step - sum(v for k, v in call.items() if k not in NESTED_PARTS)
        for step, call in zip(steps_s, calls)
    ]
    return max(statistics.median(outside), 0.0)


# The parts of an ICG arm that the heads add (``_wrap_parts``), timed inside their forward.
HEAD_PARTS = (*NESTED_PARTS, "ICG targets, losses, statistics")


def heads_cost(arm: dict[str, Any], baseline: dict[str, Any]) -> dict[str, float]:
    """What the ICG heads add to a step, read from the parts of ``arm`` and of the ``icg=none``
    ``baseline`` timed beside it: the heads' forward parts (:data:`HEAD_PARTS`), plus the
    backward and optimizer time ``arm`` needs on top of the baseline's.

    Less noisy than the ratio of whole steps on a busy machine: the network's forward, the same
    work in both arms, drops out. Returns ``forward_s``, ``extra_backward_s``,
    ``extra_optimizer_s``, their sum ``total_s`` and ``share`` = ``total_s`` / the baseline's
    median step.
    """
    parts, base = arm["parts"], baseline["parts"]
    cost = {
        "forward_s": sum(parts.get(k, 0.0) for k in HEAD_PARTS),
        "extra_backward_s": parts["backward"] - base["backward"],
        "extra_optimizer_s": parts["optimizer"] - base["optimizer"],
    }
    cost["total_s"] = sum(cost.values())
    cost["share"] = cost["total_s"] / baseline["median_s"]
    return cost


def _train_batch(cfg: DictConfig, net: nn.Module, device: torch.device) -> dict:
    """The step's batch: random images (``train_inputs: random``) or the first training batch
    of the embedded synthetic set (``synthetic``: its 128x256 crops, ``train_batch`` of them)."""
    if cfg.get("train_inputs", "random") == "random":
        h, w = cfg.train_size
        return _random_batch(cfg.train_batch, h, w, net.max_disp, device)
    if cfg.train_inputs != "synthetic":
        raise ValueError(f"train_inputs must be random or synthetic, got {cfg.train_inputs!r}")
    data_cfg = OmegaConf.create(data_option_config("synthetic"))
    data_cfg.root = str(Path(cfg.paths.data_dir) / "synthetic")
    datamodule = hydra.utils.instantiate(
        data_cfg, batch_size=cfg.train_batch, num_workers=0, seed=0
    )
    datamodule.prepare_data()
    datamodule.setup("fit")
    batch = next(iter(datamodule.train_dataloader()))
    return {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)}


def _train(net: nn.Module, cfg: DictConfig, device: torch.device) -> dict[str, Any]:
    """Training step with ``icg=none`` (``none``), with ``cfg.icg`` + ``cfg.teacher`` (``icg``)
    and with the teacher's outputs already in the batch, as ``teacher.cache`` brings them
    (``icg_cached``), timed in turn (:func:`_time_arms`); the ratios of the medians
    ``icg_over_none`` and ``cached_over_none`` (and the same ratios round by round,
    ``paired_ratios``: :func:`paired_ratio`), the teacher's median time inside the ICG step
    ``teacher_s`` and its share ``teacher_share``, the heads' cost read from the parts
    (``heads_cost``: :func:`heads_cost`) of both ICG arms. ``cache_transform_s``: the time the loader's
    workers spend per batch bringing the cached outputs to the samples
    (:func:`~icg_lightning.teacher_cache.sample_teacher_output`), which is not in the cached
    step."""
    batch = _train_batch(cfg, net, device)
    b, _, h, w = batch["left"].shape
    baseline = StereoLitModule(net).to(device)
    result: dict[str, Any] = {"batch": f"{b}x{h}x{w}"}
    if not (cfg.get("icg") and cfg.get("teacher")):
        result.update(_time_arms({"none": (baseline, batch)}, cfg, device))
        log.info("train step icg=none: %.3f s", result["none"]["median_s"])
        return result
    teacher = hydra.utils.instantiate(cfg.teacher)
    module = StereoLitModule(net, teacher=teacher, icg=hydra.utils.instantiate(cfg.icg))
    module.to(device)
    apply_fast_paths(module, cfg.fast)  # the heads' layout; the network is done already
    with torch.no_grad():
        teacher_out = module.run_teacher(batch["left"], batch["right"])
    arms = {
        "none": (baseline, batch),
        "icg": (module, batch),
        "icg_cached": (module, {**batch, "teacher": teacher_out}),
    }
    result.update(_time_arms(arms, cfg, device))
    teacher_s = result["icg"]["parts"]["teacher"]
    result["icg_over_none"] = result["icg"]["median_s"] / result["none"]["median_s"]
    result["cached_over_none"] = result["icg_cached"]["median_s"] / result["none"]["median_s"]
    result["paired_ratios"] = {
        "icg_over_none": paired_ratio(result["icg"], result["none"]),
        "cached_over_none": paired_ratio(result["icg_cached"], result["none"]),
    }
    result["heads_cost"] = {
        arm: heads_cost(result[arm], result["none"]) for arm in ("icg", "icg_cached")
    }
    result["teacher_s"] = teacher_s
    result["teacher_share"] = teacher_s / result["icg"]["median_s"]
    result["icg_parameters"] = sum(p.numel() for p in module.icg.parameters())
    result["max_keypoints"] = int(cfg.teacher.get("max_keypoints", 0))
    entries = [entry_from_output(teacher_out, i) for i in range(b)]
    start = time.perf_counter()
    for entry in entries:
        sample_teacher_output(entry, geometry_of(None), (h, w), result["max_keypoints"])
    result["cache_transform_s"] = time.perf_counter() - start
    log.info(
        "train step: none %.3f s, ICG %.3f s (x%.2f, teacher %.3f s), cached %.3f s (x%.2f)",
        result["none"]["median_s"],
        result["icg"]["median_s"],
        result["icg_over_none"],
        result["teacher_s"],
        result["icg_cached"]["median_s"],
        result["cached_over_none"],
    )
    return result


# ---------------------------------------------------------------------------------- record
def mkl_code_path() -> str | None:
    """Which of its kernels torch's MKL runs: ``"intel"`` or ``"generic"``; ``None`` if unknown.

    MKL (torch's float32 matrix products and some element-wise functions on the CPU) takes its
    tuned kernels only where its two checks ``mkl_serv_intel_cpu_true`` and
    ``mkl_serv_intel_cpu`` say the CPU is Intel's, and generic ones elsewhere: on the AMD EPYC
    of README's figures a product of the teacher's shapes ran at 106-113 GFLOP/s (medians)
    against 152-164 with both checks answered by ``experiments/cpu/mkl_intel_path.c`` (README, Speed,
    "MKL on AMD CPUs"). They are asked as MKL's own calls resolve them: first in the process's
    global symbols (where an ``LD_PRELOAD``-ed answer sits), then in ``libtorch_cpu.so``. An
    answer loaded after MKL's first call would be reported but not seen by MKL (only a preload
    is sure to come first). ``None`` without MKL, off Linux, or where a check is not found
    (another torch build).
    """
    if not torch.backends.mkl.is_available() or sys.platform != "linux":
        return None
    try:  # in the order MKL's own calls resolve the checks
        libraries = [
            ctypes.CDLL(None),
            ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so")),
        ]
    except OSError:
        return None
    answers = []
    for name in ("mkl_serv_intel_cpu_true", "mkl_serv_intel_cpu"):
        check = next((getattr(lib, name) for lib in libraries if hasattr(lib, name)), None)
        if check is None:
            return None
        check.argtypes, check.restype = [], ctypes.c_int
        answers.append(bool(check()))
    return "intel" if all(answers) else "generic"


def machine_info(device: torch.device) -> dict[str, Any]:
    """CPU model (``/proc/cpuinfo``), cores, torch threads and version, the device's name, and
    :func:`mkl_code_path`."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": str(device),
        "device_name": name,
        "mkl_code_path": mkl_code_path(),
    }
    if device.type == "cuda":  # what decides the kernels a float32 figure ran
        info["cudnn"] = {
            "version": torch.backends.cudnn.version(),
            "benchmark": bool(torch.backends.cudnn.benchmark),
            "tf32_convolutions": bool(torch.backends.cudnn.allow_tf32),
            "tf32_matmul": bool(torch.backends.cuda.matmul.allow_tf32),
        }
    return info


def _short(node: DictConfig | None) -> dict[str, Any] | None:
    """A teacher / ICG config as the record keeps it: its class and its scalar settings."""
    if not node:
        return None
    keep = {
        k: v
        for k, v in node.items()
        if k != "_target_" and (v is None or isinstance(v, (int, float, str)))
    }
    return {"target": node._target_, **keep}


def teacher_summary(teacher: dict[str, Any]) -> str:
    """``AlikedLightGlue at K = 512``, with the settings that make it another teacher."""
    line = f"{teacher['target'].rsplit('.', 1)[-1]} at K = {teacher.get('max_keypoints')}"
    if teacher.get("resize") is not None:
        line += f", resize {teacher['resize']}"
    if teacher.get("matcher_precision") not in (None, "32-true"):
        line += f", matcher {teacher['matcher_precision']}"
    return line


def model_config_path(name: str) -> Path:
    """``conf/model/<name>.yaml``; an unknown name is refused with the options."""
    path = CONF_DIR / "model" / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (CONF_DIR / "model").glob("*.yaml"))
        raise ValueError(f"unknown model {name!r}: choose from {options}")
    return path


def run_speed(cfg: DictConfig, command: str | None = None) -> dict[str, Any]:
    """Measure every model of ``cfg.models``; the record that ``speed.json`` holds.

    ``command`` is written into the record (default: this process's ``sys.argv``).
    """
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    tune_cpu(cfg)
    device = torch.device(cfg.device)
    _precision_context(cfg.precision, device)  # an unknown precision fails before any work
    if device.type == "cuda":  # as trainer=gpu trains (its benchmark: true)
        torch.backends.cudnn.benchmark = bool(cfg.get("cudnn_benchmark", True))
    stages = set(cfg.stages)
    unknown = stages - {"forward", "train"}
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}: choose from forward, train")
    record: dict[str, Any] = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "command": command or " ".join(sys.argv),
        "git": git_revision(),
        "machine": machine_info(device),
        "fast_paths": {
            "precision": cfg.precision,
            "channels_last": bool(cfg.fast.channels_last),
            "compile": bool(cfg.fast.compile),
        },
        "settings": {
            "warmup": cfg.warmup,
            "repeats": cfg.repeats,
            "forward_batch": cfg.forward_batch,
            "sizes": [list(s) for s in cfg.sizes],
            "train_batch": cfg.train_batch,
            "train_size": list(cfg.train_size),
            "stages": sorted(stages),
            "flush_denormals": bool(cfg.get("flush_denormals", True)),
            "keep_freed_memory": bool(cfg.get("keep_freed_memory", True)),
            "teacher": _short(cfg.get("teacher")),
            "icg": _short(cfg.get("icg")),
            "inputs": (
                "the first training batch of the embedded synthetic set"
                if cfg.get("train_inputs", "random") == "synthetic"
                else "random images and disparities (worst case for the teacher's keypoints)"
            ),
        },
        "note": cfg.get("note"),
        "models": {},
    }
    for name in cfg.models:
        path = model_config_path(name)
        log.info("model %s", name)
        torch.manual_seed(0)
        model_cfg = OmegaConf.load(path)
        net = hydra.utils.instantiate(model_cfg).to(device)
        apply_fast_paths(StereoLitModule(net), cfg.fast)  # the network, as train.build does
        entry: dict[str, Any] = {
            "target": model_cfg._target_,
            "parameters": sum(p.numel() for p in net.parameters()),
        }
        if "forward" in stages:
            entry["forward"] = _forward(net, cfg, device)
        if "train" in stages:
            entry["train_step"] = _train(net, cfg, device)
        record["models"][name] = entry
    methods = {
        timing["memory_method"]
        for entry in record["models"].values()
        for timing in [*entry.get("forward", {}).values(), *entry.get("train_step", {}).values()]
        if isinstance(timing, dict) and "memory_method" in timing
    }
    record["memory_method"] = "; ".join(sorted(methods))
    return record


def _mkl_line(code_path: str | None) -> list[str]:
    """The machine's MKL line of a bench block (none where the code path is unknown)."""
    if code_path == "intel":
        return ["- MKL: its Intel code path"]
    if code_path == "generic":
        return ["- MKL: its generic code path (not an Intel CPU to MKL; README, Speed)"]
    return []


_ARM_NAMES = {"none": "`icg=none`", "icg": "ICG", "icg_cached": "ICG, teacher cached"}


def _cell(timing: dict[str, Any]) -> str:
    return f"{timing['median_s']:.3f} [{timing['min_s']:.3f}-{timing['max_s']:.3f}]"


def markdown_block(record: dict[str, Any]) -> str:
    """The record as a Markdown block: a heading naming the machine, then a table per stage."""
    m, fast, s = record["machine"], record["fast_paths"], record["settings"]
    revision = (record["git"].get("commit") or "unknown")[:10]
    if record["git"].get("dirty"):
        revision += " (with uncommitted changes)"
    lines = [
        f"## {record['date']}, {m['device']}: {m['device_name']}",
        "",
        f"- machine: {m['cpu']}, {m['cores']} cores, {m['threads']} torch threads, "
        f"device `{m['device']}` ({m['device_name']}), torch {m['torch']}, Python {m['python']}",
        *_mkl_line(m.get("mkl_code_path")),
        f"- fast paths: precision `{fast['precision']}`, channels_last "
        f"{'on' if fast['channels_last'] else 'off'}, compile {'on' if fast['compile'] else 'off'}",
        f"- {s['warmup']} warm-up + {s['repeats']} timed calls each; seconds as median "
        f"[min-max]; git {revision}",
        "- CPU allocator: freed memory "
        + (
            "kept for reuse (`keep_freed_memory`)"
            if s.get("keep_freed_memory", False)
            else "returned to the system (glibc's default)"
        ),
        f"- command: `{record['command']}`",
        f"- training-step inputs: {s.get('inputs', 'random images')}",
    ]
    if s["icg"] and s["teacher"]:
        weights = ", ".join(f"{k} {v:g}" for k, v in s["icg"].items() if k.startswith("lambda"))
        lines.append(
            f"- ICG step: {s['icg']['target'].rsplit('.', 1)[-1]} ({weights}), teacher "
            + teacher_summary(s["teacher"])
        )
    if record.get("note"):
        lines.append(f"- note: {record['note']}")
    models = record["models"]
    sizes = [f"{h}x{w}" for h, w in s["sizes"]]
    if any("forward" in e for e in models.values()):
        head = " | ".join(f"forward {s['forward_batch']}x{size} (s) | peak +MB" for size in sizes)
        lines += ["", f"| model | parameters | {head} |", "|---|---|" + "---|---|" * len(sizes)]
        for name, entry in models.items():
            if "forward" not in entry:
                continue
            cells = " | ".join(
                f"{_cell(f)} | {f['peak_delta_mb']:.0f}" for f in entry["forward"].values()
            )
            lines.append(f"| `{name}` | {entry['parameters']:,} | {cells} |")
    if any("train_step" in e for e in models.values()):
        lines += [
            "",
            "| model | train step | `icg=none` (s) | ICG (s) | ICG / none | teacher in ICG step (s) "
            "| teacher share | ICG, teacher cached (s) | cached / none | peak +MB none / ICG |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, entry in models.items():
            t = entry.get("train_step")
            if t is None:
                continue
            if "icg" in t:
                lines.append(
                    f"| `{name}` | {t['batch']} | {_cell(t['none'])} | {_cell(t['icg'])} | "
                    f"{t['icg_over_none']:.2f} | {t['teacher_s']:.3f} | "
                    f"{100 * t['teacher_share']:.0f} % | {_cell(t['icg_cached'])} | "
                    f"{t['cached_over_none']:.2f} | "
                    f"{t['none']['peak_delta_mb']:.0f} / {t['icg']['peak_delta_mb']:.0f} |"
                )
            else:
                lines.append(
                    f"| `{name}` | {t['batch']} | {_cell(t['none'])} | – | – | – | – | – | – | "
                    f"{t['none']['peak_delta_mb']:.0f} / – |"
                )
        for name, entry in models.items():
            t = entry.get("train_step")
            if t is None:
                continue
            arms = [a for a in ("none", "icg", "icg_cached") if "parts" in t.get(a, {})]
            if not arms:  # a record from before the breakdown
                continue
            labels = list(dict.fromkeys(k for a in arms for k in t[a]["parts"]))
            lines += [
                "",
                f"Step breakdown, `{name}` {t['batch']} (median s per part; `other`: the time "
                "outside the timed parts, call by call):",
                "",
                "| part | " + " | ".join(_ARM_NAMES[a] for a in arms) + " |",
                "|---|" + "---|" * len(arms),
            ]
            for label in labels:
                cells = " | ".join(
                    f"{t[a]['parts'][label]:.3f}" if label in t[a]["parts"] else "–" for a in arms
                )
                lines.append(f"| {label} | {cells} |")
            if "paired_ratios" in t:
                lines.append("")
                for key, label in (("icg_over_none", "ICG"), ("cached_over_none", "cached")):
                    r = t["paired_ratios"][key]
                    lines.append(
                        f"- {label} / none, round by round: median {r['median']:.2f} "
                        f"[quartiles {r['q1']:.2f}-{r['q3']:.2f}]"
                    )
            if "heads_cost" in t:
                for key, label in (("icg", "ICG"), ("icg_cached", "cached")):
                    c = t["heads_cost"][key]
                    lines.append(
                        f"- the heads' cost in the {label} step, from the parts: "
                        f"{c['total_s']:.3f} s = {100 * c['share']:+.1f} % of the `icg=none` step "
                        f"(forward {c['forward_s']:.3f} s, extra backward "
                        f"{c['extra_backward_s']:.3f} s, extra optimizer "
                        f"{c['extra_optimizer_s']:.3f} s)"
                    )
            if "cache_transform_s" in t:
                lines.append(
                    f"\nThe loader's workers bring the cached outputs to the batch's samples in "
                    f"{t['cache_transform_s']:.3f} s (not in the cached step)."
                )
    lines += ["", f"Peak memory (+MB): {record['memory_method']}.", ""]
    return "\n".join(lines)


_MD_HEADER = """# Bench records (`python -m icg_lightning.bench`, `make bench`)

One block per run, newest last, each naming its machine. Every figure of a block is also in that
run's `speed.json`. Forward inputs are random images; the training step's are random images (the
teacher then finds its maximum number of keypoints: a worst case for the ICG step) or, with
`train_inputs=synthetic`, a batch of the embedded default. "peak +MB" is the peak memory of the
measured calls above what was resident before them (method under each block).

"""


def write_record(
    record: dict[str, Any], out_dir: str | Path, results_md: str | Path | None
) -> None:
    """``speed.json`` in ``out_dir``; the Markdown block appended to ``results_md`` (if any)."""
    provenance.write_record(
        record, Path(out_dir) / "speed.json", results_md, _MD_HEADER, markdown_block(record)
    )


@hydra.main(version_base="1.3", config_path="../../conf", config_name="speed")
@entry_point
def main(cfg: DictConfig) -> None:
    overrides = HydraConfig.get().overrides.task
    record = run_speed(cfg, " ".join(["python -m icg_lightning.speed", *overrides]))
    write_record(record, cfg.paths.output_dir, cfg.get("results_md"))
    print(markdown_block(record))  # noqa: T201 - the command's output


if __name__ == "__main__":
    main()
