"""Is a method's gain in F1 more than the spread of the trainings? Exact permutation tests.

Reads the per-view scores ``benchmarks/view_f1.py --save`` wrote (one record per set of
weights, cell and seed) and tests each method's runs against a family of control runs: the
trainings without an unlabelled term, e.g. the EMA control and its reruns with other dropout
masks (``joint10_2000_zero``). Two designs, both exact (``omnipq.experiments.stats``):

- **unpaired**: every run exchangeable with every other; what a reader who treats each
  training as one draw of its method should conclude;
- **by seed**: relabellings only among the runs of one seed, which share their initial
  weights and labelled batches.

Each is given for the protocol's view (FPS seed 0) and for the mean of the views. The
columns: the mean difference in F1 points, the one-sided p-value of "no gain", and the 95 %
lower confidence bound of the gain (the test inverted: a claim "+5 points" is shown at 95 %
where the bound is at least 5).

    .venv/bin/python benchmarks/significance.py \
        --load benchmarks/results/joint10_2000/view_f1_alone.json \
        --control joint10_2000/ablation-ema_control-p0.1:teacher \
        --control joint10_2000_zero/semi-qmt-p0.1:teacher \
        --method joint10_2000/semi-qmt_gmf-p0.1:teacher --method joint10_2000/semi-qmt-p0.1:teacher
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from view_f1 import Scored, load_scores

from omnipq.experiments.stats import Comparison, permutation_test

SCORES = {"protocol view": lambda f1: f1[0], "mean of the views": lambda f1: float(np.mean(f1))}


def runs(scored: list[Scored], keys: list[str]) -> list[Scored]:
    """The records of ``keys``, one per (key, seed); a key with no record is an error."""
    out = {}
    for s in scored:
        if s.key in keys:
            out[(s.key, s.seed)] = s  # the same cell loaded from two files is one run
    missing = [k for k in keys if not any(key == k for key, _ in out)]
    if missing:
        raise SystemExit(f"no scores for {', '.join(missing)} in the loaded files")
    return [out[k] for k in sorted(out)]


def cell(result: Comparison) -> str:
    bound = "none" if result.lower_bound == float("-inf") else f"{result.lower_bound:+.1f}"
    return f"{result.difference:+.1f} | {result.p_value:.3f} | {bound}"


def table(scored: list[Scored], methods: list[str], controls: list[str], level: float) -> str:
    control_runs = runs(scored, controls)
    lines = []
    for name, score in SCORES.items():
        lines += [
            f"On the {name}, {len(control_runs)} control runs; gain = mean difference in F1 "
            f"points, bound = its {100 * level:g} % lower confidence bound.",
            "",
            "| method | runs | unpaired: gain | p | bound | by seed: gain | p | bound "
            "| relabellings (unpaired / by seed) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for method in methods:
            treated = runs(scored, [method])
            t = [score(s.f1) for s in treated]
            c = [score(s.f1) for s in control_runs]
            unpaired = permutation_test(t, c, level=level)
            by_seed = permutation_test(
                t, c, [s.seed for s in treated], [s.seed for s in control_runs], level=level
            )
            lines.append(
                f"| `{method}` | {len(treated)} | {cell(unpaired)} | {cell(by_seed)} | "
                f"{unpaired.num_relabellings} / {by_seed.num_relabellings} |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--load",
        type=Path,
        action="append",
        required=True,
        help="scores written by view_f1.py --save (repeatable)",
    )
    parser.add_argument(
        "--control",
        action="append",
        required=True,
        help="a key whose runs are control runs (repeatable)",
    )
    parser.add_argument(
        "--method",
        action="append",
        required=True,
        help="a key whose runs are tested against the controls (repeatable)",
    )
    parser.add_argument("--level", type=float, default=0.95, help="of the lower bound")
    args = parser.parse_args()
    scored = [s for path in args.load for s in load_scores(path)]
    print("Controls: " + ", ".join(f"`{c}`" for c in args.control))
    print()
    print(table(scored, args.method, args.control, args.level))


if __name__ == "__main__":
    main()
