"""Does a seed's method run follow that seed's baseline run?

A seed fixes a training's initial weights and labelled batches. Pairing a method with the
baseline by seed helps only where those decide much of the final F1: then the two runs of
one seed move together (a positive correlation of their scores) and the paired difference
has less spread than either. Where they do not, the paired difference is mostly the
baseline's own deviation from its mean (a correlation of the difference with the baseline
near -1), and the unpaired comparison is the honest one.

Reads the scores ``benchmarks/view_f1.py --save`` wrote (the protocol's view, F1 in %) and
prints, per method, over the seeds both have: the means and sample s.d. of the two, the
correlation of the method's score with the baseline's, and of the paired difference with
the baseline's score. A second table groups the same runs by the machine that trained them
(the CPU and its vector unit, from each cell's ``result.json``): one 2000-step run is a
draw, and a run on another CPU is another draw, so a machine whose runs all land on one side
of the others' mean is worth a look.

    .venv/bin/python benchmarks/seed_pairing.py --report benchmarks/results/seed_pairing.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
from pathlib import Path

import numpy as np
from view_f1 import Scored, load_scores

RESULTS = Path(__file__).resolve().parent / "results"
COMMAND = ".venv/bin/python benchmarks/seed_pairing.py --report benchmarks/results/seed_pairing.md"


def protocol_scores(records: list[Scored], key: str) -> dict[int, float]:
    """seed -> F1 % on the protocol's view (view 0) of the runs under ``key``."""
    return {s.seed: s.f1[0] for s in records if s.key == key}


def machine_of(key: str, seed: int) -> str:
    """The CPU that trained the run of ``key`` (``grid/cell-without-seed:weights``) and seed."""
    grid, cell = key.split(":")[0].split("/")
    result = json.loads((RESULTS / grid / "cells" / f"{cell}-s{seed}" / "result.json").read_text())
    environment = result["environment"]
    return f"{environment['cpu']} {environment.get('cpu_capability', '')}".strip()


def machine_rows(key: str, scores: dict[int, float]) -> list[str]:
    """``| key | machine | seeds | mean F1 |`` for each machine that trained runs of ``key``."""
    by_machine: dict[str, list[int]] = {}
    for seed in sorted(scores):
        by_machine.setdefault(machine_of(key, seed), []).append(seed)
    return [
        f"| `{key}` | {machine} | {', '.join(map(str, seeds))} | "
        f"{np.mean([scores[s] for s in seeds]):.1f} |"
        for machine, seeds in sorted(by_machine.items())
    ]


def pairing_row(method: dict[int, float], baseline: dict[int, float]) -> str:
    seeds = sorted(set(method) & set(baseline))
    x = np.array([baseline[s] for s in seeds])  # (S,)
    y = np.array([method[s] for s in seeds])  # (S,)
    return (
        f"| {len(seeds)} | {x.mean():.1f} ± {x.std(ddof=1):.1f} | {y.mean():.1f} ± "
        f"{y.std(ddof=1):.1f} | {np.corrcoef(x, y)[0, 1]:+.2f} | "
        f"{np.corrcoef(x, y - x)[0, 1]:+.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scores", default=str(RESULTS / "joint10_2000" / "view_f1_alone.json"))
    parser.add_argument("--baseline", default="joint10_2000/ablation-ema_control-p0.1:student")
    parser.add_argument(
        "--method",
        action="append",
        help="a key of the scores file (repeatable; default: joint10_2000's methods' teachers)",
    )
    parser.add_argument("--report", help="also write the table, its command, date and machine here")
    args = parser.parse_args()
    methods = args.method or [
        f"joint10_2000/semi-{m}-p0.1:teacher" for m in ("qmt_gmf", "qmt", "gmf")
    ]
    scores = Path(args.scores)
    records = load_scores(scores)
    baseline = protocol_scores(records, args.baseline)
    if len(baseline) < 3:
        raise SystemExit(f"{scores}: {args.baseline} has {len(baseline)} seeds; 3 at least")
    lines = [
        f"Against `{args.baseline}`, F1 % on the protocol's view, from `{scores.name}`:",
        "",
        "| method | seeds | baseline mean ± s.d. | method mean ± s.d. | corr(baseline, method) "
        "| corr(baseline, method - baseline) |",
        "|---|---|---|---|---|---|",
    ]
    for key in methods:
        method = protocol_scores(records, key)
        if len(set(method) & set(baseline)) < 3:
            raise SystemExit(f"{scores}: {key} shares fewer than 3 seeds with the baseline")
        lines.append(f"| `{key}` {pairing_row(method, baseline)}")
    lines += ["", "The same runs by the machine that trained them:", ""]
    lines += ["| runs | machine | seeds | mean F1 % |", "|---|---|---|---|"]
    for key in [args.baseline, *methods]:
        lines += machine_rows(key, protocol_scores(records, key))
    print("\n".join(lines))
    if args.report:
        header = [
            __doc__.split("\n\n")[0],
            "",
            f"    {COMMAND}",
            "",
            f"{datetime.date.today()}, {platform.platform()}, {os.cpu_count()} CPUs (no training).",
            "",
        ]
        Path(args.report).write_text("\n".join(header + lines) + "\n")


if __name__ == "__main__":
    main()
