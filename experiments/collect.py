"""Gather the results of a Hydra sweep into one Markdown table, beside the paper's figures.

    python experiments/collect.py logs/ablation_full/multiruns/2026-12-13_10-00-00 \
        --metrics test/epe test/bad3 test_noc/epe test_occ/epe

Each job folder of the sweep holds ``.hydra/overrides.yaml`` (what the job changed; a job that
was resumed is read from its first sitting's ``run_info.sitting0.json``, see ``_first_sitting``),
``.hydra/hydra.yaml`` (the config choices it ran with) and ``results.json`` (``{benchmark:
{metric: value}}``, written by ``train`` and ``eval``). One row per job and benchmark; the
columns are the sweep's overrides, then the metrics asked for. When a job is a row of one of
the paper's SceneFlow tables (Table 4: components, GwcNet and IGEV-Stereo; Table 6:
non-occluded / occluded EPE; Table 7: decoder depth) and was evaluated on SceneFlow, the
paper's value of each metric and our difference to it stand beside ours (``paper <metric>``,
``Δ <metric>``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

__all__ = ["PAPER", "collect", "markdown_table", "paper_values"]

# The published figures, from the paper's LaTeX source (tables "tab:ablation",
# "tab:intra-cross", "tab:decoder"; LaTeX numbers them 4, 6 and 7 by source order): EPE in px,
# >3px in %. Our keys: test/epe, test/bad3, test_noc/epe, test_occ/epe.
PAPER = {
    # Table 4, GwcNet: L_intra, + L_cross_soft, + L_cross_hard
    ("table4", "gwcnet", "none"): {"test/epe": 0.765, "test/bad3": 3.30},
    ("table4", "gwcnet", "intra"): {"test/epe": 0.615, "test/bad3": 2.61},
    ("table4", "gwcnet", "intra_soft"): {"test/epe": 0.608, "test/bad3": 2.56},
    ("table4", "gwcnet", "full"): {"test/epe": 0.597, "test/bad3": 2.55},
    # Table 4, IGEV-Stereo
    ("table4", "igev", "none"): {"test/epe": 0.479, "test/bad3": 2.48},
    ("table4", "igev", "intra"): {"test/epe": 0.452, "test/bad3": 2.37},
    ("table4", "igev", "intra_soft"): {"test/epe": 0.449, "test/bad3": 2.36},
    ("table4", "igev", "full"): {"test/epe": 0.447, "test/bad3": 2.34},
    # Table 6, GwcNet: EPE on non-occluded and occluded pixels
    ("table6", "gwcnet", "none"): {"test_noc/epe": 0.413, "test_occ/epe": 2.58},
    ("table6", "gwcnet", "intra"): {"test_noc/epe": 0.334, "test_occ/epe": 2.08},
    ("table6", "gwcnet", "full"): {"test_noc/epe": 0.318, "test_occ/epe": 2.02},
    # Table 7, GwcNet: intra-view decoder depth (L_intra only), cross-view depth (full method)
    ("table7", "intra", 1): {"test/epe": 0.631, "test/bad3": 2.74},
    ("table7", "intra", 2): {"test/epe": 0.615, "test/bad3": 2.61},
    ("table7", "intra", 4): {"test/epe": 0.623, "test/bad3": 2.68},
    ("table7", "cross", 0): {"test/epe": 0.617, "test/bad3": 2.61},
    ("table7", "cross", 4): {"test/epe": 0.597, "test/bad3": 2.55},
    ("table7", "cross", 6): {"test/epe": 0.606, "test/bad3": 2.58},
}
DEFAULT_LAYERS = {"intra_layers": 2, "cross_layers": 4}
# The experiments of the paper's SceneFlow tables and the network family each trains.
PAPER_EXPERIMENTS = {
    "sceneflow_gwcnet": "gwcnet",
    "ablation_baseline": "gwcnet",
    "ablation_intra": "gwcnet",
    "ablation_intra_soft": "gwcnet",
    "ablation_full": "gwcnet",
    "decoder_intra": "gwcnet",
    "decoder_cross": "gwcnet",
    "sceneflow_igev": "igev",
}
# The paper's networks (GwcNet-gc on SceneFlow; IGEV-Stereo) and teacher (SuperPoint + SuperGlue).
PAPER_MODELS = {"gwcnet_gc": "gwcnet", "igev_stereo": "igev"}
PAPER_TEACHER = "superpoint_superglue"
# Pairs per optimizer step over all devices (GwcNet's main.py and IGEV's train_stereo.py
# defaults, both single-process) and the precision each trains in.
RECIPE_TOTAL_BATCH = {"gwcnet": 16, "igev": 8}
RECIPE_PRECISION = {"gwcnet": "32-true", "igev": "bf16-mixed"}
# Trainer options that only lay the same recipe out on devices.
DEVICE_TRAINERS = ("default", "gpu", "ddp", "ddp_multinode")
# Overrides that say nothing of the recipe: where the data, the weight files and the logs are,
# the per-device batch and the device counts (the total batch is checked instead), logging.
NOT_RECIPE = {
    "data.root",
    "data.num_workers",
    "data.batch_size",  # per device: the total (RECIPE_TOTAL_BATCH) is what must match
    "model.backbone_weights",
    "teacher.superpoint_weights",
    "teacher.superglue_weights",
    "trainer.devices",
    "trainer.num_nodes",
    "module.image_log_every_n_steps",
    "seed",
    "logger",
    "task_name",
    "ckpt_path",  # a resumed sitting's (README's resume command adds ckpt_path=last)
}
NOT_RECIPE_PREFIXES = ("hydra.", "hydra/", "paths.", "logger.")
# The decoder depth each Table 7 experiment varies.
SWEPT_DEPTH = {"decoder_intra": "icg.intra_layers", "decoder_cross": "icg.cross_layers"}


def _choices(job: Path, overrides: list[str]) -> dict[str, object]:
    """Config group choices (``model``, ``icg``, ``data``, ``experiment``, ``teacher``) and the
    job's key overrides."""
    choices: dict[str, object] = {}
    hydra_yaml = job / ".hydra" / "hydra.yaml"
    if hydra_yaml.is_file():
        runtime = (yaml.safe_load(hydra_yaml.read_text()) or {}).get("hydra", {}).get("runtime", {})
        choices.update(runtime.get("choices") or {})
    for override in overrides:
        key, _, value = override.lstrip("+~").partition("=")
        choices[key] = value
    return choices


def _layout_keeps_the_recipe(family: str, overrides: dict, config: dict | None) -> bool:
    """The total batch (per-device batch x devices x nodes) and the precision are the recipe's.

    Read from the job's composed ``config.yaml`` (Hydra writes one in every job folder); without
    one, from the overrides, on one device at the experiment's batch unless they say otherwise
    (a ``trainer`` option other than ``default`` is then not known).
    """
    if config is None:
        if overrides.get("trainer", "default") != "default":
            return False
        config = {
            "data": {"batch_size": overrides.get("data.batch_size", RECIPE_TOTAL_BATCH[family])},
            "trainer": {
                "devices": overrides.get("trainer.devices", 1),
                "num_nodes": overrides.get("trainer.num_nodes", 1),
                "precision": overrides.get("trainer.precision", RECIPE_PRECISION[family]),
            },
        }
    data, trainer = config.get("data") or {}, config.get("trainer") or {}
    try:
        total = int(data["batch_size"]) * int(trainer.get("devices", 1))
        total *= int(trainer.get("num_nodes", 1))
    except (KeyError, TypeError, ValueError):  # "auto" devices: the total is not known
        return False
    return (
        total == RECIPE_TOTAL_BATCH[family]
        and str(trainer.get("precision")) == RECIPE_PRECISION[family]
    )


def paper_values(
    choices: dict[str, object], overrides: list[str] | None = None, config: dict | None = None
) -> tuple[str, dict[str, float]] | None:
    """``(label, {metric: value})`` of the paper row a job reproduces, or ``None``.

    A job matches only when it ran one of the paper's experiments (``PAPER_EXPERIMENTS``) as
    they are: the experiment's network (GwcNet-gc or IGEV-Stereo: ``PAPER_MODELS``) and, with
    ICG, its teacher (SuperPoint + SuperGlue), one of the four ``icg`` options, and every other
    override one that says nothing of the recipe (``NOT_RECIPE``, ``NOT_RECIPE_PREFIXES``, a
    trainer of ``DEVICE_TRAINERS``, and within a Table 7 experiment the depth it varies), with
    the recipe's total batch and precision (``config``: the job's ``.hydra/config.yaml``).
    """
    experiment = str(choices.get("experiment", ""))
    family = PAPER_EXPERIMENTS.get(experiment)
    if family is None or not str(choices.get("data", "")).startswith("sceneflow"):
        return None
    if PAPER_MODELS.get(str(choices.get("model", ""))) != family:
        return None
    icg = str(choices.get("icg", ""))
    if icg not in ("none", "intra", "intra_soft", "full"):
        return None
    if icg != "none" and choices.get("teacher") != PAPER_TEACHER:
        return None
    given = {}
    for override in overrides or []:
        key, _, value = str(override).lstrip("+~").partition("=")
        given[key] = value
    allowed = {"experiment", "icg", SWEPT_DEPTH.get(experiment)}
    for key, value in given.items():
        if key in allowed or key in NOT_RECIPE or key.startswith(NOT_RECIPE_PREFIXES):
            continue
        if key == "trainer" and value in DEVICE_TRAINERS:
            continue
        if (key, value) in (("model", choices.get("model")), ("teacher", PAPER_TEACHER)):
            continue
        return None  # an override that changes the recipe
    if not _layout_keeps_the_recipe(family, given, config):
        return None
    layers = {k: int(given.get(f"icg.{k}", v)) for k, v in DEFAULT_LAYERS.items()}
    if experiment == "decoder_intra" and icg == "intra":
        key = ("table7", "intra", layers["intra_layers"])
        return (f"Table 7, intra {key[2]} layers", PAPER[key]) if key in PAPER else None
    if experiment == "decoder_cross" and icg == "full":
        key = ("table7", "cross", layers["cross_layers"])
        return (f"Table 7, cross {key[2]} layers", PAPER[key]) if key in PAPER else None
    if layers != DEFAULT_LAYERS:
        return None
    values = dict(PAPER[("table4", family, icg)])
    label = f"Table 4, {family} {icg}"
    if ("table6", family, icg) in PAPER:
        values.update(PAPER[("table6", family, icg)])
        label += " / Table 6"
    return label, values


def _first_sitting(job: Path) -> tuple[list[str], dict | None]:
    """The overrides and the composed config the job was launched with.

    Hydra writes ``.hydra/`` again at every launch in the job's folder: a resumed sitting's
    command (``ckpt_path=last``), or a resume that ``train`` refused, replaced the job's own.
    ``train`` keeps every sitting's ``run_info`` (its ``overrides``) and ``config_resolved``,
    the first as ``*.sitting0.*`` once a second sitting ran; older jobs without them are read
    from ``.hydra/``.
    """
    overrides = None
    for name in ("run_info.sitting0.json", "run_info.json"):
        if (job / name).is_file():
            overrides = json.loads((job / name).read_text()).get("overrides")
            break
    if overrides is None:
        path = job / ".hydra" / "overrides.yaml"
        overrides = (yaml.safe_load(path.read_text()) or []) if path.is_file() else []
    config = None
    for path in (job / "config_resolved.sitting0.yaml", job / "config_resolved.yaml",
                 job / ".hydra" / "config.yaml"):  # fmt: skip
        if path.is_file():
            config = yaml.safe_load(path.read_text())
            break
    return [str(o) for o in overrides], config


def collect(sweep_dir: str | Path) -> list[dict[str, object]]:
    """One dict per (job, benchmark): ``{"job", "overrides", "benchmark", "paper", <metrics>}``.

    ``paper`` is ``(label, values)`` of the matching paper row for the SceneFlow benchmark
    (see :func:`paper_values`), else ``None``.
    """
    rows = []
    for results_path in sorted(Path(sweep_dir).glob("*/results.json")):
        job = results_path.parent
        overrides, config = _first_sitting(job)
        match = paper_values(_choices(job, overrides), overrides, config)
        for benchmark, metrics in json.loads(results_path.read_text()).items():
            paper = (
                match
                if benchmark in ("data", "sceneflow") or benchmark.startswith("sceneflow")
                else None
            )
            rows.append(
                {
                    "job": job.name,
                    "overrides": overrides,
                    "benchmark": benchmark,
                    "paper": paper,
                    **metrics,
                }
            )
    if not rows:
        raise FileNotFoundError(f"no */results.json under {sweep_dir}: is it a sweep folder?")
    return rows


def markdown_table(rows: list[dict[str, object]], metrics: list[str]) -> str:
    """The rows as a Markdown table; overrides shared by every job are left out.

    For each metric with a paper value in some row, two columns follow the metrics:
    ``paper <metric>`` and ``Δ <metric>`` (ours minus the paper's), and a last column names the
    paper row.
    """
    shared = set.intersection(*(set(r["overrides"]) for r in rows))
    compared = [m for m in metrics if any(r.get("paper") and m in r["paper"][1] for r in rows)]
    header = ["job", "overrides", "benchmark", *metrics]
    header += [f"{prefix} {m}" for m in compared for prefix in ("paper", "Δ")]
    if compared:
        header.append("paper row")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        changed = " ".join(o for o in r["overrides"] if o not in shared) or "-"
        cells = [f"{r[m]:.3f}" if isinstance(r.get(m), float) else "" for m in metrics]
        label, values = r.get("paper") or ("", {})
        for m in compared:
            ours, theirs = r.get(m), values.get(m)
            cells.append(f"{theirs:.3f}" if theirs is not None else "")
            both = isinstance(ours, float) and theirs is not None
            cells.append(f"{ours - theirs:+.3f}" if both else "")
        if compared:
            cells.append(label)
        lines.append("| " + " | ".join([r["job"], changed, r["benchmark"], *cells]) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep_dir")
    parser.add_argument("--metrics", nargs="+", default=["test/epe", "test/bad2", "test/bad3"])
    args = parser.parse_args()
    print(markdown_table(collect(args.sweep_dir), args.metrics), end="")  # noqa: T201


if __name__ == "__main__":
    main()
