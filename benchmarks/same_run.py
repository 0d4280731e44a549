"""Is a rerun of a grid cell the same run? Compare two cell folders record by record.

A cell trains on one thread from a committed pretraining with seeded streams, so a rerun on
the same torch build should log the same losses and score the same F1 bit for bit. This
reads both cells' ``metrics.jsonl`` and ``result.json`` and prints, per record kind, how
many records both have, the largest absolute difference of any value they share (timings
left out: they measure the machine, not the run) and the final F1 and tp of each.

    .venv/bin/python benchmarks/same_run.py \
        benchmarks/results/long10_1000_cand1024/cells/ablation-ema_control-p0.1-s0 \
        /tmp/rerun10/cells/ablation-ema_control-p0.1-s0
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TIMINGS = {"step_seconds", "data_seconds", "seconds", "scans_per_second"}


def records(cell: Path) -> dict[tuple[str, int], dict[str, float]]:
    """(kind, step) -> the numeric fields of that metrics.jsonl record."""
    out = {}
    for line in (cell / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        numbers = {
            k: float(v)
            for k, v in record.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k not in TIMINGS
        }
        out[(record["kind"], int(record["step"]))] = numbers
    return out


def largest_difference(a: dict[str, float], b: dict[str, float]) -> float:
    """The largest |a[k] - b[k]| over the fields both records have."""
    return max((abs(a[k] - b[k]) for k in a.keys() & b.keys()), default=0.0)


def final_eval(cell: Path) -> dict:
    return json.loads((cell / "result.json").read_text())["summary"]["final_eval"]


def compare(first: Path, second: Path) -> str:
    """One markdown row: records in common per kind, the largest difference, final F1s."""
    a, b = records(first), records(second)
    shared = a.keys() & b.keys()
    parts = []
    for kind in sorted({k for k, _ in shared}):
        keys = [key for key in shared if key[0] == kind]
        worst = max(largest_difference(a[key], b[key]) for key in keys)
        parts.append(f"{kind}: {len(keys)} records, largest difference {worst:.3g}")
    fa, fb = final_eval(first), final_eval(second)
    return (
        f"| {first.name} | {'; '.join(parts)} | {100 * fa['f1']:.2f} (tp {fa['tp']}) | "
        f"{100 * fb['f1']:.2f} (tp {fb['tp']}) |"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("pairs", nargs="+", type=Path, help="cell folders: first1 second1 ...")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give the cells in pairs: committed rerun [committed rerun ...]")
    print("| cell | records compared | final F1 % (committed) | final F1 % (rerun) |")
    print("|---|---|---|---|")
    for first, second in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        print(compare(first, second), flush=True)


if __name__ == "__main__":
    main()
