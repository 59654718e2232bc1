"""The rule that fixed the weights of ``icg=balanced``, applied to a diagnostic run's CSV log.

    python experiments/balance.py experiments/results/diagnostics/paper_weights_interest.csv

The diagnostic run is the embedded default with the paper's weights (``icg=full``), the study's
learning-rate schedule (``+optim.scheduler.total_steps=1200``) and ``train/grad_ratio_<term>``
logged every 10 steps. For each term, the median of its ratio over steps 30-100 (after the first
steps, in which ``L_disp``'s gradient is at its largest; the median because single batches with a
small disparity gradient give spikes of 2-4x) decides:

* inside ``[0.1, 0.3]``: the paper's weight is kept;
* outside: the weight is scaled so that the median would be 0.2, rounded to two significant
  digits.

The rule ran once, before any run of the study, and its output is ``conf/icg/balanced.yaml``;
the weights are not to be tuned on the study's results.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

__all__ = ["BAND", "TARGET", "balanced_weight", "median_ratios"]

BAND = (0.1, 0.3)
TARGET = 0.2
PAPER_WEIGHTS = {"intra": 100.0, "cross_soft": 0.5, "cross_hard": 0.5}


def median_ratios(metrics_csv: str | Path, first: int = 30, last: int = 100) -> dict[str, float]:
    """Median of each ``train/grad_ratio_<term>`` over the logged steps in ``[first, last)``."""
    with Path(metrics_csv).open() as f:
        rows = list(csv.DictReader(f))
    out = {}
    for column in rows[0]:
        if not column.startswith("train/grad_ratio_"):
            continue
        values = [float(r[column]) for r in rows if r[column] and first <= int(r["step"]) < last]
        if values:
            out[column.removeprefix("train/grad_ratio_")] = float(np.median(values))
    return out


def balanced_weight(paper_weight: float, median_ratio: float) -> float:
    """The paper's weight if its ratio is in ``BAND``, else scaled to ``TARGET`` (2 digits)."""
    if BAND[0] <= median_ratio <= BAND[1]:
        return paper_weight
    scaled = paper_weight * TARGET / median_ratio
    digits = 1 - math.floor(math.log10(abs(scaled)))
    return round(scaled, digits)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics_csv")
    args = parser.parse_args()
    for term, ratio in median_ratios(args.metrics_csv).items():
        weight = balanced_weight(PAPER_WEIGHTS[term], ratio)
        print(f"{term}: median ratio {ratio:.4f} at weight {PAPER_WEIGHTS[term]} -> {weight}")  # noqa: T201


if __name__ == "__main__":
    main()
