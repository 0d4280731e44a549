"""What each scored step of a cell found: precision, recall and predictions per scan.

F1 alone does not say whether a method finds more walls or emits fewer wrong ones. This
reads the eval records of each cell's ``metrics.jsonl`` (the periodic teacher scores of
``train.eval_every``, then the final one) and prints them as one markdown table: the
standard protocol's P / R / F1 (duplicates of a wall all count), the strict one-to-one
recall (the share of GT walls found at all) and F1, and predictions and GT walls per scan.

    .venv/bin/python benchmarks/eval_curves.py benchmarks/results/omni_1000_eq10/cells/omni-*
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ScoredStep:
    """One eval record of a cell (fractions in [0, 1], counts pooled over the val scans)."""

    step: int
    precision: float
    recall: float
    f1: float
    strict_recall: float
    strict_f1: float
    predictions_per_scan: float
    walls_per_scan: float


def scored_steps(cell: Path) -> list[ScoredStep]:
    """The cell's eval records in step order; a step scored twice keeps its last record."""
    by_step: dict[int, ScoredStep] = {}
    for line in (cell / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") != "eval":
            continue
        scans = max(1, record["num_scans"])
        by_step[record["step"]] = ScoredStep(
            step=record["step"],
            precision=record["precision"],
            recall=record["recall"],
            f1=record["f1"],
            strict_recall=record["strict_recall"],
            strict_f1=record["strict_f1"],
            predictions_per_scan=record["num_pred"] / scans,
            walls_per_scan=record["num_gt"] / scans,
        )
    return [by_step[k] for k in sorted(by_step)]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("cells", nargs="+", type=Path)
    args = parser.parse_args()
    print("| cell | step | F1 | P | R | strict R | strict F1 | predictions / scan | walls / scan |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cell in args.cells:
        for s in scored_steps(cell):
            print(
                f"| {cell.name} | {s.step} | {100 * s.f1:.1f} | {100 * s.precision:.1f} | "
                f"{100 * s.recall:.1f} | {100 * s.strict_recall:.1f} | "
                f"{100 * s.strict_f1:.1f} | {s.predictions_per_scan:.1f} | "
                f"{s.walls_per_scan:.2f} |"
            )


if __name__ == "__main__":
    main()
