"""Is a method's gain in F1 more than the spread of the trainings? Exact permutation tests.

Each comparison tests one method's runs (one per seed) against a family of control runs:
trainings with no unlabelled term, e.g. the EMA control and its reruns with other dropout
masks (``joint10_2000_zero``) or another stream (``ema_control_restream``). Two designs,
both exact up to ``MAX_RELABELLINGS`` relabellings (``omnipq.experiments.stats``) and
beyond that tested on ``DRAWS`` of them drawn at random (marked "drawn"; its p-value
within about 1e-4 of the exact one):

- **unpaired**: every run exchangeable with every other; right where a seed fixes little
  (the joint grids, trained from a random initialisation: a rerun of one seed with other
  dropout masks moves F1 by as much as another seed does);
- **by seed**: relabellings only among the runs of one seed, which share their initial
  weights and labelled batches; the design for the grids that continue a per-seed
  pretraining, whose seeds differ by up to 12 points before any method acts.

Each row gives the mean difference in F1 points, the one-sided p-value of "no gain" and the
95 % lower confidence bound of the gain (the test inverted: "beats the baseline by 5
points" is shown at 95 % where the bound is above 5), and the design's smallest p-value:
with three seeds and one control run each, no p-value below 0.125 exists. The by-seed
design counts only the seeds with runs in both arms (its "seeds" column).

Scores (``--load``) come from the files ``benchmarks/view_f1.py --save`` wrote (keys as
there, e.g. ``joint10_2000/semi-qmt-p0.1:teacher``; each run on several FPS views, so the
mean of the views is tested too) or from a grid's ``semi.json`` (the protocol's view only;
keys ``<grid folder>/<row>/<method>``, the row a fraction or ``omni``, with ``:student``
for a teacher method's student).

    .venv/bin/python benchmarks/significance.py \
        --load benchmarks/results/long10_1000_cand1024/semi.json \
        --control long10_1000_cand1024/0.1/ema_control \
        --control long10_1000_cand1024/0.1/ema_control_restream \
        --method long10_1000_cand1024/0.1/qmt_gmf

``--report`` runs every comparison behind ``results/significance.md`` (``REPORT``) and
writes that file:

    .venv/bin/python benchmarks/significance.py --report benchmarks/results/significance.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
from pathlib import Path
from typing import NamedTuple

import numpy as np
from view_f1 import Scored, load_scores

from omnipq.experiments.stats import MAX_RELABELLINGS, Comparison, permutation_test, runs_needed

# Relabellings drawn where a design has more than MAX_RELABELLINGS. On the main claim's
# scores (results/drawn_vs_exact.md: 12 runs against 20, 225 million relabellings) 10
# million draws took 3-4 s against the exact test's 147 s, and their p-values were within
# 7e-5 of the exact one (about one Monte Carlo s.e.) and their bounds within 0.001 points.
DRAWS = 10_000_000
RESULTS = Path(__file__).resolve().parent / "results"
VIEWS = {"protocol view": lambda f1: f1[0], "mean of views": lambda f1: float(np.mean(f1))}


class Plan(NamedTuple):
    """The comparisons of one grid against one control family."""

    title: str
    sources: tuple[str, ...]  # under results/: view_f1 score files or grids' semi.json
    controls: tuple[str, ...]
    methods: tuple[str, ...]
    plan_runs: bool = False  # also say how many runs would show each gain (runs_needed)


class Row(NamedTuple):
    method: str
    view: str
    num_runs: int
    num_controls: int
    unpaired: Comparison
    by_seed: Comparison
    paired_seeds: int  # the seeds with runs in both arms, all the by-seed test can use


def _ema_family(grid: str, row: str, weights: str) -> tuple[str, ...]:
    """A pretrained grid's trainings without an unlabelled term: the EMA control and its
    restream, scored with ``weights`` ("" the teacher, ":student" the baseline)."""
    return (f"{grid}/{row}/ema_control{weights}", f"{grid}/{row}/ema_control_restream{weights}")


JOINT = "joint10_2000/view_f1_alone.json"
JOINT_METHODS = tuple(f"joint10_2000/semi-{m}-p0.1:teacher" for m in ("qmt_gmf", "qmt", "gmf"))
OMNI_JOINT = "omni_joint_2000/view_f1.json"
REPORT = [
    Plan(
        "joint10_2000 against the supervised baseline: the students of the EMA control, "
        "of its rerun at QMT weight 0 and of its rerun on another CPU",
        (JOINT,),
        (
            "joint10_2000/ablation-ema_control-p0.1:student",
            "joint10_2000_zero/semi-qmt-p0.1:student",
            "joint10_2000_rerun/ablation-ema_control-p0.1:student",
        ),
        JOINT_METHODS,
        plan_runs=True,
    ),
    Plan(
        "joint10_2000 against the EMA control: the teachers of the same two trainings",
        (JOINT,),
        (
            "joint10_2000/ablation-ema_control-p0.1:teacher",
            "joint10_2000_zero/semi-qmt-p0.1:teacher",
            "joint10_2000_rerun/ablation-ema_control-p0.1:teacher",
        ),
        JOINT_METHODS,
    ),
    *(
        Plan(
            f"{grid} (1000 steps after the pretraining) against {name}",
            (f"{grid}/semi.json",),
            _ema_family(grid, "0.1", weights),
            (f"{grid}/0.1/qmt_gmf",),
        )
        for grid in ("long10_1000_eq10", "long10_1000_cand1024", "long10_1000_strong")
        for name, weights in (
            ("the baseline (the students of the EMA control and its restream)", ":student"),
            ("the EMA control and its restream", ""),
        )
    ),
    Plan(
        "omni_joint_2000 against labelled-only training (the EMA control's students)",
        (OMNI_JOINT,),
        ("omni_joint_2000/omni-supervised_ema-p1:student",),
        ("omni_joint_2000/omni-qmt_gmf-p1:teacher",),
        plan_runs=True,
    ),
    *(
        Plan(
            f"{grid} (1000 steps after the pretraining) against labelled-only training",
            (f"{grid}/semi.json",),
            (f"{grid}/omni/supervised_ema:student",),
            (f"{grid}/omni/qmt_gmf",),
        )
        for grid in ("omni_1000_cand1024", "omni_1000_grow_best", "omni_1000_strong")
    ),
]


def grid_scores(path: Path) -> list[Scored]:
    """A grid's ``semi.json`` as one-view records in %: its ``by_seed`` rows (the grid's
    number, a teacher method's teacher) and its students' (``:student``)."""
    table = json.loads(path.read_text())
    grid = path.parent.name
    out = []
    for part, suffix in ((table, ""), (table.get("student", {}), ":student")):
        rows = dict(part.get("by_seed", {}))
        if part.get("omni_by_seed"):
            rows["omni"] = part["omni_by_seed"]
        for row, methods in rows.items():
            for method, per_seed in methods.items():
                key = f"{grid}/{row}/{method}{suffix}"
                out += [Scored(key, int(seed), (100 * f1,)) for seed, f1 in per_seed.items()]
    return out


def read_sources(paths: list[Path]) -> list[Scored]:
    """Scores from view_f1 files and grids' semi.json (told apart by the file name)."""
    scored = []
    for path in paths:
        scored += grid_scores(path) if path.name == "semi.json" else load_scores(path)
    return scored


def runs(scored: list[Scored], keys: list[str]) -> list[Scored]:
    """The records of ``keys``, one per (key, seed); a key with no record is an error."""
    out: dict[tuple[str, int], Scored] = {}
    for s in scored:
        if s.key not in keys:
            continue
        earlier = out.setdefault((s.key, s.seed), s)  # one cell in two files is one run
        if earlier.f1 != s.f1:
            raise SystemExit(f"{s.key} seed {s.seed}: two files give it different scores")
    missing = [k for k in keys if not any(key == k for key, _ in out)]
    if missing:
        raise SystemExit(f"no scores for {', '.join(missing)} in the loaded files")
    return [out[k] for k in sorted(out)]


def compare(
    scored: list[Scored], methods: list[str], controls: list[str], level: float
) -> list[Row]:
    """Every method against the pooled control runs: on the protocol's view, every run;
    on the mean of the views, the runs scored on all of them (the most any run has), so
    that no mean averages other samples of the rooms than another's."""
    everything = runs(scored, controls + methods)
    most = max(len(s.f1) for s in everything)
    tested = VIEWS if most > 1 else dict(list(VIEWS.items())[:1])
    all_controls = runs(scored, controls)
    rows = []
    for method in methods:
        all_treated = runs(scored, [method])
        for view, score in tested.items():
            every = view == "protocol view"
            treated = [s for s in all_treated if every or len(s.f1) == most]
            control_runs = [s for s in all_controls if every or len(s.f1) == most]
            if not (treated and control_runs):  # no run of one arm was scored on every view
                continue
            paired = len({s.seed for s in treated} & {s.seed for s in control_runs})
            t = [score(s.f1) for s in treated]
            c = [score(s.f1) for s in control_runs]
            t_seeds, c_seeds = [s.seed for s in treated], [s.seed for s in control_runs]
            rows.append(
                Row(
                    method,
                    view,
                    len(t),
                    len(c),
                    permutation_test(t, c, level=level, draws=DRAWS),
                    permutation_test(t, c, t_seeds, c_seeds, level=level, draws=DRAWS),
                    paired,
                )
            )
    return rows


def _p(value: float) -> str:
    """Three decimals, or two significant digits below 0.001 (the smallest p of a design
    with thousands of relabellings is not 0)."""
    return f"{value:.3f}" if value >= 0.001 else f"{value:.1e}"


def _design(result: Comparison) -> str:
    bound = "none" if result.lower_bound == float("-inf") else f"{result.lower_bound:+.1f}"
    drawn = f" ({result.draws / 1e6:g} M drawn)" if result.draws else ""
    return f"{_p(result.p_value)} | {bound} | {_p(result.smallest_p)}{drawn}"


def markdown(rows: list[Row], level: float) -> str:
    lines = [
        f"| method | scored on | runs / controls | gain | unpaired: p | {100 * level:g} % bound "
        f"| smallest p | by seed: seeds | p | {100 * level:g} % bound | smallest p |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| `{r.method}` | {r.view} | {r.num_runs} / {r.num_controls} | "
            f"{r.unpaired.difference:+.1f} | {_design(r.unpaired)} | {r.paired_seeds} | "
            f"{_design(r.by_seed)} |"
        )
    return "\n".join(lines)


def planning(scored: list[Scored], methods: list[str], controls: list[str]) -> str:
    """How many runs per arm an unpaired test would need to show each observed gain on the
    protocol view (80 % power, one-sided 0.05), at the runs' pooled spread."""
    control = [s.f1[0] for s in runs(scored, controls)]
    lines = [
        "| method | gain | pooled s.d. | runs per arm to show a gain this size |",
        "|---|---|---|---|",
    ]
    for method in methods:
        treated = [s.f1[0] for s in runs(scored, [method])]
        sd = pooled_sd(treated, control)
        gain = float(np.mean(treated) - np.mean(control))
        if not (gain > 0 and sd > 0):  # one run per arm has no spread (NaN), equal runs 0
            needed = "none: no gain to show" if gain <= 0 else "unknown: no spread measured"
        else:
            needed = str(runs_needed(gain, sd))
        lines.append(f"| `{method}` | {gain:+.1f} | {sd:.1f} | {needed} |")
    return "\n".join(lines)


def pooled_sd(a: list[float], b: list[float]) -> float:
    """The two samples' pooled standard deviation (each about its own mean)."""
    squares = np.var(a, ddof=1) * (len(a) - 1) + np.var(b, ddof=1) * (len(b) - 1)
    return float(np.sqrt(squares / (len(a) + len(b) - 2)))


def report(path: Path, level: float) -> None:
    sections = []
    for plan in REPORT:
        scored = read_sources([RESULTS / s for s in plan.sources])
        rows = compare(scored, list(plan.methods), list(plan.controls), level)
        controls = ", ".join(f"`{c}`" for c in plan.controls)
        sources = ", ".join(f"`{s}`" for s in plan.sources)
        sections += [f"**{plan.title}.** Controls {controls}; scores from {sources}.", ""]
        sections += [markdown(rows, level), ""]
        if plan.plan_runs:
            sections += [
                "Runs per arm an unpaired test needs to show a gain of the size seen here, "
                "80 % of the time (one-sided 0.05; `runs_needed`, the normal approximation, "
                "at the pooled spread of these runs; optimistic, as a gain measured on a few "
                "runs tends to be an overestimate):",
                "",
                planning(scored, list(plan.methods), list(plan.controls)),
                "",
            ]
    header = [
        "Exact permutation tests of each method's runs against the runs without an unlabelled",
        "term (`benchmarks/significance.py`, `omnipq/experiments/stats.py`; what each design",
        "assumes is in the script's docstring). Gain: mean difference in F1 points; p: one-sided,",
        'of "no gain"; bound: the lower confidence bound of the gain; smallest p: the smallest',
        "p-value the design has at all. A design of more than "
        f"{MAX_RELABELLINGS / 1e6:.0f} million relabellings",
        f'is tested on {DRAWS / 1e6:.0f} million drawn at random ("drawn"): its p is then a Monte',
        "Carlo estimate, within about 1e-4 of the exact one, and its smallest p that of the",
        "draws. None is adjusted for the number of tests: with this",
        "many, some p-values below 0.05 are expected by chance alone, even if no method did",
        "anything.",
        "",
        "    .venv/bin/python benchmarks/significance.py --report "
        "benchmarks/results/significance.md",
        "",
        f"{datetime.date.today().isoformat()}, {platform.platform()}, {os.cpu_count()} CPUs "
        "(counting only; no training).",
        "",
    ]
    path.write_text("\n".join(header + sections))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--load",
        type=Path,
        action="append",
        default=[],
        help="a view_f1.py --save file or a grid's semi.json (repeatable)",
    )
    parser.add_argument("--control", action="append", help="a control runs' key (repeatable)")
    parser.add_argument("--method", action="append", help="a tested method's key (repeatable)")
    parser.add_argument("--level", type=float, default=0.95, help="of the lower bound")
    parser.add_argument("--report", type=Path, help="run REPORT and write it here")
    args = parser.parse_args()
    if args.report:
        report(args.report, args.level)
        return
    if not (args.load and args.control and args.method):
        parser.error("give --load, --control and --method, or --report")
    rows = compare(read_sources(args.load), args.method, args.control, args.level)
    print(markdown(rows, args.level))


if __name__ == "__main__":
    main()
