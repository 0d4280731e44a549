"""Drawn relabellings against the exact enumeration, on the main claim's real scores.

``benchmarks/significance.py`` tests a design of more than ``MAX_RELABELLINGS``
relabellings on ``DRAWS`` of them drawn at random. This runs both tests side by side on one
design that can still be enumerated, the protocol view's F1 of joint10_2000's QMT + GMF
runs against the control family of ``significance.py``'s report (or the first ``--runs``
of them, to stay under the cap), and reports how far the drawn p-value and bound are from
the exact ones and what each took, for a few seeds of the draws.

    .venv/bin/python benchmarks/drawn_vs_exact.py --report benchmarks/results/drawn_vs_exact.md
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import time
from pathlib import Path

from significance import DRAWS, REPORT, RESULTS, read_sources, runs

from omnipq.experiments.stats import MAX_RELABELLINGS, permutation_test

COMMAND = (
    ".venv/bin/python benchmarks/drawn_vs_exact.py --report benchmarks/results/drawn_vs_exact.md"
)
METHOD = "joint10_2000/semi-qmt_gmf-p0.1:teacher"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="draw seeds to compare")
    parser.add_argument("--report", type=Path, help="write the markdown here")
    args = parser.parse_args()
    plan = next(p for p in REPORT if METHOD in p.methods)
    scored = read_sources([RESULTS / s for s in plan.sources])
    treated = [s.f1[0] for s in runs(scored, [METHOD])]
    control = [s.f1[0] for s in runs(scored, list(plan.controls))]
    while math.comb(len(treated) + len(control), len(treated)) > MAX_RELABELLINGS:
        treated = treated[:-1]  # the exact test must fit under the cap
    start = time.perf_counter()
    exact = permutation_test(treated, control)
    exact_s = time.perf_counter() - start
    lines = [
        f"QMT + GMF's first {len(treated)} runs of joint10_2000 against {len(control)} control "
        f"runs, protocol view ({exact.num_relabellings:,} relabellings): the exact test, then "
        f"{DRAWS:,} drawn relabellings with each seed. {datetime.date.today().isoformat()}, "
        f"{platform.platform()}, {os.cpu_count()} CPUs (beside other work: the times are one "
        "run's, not a benchmark of the machine).",
        "",
        f"    {COMMAND}",
        "",
        "| test | p | p - exact p | Monte Carlo s.e. | 95 % bound | bound - exact | seconds |",
        "|---|---|---|---|---|---|---|",
        f"| exact | {exact.p_value:.5f} | | | {exact.lower_bound:+.3f} | | {exact_s:.0f} |",
    ]
    se = math.sqrt(exact.p_value * (1 - exact.p_value) / DRAWS)
    for seed in range(args.seeds):
        start = time.perf_counter()
        drawn = permutation_test(treated, control, draws=DRAWS, seed=seed, exact_up_to=0)
        took = time.perf_counter() - start
        lines.append(
            f"| drawn, seed {seed} | {drawn.p_value:.5f} | {drawn.p_value - exact.p_value:+.1e} "
            f"| {se:.1e} | {drawn.lower_bound:+.3f} | "
            f"{drawn.lower_bound - exact.lower_bound:+.4f} | {took:.1f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.report:
        args.report.write_text(text)


if __name__ == "__main__":
    main()
