"""Gather the results of a Hydra sweep into one Markdown table (the paper's table layout).

    python experiments/collect.py logs/ablation_full/multiruns/2026-12-13_10-00-00 \
        --metrics test/epe test/bad3 test_noc/epe test_occ/epe

Each job folder of the sweep holds ``.hydra/overrides.yaml`` (what the job changed) and
``results.json`` (``{benchmark: {metric: value}}``, written by ``train`` and ``eval``). One row per
job and benchmark; the columns are the sweep's overrides, then the metrics asked for.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import yaml

__all__ = ["collect", "markdown_table"]


def collect(sweep_dir: str | Path) -> list[dict[str, object]]:
    """One dict per (job, benchmark): ``{"job", "overrides", "benchmark", <metrics>...}``."""
    rows = []
    for results_path in sorted(Path(sweep_dir).glob("*/results.json")):
        job = results_path.parent
        overrides_path = job / ".hydra" / "overrides.yaml"
        overrides = yaml.safe_load(overrides_path.read_text()) if overrides_path.is_file() else []
        for benchmark, metrics in json.loads(results_path.read_text()).items():
            rows.append(
                {"job": job.name, "overrides": overrides, "benchmark": benchmark, **metrics}
            )
    if not rows:
        raise FileNotFoundError(f"no */results.json under {sweep_dir}: is it a sweep folder?")
    return rows


def markdown_table(rows: list[dict[str, object]], metrics: list[str]) -> str:
    """The rows as a Markdown table; overrides shared by every job are left out."""
    shared = set.intersection(*(set(r["overrides"]) for r in rows))
    header = ["job", "overrides", "benchmark", *metrics]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        changed = " ".join(o for o in r["overrides"] if o not in shared) or "-"
        cells = [f"{r[m]:.3f}" if isinstance(r.get(m), float) else "" for m in metrics]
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
