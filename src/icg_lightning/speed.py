"""Speed benchmark of inference, training steps (with and without ICG) and the teacher.

    python -m icg_lightning.speed model=gwcnet_g height=256 width=512 batch_size=1
    /usr/bin/time -v python -m icg_lightning.speed ...     # peak memory

Inputs are random images with a random disparity map: the timings do not depend on content
except the teacher's (keypoint counts), for which the random texture is a worst case.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from icg_lightning.module import StereoLitModule
from icg_lightning.utils import entry_point, flush_denormals

log = logging.getLogger(__name__)


def _time(fn: Callable[[], object], warmup: int, repeats: int, device: torch.device) -> float:
    """Median seconds of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def _train_step(module: StereoLitModule, optimizer: torch.optim.Optimizer, batch: dict) -> None:
    losses, _, _ = module.compute_losses(batch)
    optimizer.zero_grad(set_to_none=True)
    losses["total"].backward()
    optimizer.step()


def run_speed(cfg: DictConfig) -> dict[str, float]:
    """The benchmark's figures in seconds, keyed by stage."""
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    if cfg.get("flush_denormals", True):
        flush_denormals()
    device = torch.device(cfg.device)
    b, h, w = cfg.batch_size, cfg.height, cfg.width
    gen = torch.Generator().manual_seed(0)
    net = hydra.utils.instantiate(cfg.model)
    batch = {
        "left": torch.rand(b, 3, h, w, generator=gen),
        "right": torch.rand(b, 3, h, w, generator=gen),
        "disp": torch.rand(b, 1, h, w, generator=gen) * (net.max_disp - 1) + 0.5,
    }
    batch["valid"] = torch.ones_like(batch["disp"], dtype=torch.bool)
    batch = {k: v.to(device) for k, v in batch.items()}
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16)
        if cfg.precision == "bf16"
        else nullcontext()
    )
    results: dict[str, float] = {}
    stages = set(cfg.stages)
    with autocast:
        if "inference" in stages:
            net.to(device).eval()
            with torch.no_grad():
                results["inference_s"] = _time(
                    lambda: net(batch["left"], batch["right"]), cfg.warmup, cfg.repeats, device
                )
        net.train()
        if "train_baseline" in stages:
            module = StereoLitModule(net).to(device)
            opt = hydra.utils.instantiate(cfg.optim.optimizer)(params=module.parameters())
            results["train_step_baseline_s"] = _time(
                lambda: _train_step(module, opt, batch), cfg.warmup, cfg.repeats, device
            )
        teacher = hydra.utils.instantiate(cfg.teacher) if cfg.get("teacher") else None
        if "train_icg" in stages and cfg.get("icg") and teacher is not None:
            module = StereoLitModule(net, teacher=teacher, icg=hydra.utils.instantiate(cfg.icg))
            module.to(device)
            opt = hydra.utils.instantiate(cfg.optim.optimizer)(params=module.parameters())
            results["train_step_icg_s"] = _time(
                lambda: _train_step(module, opt, batch), cfg.warmup, cfg.repeats, device
            )
            results["icg_parameters"] = float(sum(p.numel() for p in module.icg.parameters()))
        if "teacher" in stages and teacher is not None:
            teacher.to(device)
            results["teacher_s"] = _time(
                lambda: teacher(batch["left"], batch["right"]), cfg.warmup, cfg.repeats, device
            )
    results["net_parameters"] = float(sum(p.numel() for p in net.parameters()))
    if "train_step_icg_s" in results and "train_step_baseline_s" in results:
        results["icg_overhead_ratio"] = (
            results["train_step_icg_s"] / results["train_step_baseline_s"]
        )
    return results


@hydra.main(version_base="1.3", config_path="../../conf", config_name="speed")
@entry_point
def main(cfg: DictConfig) -> None:
    results = run_speed(cfg)
    header = f"{cfg.model._target_.rsplit('.', 1)[-1]} {cfg.batch_size}x{cfg.height}x{cfg.width} {cfg.device} {cfg.precision} threads={torch.get_num_threads()}"
    lines = [header] + [f"  {k:24s} {v:12.4f}" for k, v in results.items()]
    print("\n".join(lines))  # noqa: T201 - the command's output
    Path(cfg.paths.output_dir, "speed.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
