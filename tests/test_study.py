"""The paired study: pairing of arms, the gradient-ratio diagnostics, aggregation, pinned losses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf, open_dict

from helpers import CONF_DIR, TINY_SYNTHETIC, compose_config, make_motorcycle_batch
from icg_lightning.study import (
    aggregate,
    keep_earlier_sitting,
    markdown_summary,
    paired_difference,
    pending,
    plan,
    sitting_logs,
    summarise_training,
    train_command,
    training_summary,
    write_summary,
)
from icg_lightning.train import build

STUDY = OmegaConf.load(CONF_DIR / "study.yaml")


def _arm_config(tmp_path, data_dir, arm_overrides, seed, workers=2):
    overrides = [*TINY_SYNTHETIC, f"data.num_workers={workers}", *arm_overrides, f"seed={seed}"]
    return compose_config("train", overrides, tmp_path, data_dir)


def _first_batch(datamodule):
    datamodule.prepare_data()
    datamodule.setup("fit")
    return next(iter(datamodule.train_dataloader()))


# ---------------------------------------------------------------------------------- pairing
def test_arms_of_one_seed_share_initial_weights_and_batches(tmp_path, data_dir):
    built = {}
    for arm in ("none", "full"):
        cfg = _arm_config(tmp_path, data_dir, STUDY.arms[arm].overrides, seed=7)
        built[arm] = build(cfg)
    (dm_none, mod_none), (dm_full, mod_full) = built["none"], built["full"]
    assert mod_none.icg is None and mod_none.teacher is None
    assert mod_full.icg is not None and mod_full.teacher is not None  # drew more random numbers
    state_none, state_full = mod_none.net.state_dict(), mod_full.net.state_dict()
    assert state_none.keys() == state_full.keys()
    assert all(torch.equal(state_none[k], state_full[k]) for k in state_none)
    batch_none, batch_full = _first_batch(dm_none), _first_batch(dm_full)
    assert batch_none["meta"]["id"] == batch_full["meta"]["id"]
    assert torch.equal(batch_none["meta"]["crop"], batch_full["meta"]["crop"])
    for key in ("left", "right", "disp", "valid"):
        assert torch.equal(batch_none[key], batch_full[key]), key
    # The control: another seed gives other weights and another stream.
    dm_other, mod_other = build(_arm_config(tmp_path, data_dir, ["icg=none"], seed=8))
    first = next(iter(state_none))
    assert not torch.equal(mod_other.net.state_dict()[first], state_none[first])
    batch_other = _first_batch(dm_other)
    assert batch_other["meta"]["id"] != batch_none["meta"]["id"] or not torch.equal(
        batch_other["meta"]["crop"], batch_none["meta"]["crop"]
    )


def test_training_stream_ignores_the_global_generator(tmp_path, data_dir):
    cfg = _arm_config(tmp_path, data_dir, ["icg=none"], seed=3, workers=0)
    dm, _ = build(cfg)
    first = _first_batch(dm)
    torch.rand(1000)  # what a model with more heads would consume
    dm2, _ = build(cfg)
    torch.rand(17)
    again = _first_batch(dm2)
    assert torch.equal(first["left"], again["left"]) and first["meta"]["id"] == again["meta"]["id"]


# ---------------------------------------------------------------------------------- diagnostics
@pytest.fixture(scope="module")
def motorcycle_batch():
    return make_motorcycle_batch()


def test_logged_gradient_ratio_equals_separate_backward(tmp_path, data_dir, motorcycle_batch):
    cfg = _arm_config(tmp_path, data_dir, ["icg=full", "teacher.max_keypoints=64"], seed=0)
    _, module = build(cfg)
    module.train()
    logged = {}
    module.log_at_this_step = logged.update
    module.grad_ratio_every_n_steps = 1
    module.training_step(motorcycle_batch, 0)
    names = {f"train/grad_ratio_{k}" for k in ("intra", "cross_soft", "cross_hard")}
    assert names <= set(logged)

    # The same quantity by another route: one full backward per weighted term, with the
    # gradients read off the features' .grad (BatchNorm in training mode uses batch statistics,
    # so a second forward gives the same graph values).
    losses, _, out = module.compute_losses(motorcycle_batch)
    features = (out["unary_l"], out["unary_r"])
    norms = {}
    for name in ("disp", "intra", "cross_soft", "cross_hard"):
        for f in features:
            f.retain_grad()
            f.grad = None
        weight = 1.0 if name == "disp" else module.icg.weights[name]
        (weight * losses[name]).backward(retain_graph=True)
        norms[name] = math.sqrt(sum(float(f.grad.pow(2).sum()) for f in features))
    for name in ("intra", "cross_soft", "cross_hard"):
        expected = norms[name] / norms["disp"]
        assert float(logged[f"train/grad_ratio_{name}"]) == pytest.approx(expected, rel=1e-4)
        assert expected > 0


def test_gradient_ratios_ignore_the_autocast_they_are_called_in(
    tmp_path, data_dir, motorcycle_batch
):
    # training_step runs inside Lightning's autocast under bf16-mixed; a backward started there
    # would run the products of the float32 regions (heads, disparity regression) in bf16
    cfg = _arm_config(tmp_path, data_dir, ["icg=full", "teacher.max_keypoints=64"], seed=0)
    _, module = build(cfg)
    module.train()
    losses, _, out = module.compute_losses(motorcycle_batch)
    outside = module.gradient_ratios(losses, out)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = module.gradient_ratios(losses, out)
    assert set(inside) == set(outside) and len(outside) == 3
    for name, value in outside.items():
        assert float(inside[name]) == pytest.approx(float(value), rel=1e-6)


def test_gradient_ratios_only_every_n_steps(tmp_path, data_dir, motorcycle_batch):
    cfg = _arm_config(tmp_path, data_dir, ["icg=intra", "teacher.max_keypoints=32"], seed=0)
    _, module = build(cfg)
    logged = {}
    module.log = lambda name, value, **kwargs: logged.__setitem__(name, value)
    module.log_at_this_step = logged.update
    module.grad_ratio_every_n_steps = 0
    module.training_step(motorcycle_batch, 0)
    assert not any("grad_ratio" in k for k in logged)
    assert "train/interest_fraction" in logged
    with pytest.raises(ValueError, match="grad_ratio_every_n_steps"):
        type(module)(net=module.net, grad_ratio_every_n_steps=-1)


# ---------------------------------------------------------------------------------- aggregation
def _record(arm, seed, epe, bad2, moto_epe):
    return {
        "arm": arm,
        "seed": seed,
        "results": {
            "synthetic": {"test/epe": epe, "test/bad2": bad2, "test_noc/epe": epe - 1},
            "motorcycle": {"test/epe": moto_epe},
        },
    }


FIXTURE = [
    _record("none", 0, 4.0, 30.0, 6.0),
    _record("none", 1, 4.2, 31.0, 7.0),
    _record("none", 2, 4.4, 29.0, 5.0),
    _record("full", 0, 3.8, 28.0, 6.5),
    _record("full", 1, 4.1, 30.0, 6.0),
    _record("full", 2, 4.0, 30.5, 5.5),
    _record("intra", 0, 4.5, 33.0, 6.0),  # one seed: no interval
]


def test_paired_difference_by_hand():
    d = paired_difference([3.8, 4.1, 4.0], [4.0, 4.2, 4.4])
    # differences -0.2, -0.1, -0.4: mean -0.2333, sd 0.15275, t(0.975, 2) = 4.3027
    assert d["n"] == 3 and d["wins"] == 3
    assert d["mean"] == pytest.approx(-0.23333, abs=1e-5)
    half = 4.302653 * 0.152753 / math.sqrt(3)
    assert d["ci_low"] == pytest.approx(-0.23333 - half, abs=1e-4)
    assert d["ci_high"] == pytest.approx(-0.23333 + half, abs=1e-4)
    single = paired_difference([1.0], [2.0])
    assert single["mean"] == -1.0 and math.isnan(single["ci_low"]) and single["wins"] == 1


def test_aggregate_fixture_table(tmp_path):
    rows = aggregate(FIXTURE, baseline="none")
    by = {(r["benchmark"], r["arm"], r["metric"]): r for r in rows}
    base = by[("synthetic", "none", "test/epe")]
    assert (
        base["n"] == 3 and base["mean"] == pytest.approx(4.2) and base["std"] == pytest.approx(0.2)
    )
    assert "diff_mean" not in base
    full = by[("synthetic", "full", "test/epe")]
    assert full["diff_n"] == 3 and full["wins"] == 3
    assert full["diff_mean"] == pytest.approx(-0.23333, abs=1e-5)
    moto = by[("motorcycle", "full", "test/epe")]
    assert moto["diff_mean"] == pytest.approx((0.5 - 1.0 + 0.5) / 3) and moto["wins"] == 1
    intra = by[("synthetic", "intra", "test/epe")]
    assert intra["diff_n"] == 1 and math.isnan(intra["std"]) and math.isnan(intra["ci_low"])
    table = markdown_summary(rows, baseline="none")
    assert (
        "| full | 3 | 3.97 ± 0.15 | 29.50 ± 1.32 | 2.97 ± 0.15 | -0.233 [-0.613, 0.146] | 3/3 |"
        in table
    )
    assert "| none | 3 | 4.20 ± 0.20 | 30.00 ± 1.00 | 3.20 ± 0.20 | – | – |" in table
    assert "| intra | 1 | 4.50 ± – |" in table
    for record in FIXTURE:
        (tmp_path / f"{record['arm']}_seed{record['seed']}.json").write_text(json.dumps(record))
    md, csv_path = write_summary(tmp_path, baseline="none")
    assert md.read_text().startswith(table)
    assert "| none | 3 | – | – |" in md.read_text()  # the fixture has no training summary
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith(
        "benchmark,arm,metric,n,mean,std,diff_n,diff_mean,ci_low,ci_high,wins"
    )
    assert len(lines) == 1 + len(rows)
    # Against another baseline: its own files, and the table against `none` stays as it was.
    before = md.read_text()
    md_full, csv_full = write_summary(tmp_path, baseline="full")
    assert (md_full.name, csv_full.name) == ("summary_vs_full.md", "summary_vs_full.csv")
    assert md.read_text() == before
    assert "| full | 3 | 3.97 ± 0.15 | 29.50 ± 1.32 | 2.97 ± 0.15 | – | – |" in md_full.read_text()
    assert "ΔEPE vs full" in md_full.read_text()


def test_training_summary_means_over_seeds():
    runs = [
        {"arm": "full", "wall_s": 1800, "training": {"train/grad_ratio_intra/mean": 0.02}},
        {"arm": "full", "wall_s": 1800, "training": {"train/grad_ratio_intra/mean": 0.04}},
    ]
    line = [row for row in training_summary(runs).splitlines() if row.startswith("| full")][0]
    assert line.startswith("| full | 2 | 0.03 | – |") and line.endswith("| 1.00 |")


def test_runs_with_different_data_streams_are_not_paired():
    stream = [{"id": ["a", "b"], "crop": [[0, 1], [2, 3]]}]
    other = [{"id": ["a", "c"], "crop": [[0, 1], [2, 3]]}]
    records = [dict(r, stream=stream) for r in FIXTURE if r["arm"] in ("none", "full")]
    records[3] = dict(records[3], stream=other)  # full seed 0 drew other batches
    rows = {(r["benchmark"], r["arm"], r["metric"]): r for r in aggregate(records, "none")}
    full = rows[("synthetic", "full", "test/epe")]
    assert full["diff_n"] == 2 and full["unpaired"] == 1
    assert full["diff_mean"] == pytest.approx(((4.1 - 4.2) + (4.0 - 4.4)) / 2)
    assert full["n"] == 3  # its own mean still uses every seed
    assert "2/2 (1 unpaired: other data stream)" in markdown_summary(list(rows.values()), "none")


def test_aggregate_skips_the_null_that_results_json_writes_for_nan():
    records = [r for r in FIXTURE if r["arm"] in ("none", "full")]
    first = records[0]
    bench = next(iter(first["results"]))
    spoiled = {**first["results"], bench: {**first["results"][bench], "test/epe": None}}
    records[0] = {**first, "results": spoiled}
    rows = {(r["benchmark"], r["arm"], r["metric"]): r for r in aggregate(records, "none")}
    before = {(r["benchmark"], r["arm"], r["metric"]): r for r in aggregate(FIXTURE, "none")}
    key = (bench, first["arm"], "test/epe")
    assert rows[key]["n"] == before[key]["n"] - 1


def test_plan_is_seed_major_and_skips_finished(tmp_path):
    cfg = OmegaConf.create(OmegaConf.to_container(STUDY, resolve=False))
    with open_dict(cfg):
        cfg.results_dir = str(tmp_path / "results")
        cfg.runs_dir = str(tmp_path / "runs")
        cfg.paths = {"data_dir": "data", "log_dir": "logs", "work_dir": "."}
    runs = plan(cfg)
    assert [(r.arm, r.seed) for r in runs[:7]] == [
        ("none", 0), ("full", 0), ("balanced", 0), ("balanced_intra", 0),
        ("full_resize075", 0), ("full_matcher_bf16", 0), ("none", 1),
    ]  # fmt: skip
    assert len(runs) == 4 + 4 + 4 + 2 + 4 + 4
    full0 = runs[1]
    assert full0.overrides[-2:] == ("icg=full", "seed=0")
    assert "trainer.max_steps=1200" in full0.overrides  # ${steps} resolved
    assert full0.result_path == tmp_path / "results" / "full_seed0.json"
    full0.result_path.parent.mkdir(parents=True)
    full0.result_path.write_text("{}")
    todo = pending(cfg)
    assert len(todo) == len(runs) - 1 and ("full", 0) not in [(r.arm, r.seed) for r in todo]
    # An interrupted run (a last.ckpt, no JSON) resumes instead of starting again.
    none0 = runs[0]
    command, resumed = train_command(none0, cfg)
    assert not resumed and "ckpt_path=last" not in command
    assert command[:3] == ["nice", "-n", "10"] and f"hydra.run.dir={none0.run_dir}" in command
    (none0.run_dir / "checkpoints").mkdir(parents=True)
    (none0.run_dir / "checkpoints" / "last.ckpt").write_bytes(b"")
    command, resumed = train_command(none0, cfg)
    assert resumed and command[-1] == "ckpt_path=last"
    with open_dict(cfg):
        cfg.only = ["full"]
        cfg.seeds = [5]
    assert [(r.arm, r.seed) for r in plan(cfg)] == [("full", 5)]
    with open_dict(cfg):
        cfg.only = ["nonsense"]
    with pytest.raises(ValueError, match="unknown arms"):
        plan(cfg)


def test_summarise_training_reads_the_csv_log(tmp_path):
    path = tmp_path / "metrics.csv"
    lines = ["epoch,step,train/loss_disp_step,train/grad_ratio_intra,train/epe_step"]
    for step in range(0, 300, 25):
        ratio = "0.5" if step % 50 == 0 else ""
        lines.append(f"0,{step},{10 - step / 100},{ratio},{5 - step / 100}")
    path.write_text("\n".join(lines) + "\n")
    s = summarise_training(path, last=100)
    # first 100 steps: 0, 25, 50, 75 -> 10 - 0.375; last: 200, 225, 250, 275 -> 10 - 2.375
    assert s["train/loss_disp/first"] == pytest.approx(9.625)
    assert s["train/loss_disp/last"] == pytest.approx(7.625)
    assert s["train/grad_ratio_intra/mean"] == pytest.approx(0.5)
    assert s["train/epe/last"] == pytest.approx(2.625)
    assert (s["steps/first"], s["steps/last"]) == (0, 275)
    assert summarise_training(tmp_path / "missing.csv") == {}


def _write_log(path, steps, value, ratio):
    lines = ["epoch,step,train/loss_disp_step,train/grad_ratio_intra"]
    lines += [f"0,{step},{value(step)},{ratio if step % 50 == 0 else ''}" for step in steps]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def test_a_resumed_run_keeps_the_log_of_its_earlier_sitting(tmp_path):
    # Sitting 0 logged steps 0-275 and was killed; its last checkpoint was at step 200, so
    # sitting 1 logs 200-575 again from there. Lightning would overwrite metrics.csv.
    run_dir = tmp_path / "run"
    current = run_dir / "csv" / "metrics.csv"
    assert keep_earlier_sitting(run_dir) is None
    _write_log(current, range(0, 300, 25), lambda s: 10.0, ratio=1.0)
    kept = keep_earlier_sitting(run_dir)
    assert kept == run_dir / "csv" / "metrics.sitting0.csv" and kept.is_file()
    assert not current.exists()
    _write_log(current, range(200, 600, 25), lambda s: 20.0 if s < 300 else 4.0, ratio=3.0)
    assert sitting_logs(run_dir) == [kept, current]
    s = summarise_training(sitting_logs(run_dir), last=100)
    assert s["steps/first"] == 0 and s["steps/last"] == 575
    assert s["train/loss_disp/first"] == 10.0  # steps 0-75 come from the earlier sitting
    assert s["train/loss_disp/last"] == 4.0
    # ratios: steps 0, 50, 100, 150 of sitting 0 (1.0; its 200 and 250 are replaced) and
    # 200, 250, ..., 550 of sitting 1 (3.0)
    assert s["train/grad_ratio_intra/mean"] == pytest.approx((4 * 1.0 + 8 * 3.0) / 12)
    # The replayed steps 200-275 are taken from the later sitting only: 200, 225, 250, 275 -> 20.
    only_second = summarise_training(current, last=100)
    assert only_second["train/loss_disp/first"] == 20.0 and only_second["steps/first"] == 200
    both = summarise_training(sitting_logs(run_dir), last=300)
    # first 300 steps: 0-175 from sitting 0 (8 rows of 10), 200-275 from sitting 1 (4 of 20)
    assert both["train/loss_disp/first"] == pytest.approx((8 * 10 + 4 * 20) / 12)
    # A second interruption is kept as sitting 1.
    assert keep_earlier_sitting(run_dir) == run_dir / "csv" / "metrics.sitting1.csv"


def test_study_config_arms_are_config_options():
    for arm in STUDY.arms.values():
        for override in arm.overrides:
            group, _, option = override.partition("=")
            if "." not in group:
                assert (CONF_DIR / group / f"{option}.yaml").is_file(), override
    assert STUDY.baseline in STUDY.arms
    assert Path(CONF_DIR / "icg" / "balanced.yaml").is_file()


# ---------------------------------------------------------------------------------- pinned losses
# Each arm's losses on one fixed batch (two crops of the real Motorcycle pair), with the study's
# exact configuration (conf/study.yaml: common + the arm's overrides, seed 0). A change to the
# code that keeps these numbers keeps the study's runs comparable with the ones already in
# experiments/results/study/; a change that moves them invalidates those runs (rerun the study,
# then update the numbers here). Recorded with torch 2.13.0 on the CPU.
# cross_hard moved on 2026-12-21 (5.72658 -> 5.72203; 0.75x teacher 5.28636 -> 5.26528): the
# partner of a left keypoint without valid GT is no longer labelled unmatched (icg/matching.py).
# The fixed batch is of the Motorcycle pair, which has pixels without GT; the study trains on
# the synthetic set, whose 400 training maps have none (every pixel 0 < d < 64, measured), so
# its targets, losses and runs are those of the code before.
PINNED_LOSSES = {
    "none": {"disp": 46.4054, "total": 46.4054},
    "full": {
        "disp": 46.4054,
        "intra": 0.0181312,
        "cross_soft": 5.01239,
        "cross_hard": 5.72203,
        "total": 53.5857,
    },
    "balanced": {
        "disp": 46.4054,
        "intra": 0.0181312,
        "cross_soft": 5.01239,
        "cross_hard": 5.72203,
        "total": 63.7392,
    },
    "balanced_intra": {"disp": 46.4054, "intra": 0.0181312, "total": 58.372},
    # The cheaper teachers: at 0.75x the teacher finds other keypoints (every ICG term moves);
    # with LightGlue in bfloat16 only the teacher's assignment, so only the soft term, moves.
    "full_resize075": {
        "disp": 46.4054,
        "intra": 0.0189528,
        "cross_soft": 4.74869,
        "cross_hard": 5.26528,
        "total": 53.3077,
    },
    "full_matcher_bf16": {
        "disp": 46.4054,
        "intra": 0.0181312,
        "cross_soft": 5.00748,
        "cross_hard": 5.72203,
        "total": 53.5833,
    },
}
# bfloat16 products may round differently on another CPU (AMX, AVX512-BF16 or emulated): the
# soft term that the bf16 teacher feeds is pinned to 5e-4, still half its distance (1e-3) from the
# float32 teacher's value.
PINNED_RTOL = {("full_matcher_bf16", "cross_soft"): 5e-4}


def study_arm_losses(arm: str, tmp_path, data_dir, batch) -> dict[str, float]:
    """The unweighted loss terms and the weighted total of ``arm`` at seed 0 on ``batch``."""
    cfg_study = OmegaConf.create(OmegaConf.to_container(STUDY, resolve=False))
    with open_dict(cfg_study):
        cfg_study.paths = {"data_dir": str(data_dir), "log_dir": str(tmp_path), "work_dir": "."}
    common = list(OmegaConf.to_container(cfg_study.common, resolve=True))
    # The study's data set is not needed for one fixed batch: keep the tiny one.
    common = [o for o in common if not o.startswith("data.")]
    overrides = [*TINY_SYNTHETIC, *common, *STUDY.arms[arm].overrides, "seed=0"]
    _, module = build(compose_config("train", overrides, tmp_path, data_dir))
    module.train()
    torch.manual_seed(0)
    losses, _, _ = module.compute_losses(batch)
    return {name: float(value.detach()) for name, value in losses.items()}


@pytest.mark.parametrize("arm", list(STUDY.arms))
def test_pinned_losses_of_every_study_arm(arm, tmp_path, data_dir, motorcycle_batch):

    got = study_arm_losses(arm, tmp_path, data_dir, motorcycle_batch)
    assert got.keys() == PINNED_LOSSES[arm].keys()
    for name, value in PINNED_LOSSES[arm].items():
        rel = PINNED_RTOL.get((arm, name), 2e-4)
        assert got[name] == pytest.approx(value, rel=rel, abs=1e-6), (arm, name, got)


# The data stream of the study's seed 0 (first batch: sample ids and crop offsets), recorded by
# the run in experiments/results/study/none_seed0.json. With the pinned losses above, this is
# what a later sitting checks before it adds runs to the committed ones (slow: it generates the
# study's 400 training pairs).
PINNED_STREAM_SEED0 = {
    "id": [
        "FlyingThings3D/TRAIN/A/0016/0013",
        "FlyingThings3D/TRAIN/A/0016/0015",
        "FlyingThings3D/TRAIN/A/0001/0014",
        "FlyingThings3D/TRAIN/A/0037/0013",
    ],
    "crop": [[26, 27], [29, 22], [12, 21], [4, 41]],
}


@pytest.mark.slow
def test_pinned_data_stream_of_the_study(tmp_path):
    import functools

    from lightning.fabric.utilities.seed import pl_worker_init_function

    cfg_study = OmegaConf.create(OmegaConf.to_container(STUDY, resolve=False))
    with open_dict(cfg_study):
        cfg_study.paths = {
            "data_dir": str(tmp_path / "data"),
            "log_dir": str(tmp_path),
            "work_dir": ".",
        }
    common = list(OmegaConf.to_container(cfg_study.common, resolve=True))
    cfg = compose_config("train", [*common, "icg=none", "seed=0"], tmp_path, tmp_path / "data")
    datamodule, _ = build(cfg)
    datamodule.prepare_data()
    datamodule.setup("fit")
    loader = datamodule.train_dataloader()
    loader.worker_init_fn = functools.partial(pl_worker_init_function, rank=0)  # as Lightning does
    batch = next(iter(loader))
    assert [str(i) for i in batch["meta"]["id"]] == PINNED_STREAM_SEED0["id"]
    assert batch["meta"]["crop"].tolist() == PINNED_STREAM_SEED0["crop"]


def test_gradient_ratios_are_written_once_at_the_steps_they_are_computed(tmp_path, data_dir):
    """Through Lightning's self.log they came out only at log_every_n_steps writes, repeated
    there until the epoch's end, under other steps' labels (a review found it)."""
    import csv

    from icg_lightning.train import train

    overrides = [
        *TINY_SYNTHETIC,  # 6 pairs, batch 2: 3 steps an epoch
        "icg=intra",
        "teacher.max_keypoints=32",
        "logger=csv",
        "trainer.max_steps=7",
        "trainer.max_epochs=3",
        "trainer.log_every_n_steps=2",
        "trainer.limit_val_batches=0",
        "module.grad_ratio_every_n_steps=3",
        "test_benchmarks=[]",
        "test=false",
    ]
    train(compose_config("train", overrides, tmp_path, data_dir))
    (metrics,) = tmp_path.glob("**/csv/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    ratios = [
        (int(r["step"]), float(r["train/grad_ratio_intra"]))
        for r in rows
        if r.get("train/grad_ratio_intra")
    ]
    assert [step for step, _ in ratios] == [0, 3, 6]
    assert all(value > 0 for _, value in ratios)


def _small_study(tmp_path, arms: list[str], work_dir: str):
    """The study's config with its results and runs under ``tmp_path``, ``arms`` at seed 0."""
    cfg = OmegaConf.create(OmegaConf.to_container(STUDY, resolve=False))
    with open_dict(cfg):
        cfg.results_dir = str(tmp_path / "results")
        cfg.runs_dir = str(tmp_path / "runs")
        cfg.paths = {"data_dir": "data", "log_dir": "logs", "work_dir": work_dir}
        cfg.only = arms
        cfg.seeds = [0]
        del cfg["hydra"]  # the runner's own folder: ${now:} resolves only under Hydra
    return cfg


def test_a_failed_run_ends_the_study_with_an_error_naming_it(tmp_path, monkeypatch):
    """A run that failed was logged and the study exited 0, so a loop rerunning it until it
    is complete could not tell (a review found it)."""
    import icg_lightning.study as study

    cfg = _small_study(tmp_path, ["none", "full"], work_dir=".")
    ran = []

    def fake_run(run, cfg):
        ran.append(run.arm)
        return None if run.arm == "full" else run.result_path

    monkeypatch.setattr(study, "run_one", fake_run)
    with pytest.raises(study.StudyRunsFailed) as error:
        study.run_study(cfg)
    assert sorted(ran) == ["full", "none"]
    message = str(error.value)
    assert message.startswith("1 of 2 study runs failed: full seed 0 (log: ")
    assert str(tmp_path / "runs") in message and "study_train.log" in message


def test_a_runs_record_names_the_codes_revision_wherever_the_study_started(tmp_path, monkeypatch):
    """The JSON took the revision of the folder the study ran in: started elsewhere, it said
    ``commit: null`` for a clean checkout (a review found it)."""
    import subprocess as subprocess_module

    import icg_lightning.study as study
    from icg_lightning.provenance import git_revision

    cfg = _small_study(tmp_path, ["none"], work_dir=str(tmp_path))
    OmegaConf.resolve(cfg)
    (run,) = plan(cfg)

    real_run = subprocess_module.run

    def fake_training(command, **kwargs):  # what train leaves in the run folder; git runs
        if command[0] == "git":
            return real_run(command, **kwargs)
        (run.run_dir / "results.json").write_text(json.dumps({"synthetic": {"test/epe": 1.0}}))
        return subprocess_module.CompletedProcess(command, 0)

    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # tmp_path is no checkout
    monkeypatch.setattr(study.subprocess, "run", fake_training)
    record = json.loads(study.run_one(run, cfg).read_text())
    assert record["git"] == git_revision() and record["git"]["commit"] is not None
