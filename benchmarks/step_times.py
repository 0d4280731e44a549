"""How long a cell's training steps took, over windows of steps.

Reads the ``step_seconds`` of the train records in each cell's ``metrics.jsonl`` (one
record every ``log_every`` steps: the compute time of that step, data wait excluded) and
prints, per ``--window START:END`` of steps (END excluded; the whole run without one),
the number of records and their 10th percentile, median and 90th percentile. Use it to
see what something running beside a training cost it: one window while it ran, one
without.

    .venv/bin/python benchmarks/step_times.py --window 0:200 --window 220:1240 --window 1260:2001 \
        benchmarks/results/joint10_2000/cells/semi-qmt-p0.1-s8
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def step_seconds(cell: Path) -> tuple[np.ndarray, np.ndarray]:
    """(R,) logged steps and (R,) their ``step_seconds``, from ``cell/metrics.jsonl``."""
    rows = [json.loads(line) for line in (cell / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("kind") == "train" and "step_seconds" in r]
    return np.array([r["step"] for r in rows]), np.array([r["step_seconds"] for r in rows])


def _window(text: str) -> tuple[int, int]:
    start, end = text.split(":")
    return int(start), int(end)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cells", nargs="+", type=Path)
    parser.add_argument("--window", action="append", type=_window, dest="windows")
    args = parser.parse_args()
    print("| cell | steps | records | p10 (s) | median (s) | p90 (s) |")
    print("|---|---|---|---|---|---|")
    for cell in args.cells:
        steps, seconds = step_seconds(cell)
        for start, end in args.windows or [(0, 10**9)]:
            chosen = seconds[(steps >= start) & (steps < end)]
            window = "all" if args.windows is None else f"{start}-{end}"
            if chosen.size == 0:
                print(f"| {cell.name} | {window} | 0 | | | |")
                continue
            p10, median, p90 = np.percentile(chosen, [10, 50, 90])
            print(
                f"| {cell.name} | {window} | {chosen.size} | {p10:.2f} | {median:.2f} | {p90:.2f} |"
            )


if __name__ == "__main__":
    main()
