"""Exact distributed evaluation: each sample counts once, whatever the sampler repeats.

Lightning's ``DistributedSampler`` pads an eval set of 5 samples on 2 ranks to 6 by reading
sample 0 twice. The metrics key each image by its dataset index and drop the repeats, so 2
processes give the single-process figures. The fast tests replay the padding in one process;
the slow ones (``make test-full``) run 2 gloo processes on the CPU.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from helpers import compose_config
from icg_lightning.data.datamodule import StereoDataModule
from icg_lightning.metrics import DisparityMetrics, disparity_metrics
from icg_lightning.module import StereoLitModule, loader_batch_indices
from icg_lightning.utils import eval_trainer_kwargs, evaluate_benchmark

NUM_SAMPLES = 5  # odd: 2 ranks need one padded sample


class TinyStereo(Dataset):
    """``size`` contract samples ``[3,6,10]``, a fixed function of their index."""

    def __init__(self, root: str | None = None, size: int = NUM_SAMPLES) -> None:
        self.size = size

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, index: int) -> dict:
        g = torch.Generator().manual_seed(index)
        disp = torch.rand(1, 6, 10, generator=g) * 8
        return {
            "left": torch.rand(3, 6, 10, generator=g),
            "right": torch.rand(3, 6, 10, generator=g),
            "disp": disp,
            "valid": disp > 1,
            "meta": {"dataset": "tiny", "id": str(index)},
        }


class TinyNet(nn.Module):
    """Disparity = ``scale`` x the left image's grey level: per pixel, so batch-independent."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(8.0))

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"disp": self.scale * left.mean(dim=1, keepdim=True)}


class RepeatingDataModule(pl.LightningDataModule):
    """Eval loaders over :class:`TinyStereo` reading ``order``, repeats included, 2 a batch."""

    def __init__(self, order: list[int]) -> None:
        super().__init__()
        self.order = order

    def val_dataloader(self) -> DataLoader:
        return DataLoader(TinyStereo(), batch_size=2, sampler=self.order)

    def test_dataloader(self) -> DataLoader:
        return DataLoader(TinyStereo(), batch_size=2, sampler=self.order)


def tiny_datamodule() -> StereoDataModule:
    """The project's data module over :class:`TinyStereo`, eval batches of 2."""
    tiny = functools.partial(TinyStereo)
    return StereoDataModule(root=None, val_dataset=tiny, test_dataset=tiny, eval_batch_size=2)


def tiny_module() -> StereoLitModule:
    return StereoLitModule(TinyNet(), eval_pad_multiple=4)


def reference() -> dict[str, float]:
    """The metrics over the whole set in one batch (functional, no Lightning)."""
    samples = [TinyStereo()[i] for i in range(NUM_SAMPLES)]
    batch = {k: torch.stack([s[k] for s in samples]) for k in ("left", "right", "disp", "valid")}
    with torch.no_grad():
        pred = TinyNet()(batch["left"], batch["right"])["disp"]
    return {k: v.item() for k, v in disparity_metrics(pred, batch["disp"], batch["valid"]).items()}


def run(
    trainer_kwargs: dict, datamodule: pl.LightningDataModule, tmp_path: Path
) -> dict[str, float]:
    """``trainer.validate`` then ``trainer.test``; the logged ``val/*`` and ``test/*``."""
    kwargs = {"logger": False, "enable_checkpointing": False, "enable_progress_bar": False}
    kwargs.update(default_root_dir=str(tmp_path), enable_model_summary=False, **trainer_kwargs)
    trainer = pl.Trainer(**kwargs)
    out = dict(trainer.validate(tiny_module(), datamodule=datamodule, verbose=False)[0])
    out.update(trainer.test(tiny_module(), datamodule=datamodule, verbose=False)[0])
    return {k: float(v) for k, v in out.items()}


def assert_same(got: dict[str, float], want: dict[str, float]) -> None:
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-6, abs=1e-6), k


# ---------------------------------------------------------------------- one process, fast
def test_padded_ranks_count_each_sample_once():
    # The two ranks' batches under DistributedSampler, gathered into one metric as compute()
    # does across processes: sample 0 is read twice.
    dataset = TinyStereo()
    deduplicated, counted_twice, single = DisparityMetrics(), DisparityMetrics(), DisparityMetrics()
    seen = []
    for rank in range(2):
        sampler = DistributedSampler(dataset, num_replicas=2, rank=rank, shuffle=False)
        loader = DataLoader(dataset, batch_size=2, sampler=sampler)
        for batch, index in zip(loader, loader_batch_indices(loader), strict=True):
            pred = TinyNet()(batch["left"], batch["right"])["disp"].detach()
            deduplicated.update(pred, batch["disp"], batch["valid"], index)
            counted_twice.update(pred, batch["disp"], batch["valid"])
            seen += index
    assert sorted(seen) == [0, 0, 1, 2, 3, 4]
    for batch in DataLoader(dataset, batch_size=2):
        pred = TinyNet()(batch["left"], batch["right"])["disp"].detach()
        single.update(pred, batch["disp"], batch["valid"])
    want = {k: v.item() for k, v in single.compute().items()}
    assert_same({k: v.item() for k, v in deduplicated.compute().items()}, want)
    assert_same(want, reference())
    assert counted_twice.compute()["epe"].item() != pytest.approx(want["epe"], rel=1e-3)


def test_rows_without_index_are_never_merged():
    gt = torch.full((2, 1, 2, 2), 10.0)
    pred = gt + torch.tensor([1.0, 3.0]).view(2, 1, 1, 1)
    valid = torch.ones_like(gt, dtype=torch.bool)
    metric = DisparityMetrics()
    metric.update(pred[:1], gt[:1], valid[:1])
    metric.update(pred[:1], gt[:1], valid[:1])  # same image, no index: counted twice
    metric.update(pred[1:], gt[1:], valid[1:], torch.tensor([7]))
    metric.update(pred[1:], gt[1:], valid[1:], [7])  # same index: once
    assert metric.compute()["epe"].item() == pytest.approx((1 + 1 + 3) / 3)
    with pytest.raises(ValueError, match="one entry per image"):
        metric.update(pred, gt, valid, [1])


def test_validation_and_test_drop_repeated_samples(tmp_path):
    # One process whose eval loaders repeat samples 0 and 1, in the order a padding sampler
    # would: the module hands the metrics each sample's index and the repeats do not count.
    cpu = {"accelerator": "cpu", "devices": 1}
    got = run(cpu, RepeatingDataModule(order=[0, 1, 2, 3, 4, 0, 1]), tmp_path)
    assert_same(got, run(cpu, tiny_datamodule(), tmp_path))
    assert got["test/epe"] == pytest.approx(reference()["epe"], rel=1e-6)
    assert got["val/epe"] == pytest.approx(reference()["epe"], rel=1e-6)


def test_eval_trainer_kwargs_keep_ddp_only_when_asked(tmp_path):
    overrides = ["ckpt_path=x", "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2"]
    cfg = compose_config("eval", overrides, tmp_path)
    kwargs = eval_trainer_kwargs(cfg, distributed=True)
    assert kwargs["devices"] == 2 and kwargs["strategy"] == "ddp"
    assert kwargs["use_distributed_sampler"] is True
    # train's final test keeps one device
    assert eval_trainer_kwargs(cfg)["devices"] == 1 and "strategy" not in eval_trainer_kwargs(cfg)

    # each rank's final test on the GPU it trained on, not every rank's on GPU 0
    assert eval_trainer_kwargs(cfg, device=torch.device("cuda", 3))["devices"] == [3]
    assert eval_trainer_kwargs(cfg, device=torch.device("cpu"))["devices"] == 1


class TeardownTrainer:
    """Stands in for a GPU ``pl.Trainer``: its test leaves the module on the CPU (what
    Lightning's teardown does after a GPU test) while its device is another one (``meta``
    here, the one device besides the CPU that every machine has)."""

    def __init__(self, **kwargs) -> None:
        self.strategy = type("Strategy", (), {"root_device": torch.device("meta")})()

    def test(self, module, datamodule, verbose):
        module.cpu()
        return [{"test/epe": 1.5}]


def test_evaluate_benchmark_leaves_the_module_on_the_test_device(monkeypatch):
    # the pictures drawn after the test run on module.device: that must be the test's device
    monkeypatch.setattr(pl, "Trainer", TeardownTrainer)
    module = tiny_module()
    merged, _ = evaluate_benchmark(module, tiny_datamodule(), {})
    assert merged == {"test/epe": 1.5}
    assert module.net.scale.device.type == "meta"


# ---------------------------------------------------------------------- two processes, slow
@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
    single = run({"accelerator": "cpu", "devices": 1}, tiny_datamodule(), tmp_path)
    # fork, not spawn: the workers start in a second instead of importing everything again
    # (about a minute on 2 busy cores); spawn once a CUDA context exists, which fork breaks
    start = "ddp_spawn" if torch.cuda.is_initialized() else "ddp_fork"
    ddp = {"accelerator": "cpu", "devices": 2, "strategy": start}
    double = run(ddp, tiny_datamodule(), tmp_path)
    assert_same(double, single)
    # the figures the command prints, through the same helper as eval and train
    tested, _ = evaluate_benchmark(tiny_module(), tiny_datamodule(), ddp)
    assert_same(tested, {k: v for k, v in single.items() if k.startswith("test")})


@pytest.mark.slow
def test_eval_command_runs_on_two_processes(tmp_path):
    # `python -m icg_lightning.eval trainer=ddp trainer.accelerator=cpu trainer.devices=2`: 2
    # processes, the single-process figures, one results table.
    ckpt = tmp_path / "tiny.ckpt"
    state = {"net.scale": torch.tensor(8.0)}
    torch.save({"state_dict": state, "model_config": {"_target_": f"{__name__}.TinyNet"}}, ckpt)
    tiny = f"{{_target_:{__name__}.TinyStereo,_partial_:true}}"
    data = ["data.root=null", "data.prepare=null", f"data.test_dataset={tiny}"]
    data += ["data.eval_batch_size=2", "data.num_workers=0"]
    args = [f"ckpt_path={ckpt}", f"paths.root_dir={tmp_path}", "eval_pad_multiple=4", *data]
    args += ["trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2"]
    args += ["trainer.precision=32-true", "trainer.sync_batchnorm=false"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parent))
    proc = subprocess.run(
        [sys.executable, "-m", "icg_lightning.eval", *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Starting with 2 processes" in proc.stdout + proc.stderr
    # rank 1 runs the same command: it must neither print nor write the table
    assert sum(line.startswith("synthetic: ") for line in proc.stdout.splitlines()) == 1
    (results_file,) = (tmp_path / "logs").rglob("results.json")
    results = json.loads(results_file.read_text())
    single = run({"accelerator": "cpu", "devices": 1}, tiny_datamodule(), tmp_path)
    assert_same(results["synthetic"], {k: v for k, v in single.items() if k.startswith("test")})
