"""How much of a cell's F1 is its one evaluation view?

The protocol scores every val room on one FPS sample of it (seed PREDICT_SEED), so each
cell's F1 carries the luck of that sample on top of its training's. This scores each
cell's weights on V samples (FPS seeds 0 .. V-1, seed 0 being the protocol's) and prints
the F1 of each and their mean. With ``--reference``, it also pairs every other set of
weights with the reference by seed, on the protocol's view and on the mean over views:
if a difference is the training's, it survives the averaging; if it is one sample's, it
does not.

Weights: a teacher method's cell is scored with its teacher (the grid's number) and its
student; the EMA control's student is the supervised baseline. A key names the grid, the
cell without its seed and the weights, e.g. ``joint10_2000/ablation-ema_control-p0.1:student``.

A cell whose checkpoint is gone (checkpoints are not committed) can still be listed with
``--recorded CELL``: its teacher's and student's scores as the run recorded them
(``result.json``, ``student_eval.json``), on the protocol's view only. Such a record has
no mean over views; the pairing's view-mean column leaves it out.

Diagnostic only; the command behind results/view_f1.md is printed there:

    .venv/bin/python benchmarks/view_f1.py --views 4 \
        --reference joint10_2000/ablation-ema_control-p0.1:student \
        benchmarks/results/joint10_2000/cells/* benchmarks/results/joint10_2000_zero/cells/*
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from omnipq.config import DataConfig
from omnipq.data.store import read_folder
from omnipq.experiments.grid import cell_model_file
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import validation_scans
from omnipq.training.predict import evaluate_model

CELL_NAME = re.compile(r"^(?P<variant>.+)-s(?P<seed>\d+)$")


class Scored(NamedTuple):
    """One set of weights of one cell: ``f1`` in %, one entry per FPS view seed 0 .. V-1."""

    key: str  # grid/cell-without-seed:weights
    seed: int
    f1: tuple[float, ...]  # one entry: the protocol's view only (a recorded score)


def cell_key(cell: Path, weights: str) -> tuple[str, int]:
    """``<results>/<grid>/cells/<variant>-s<seed>`` -> (``<grid>/<variant>:<weights>``, seed)."""
    match = CELL_NAME.match(cell.name)
    if match is None:
        raise ValueError(f"{cell}: not a cell folder name (<variant>-s<seed>)")
    return f"{cell.parent.parent.name}/{match['variant']}:{weights}", int(match["seed"])


def paired(scored: list[Scored], reference: str) -> dict[str, dict[int, tuple[float, float]]]:
    """key -> seed -> (difference on view 0, difference on the mean over views), in F1
    points, for every key but ``reference`` against the reference of the same seed; the
    second is NaN unless both were scored on the same several views."""
    base = {s.seed: s.f1 for s in scored if s.key == reference}
    if not base:
        raise ValueError(f"no cell scored as the reference {reference!r}")
    out: dict[str, dict[int, tuple[float, float]]] = {}
    for s in scored:
        if s.key == reference or s.seed not in base:
            continue
        ref = base[s.seed]
        both_viewed = len(s.f1) == len(ref) > 1
        out.setdefault(s.key, {})[s.seed] = (
            s.f1[0] - ref[0],
            float(np.mean(s.f1)) - float(np.mean(ref)) if both_viewed else float("nan"),
        )
    return out


def save_scores(path: Path, scored: list[Scored]) -> None:
    path.write_text(json.dumps([s._asdict() for s in scored], indent=1) + "\n")


def load_scores(path: Path) -> list[Scored]:
    return [Scored(r["key"], int(r["seed"]), tuple(r["f1"])) for r in json.loads(path.read_text())]


def signed(difference: float) -> str:
    return "n/a" if np.isnan(difference) else f"{difference:+.1f}"


def mean_and_spread(differences: list[float]) -> str:
    """``+m.m (s.d. s.s)`` over the seeds that have a difference (not NaN), the sample s.d.;
    one seed has no spread."""
    differences = [d for d in differences if not np.isnan(d)]
    if not differences:
        return "n/a"
    if len(differences) == 1:
        return f"{differences[0]:+.1f}"
    return f"{np.mean(differences):+.1f} (s.d. {np.std(differences, ddof=1):.1f})"


@functools.cache
def val_scans(data: DataConfig) -> tuple:
    """The val split of ``data``, read once per data section (every cell of a grid shares it)."""
    return tuple(validation_scans(read_folder(data.val).scans, data))


def score_cell(cell: Path, views: int) -> list[Scored]:
    checkpoint = cell_model_file(cell)
    kinds = ["student", "teacher"] if checkpoint_has_teacher(checkpoint) else ["student"]
    out = []
    for weights in kinds:
        model, config = load_model_for_inference(checkpoint, "cpu", weights)
        scans = val_scans(config.data)
        f1 = tuple(
            100 * evaluate_model(model, scans, config.model, config.eval, view_seed=v).f1
            for v in range(views)
        )
        out.append(Scored(*cell_key(cell, weights), f1))
    return out


def recorded_scores(cell: Path) -> list[Scored]:
    """A finished cell's scores as its run recorded them, on the protocol's view only:
    the weights its ``result.json`` evaluated and, for a teacher method, the student's
    ``student_eval.json``."""
    summary = json.loads((cell / "result.json").read_text())["summary"]
    out = [Scored(*cell_key(cell, summary["eval_weights"]), (100 * summary["final_eval"]["f1"],))]
    student = cell / "student_eval.json"
    if summary["eval_weights"] == "teacher" and student.is_file():
        f1 = json.loads(student.read_text())["f1"]
        out.append(Scored(*cell_key(cell, "student"), (100 * f1,)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("cells", nargs="*", type=Path, help="cell folders with a checkpoint")
    parser.add_argument("--views", type=int, default=4, help="FPS view seeds 0 .. V-1")
    parser.add_argument("--reference", default="", help="the key every other is paired with")
    parser.add_argument(
        "--load",
        type=Path,
        action="append",
        default=[],
        help="scores written earlier with --save, listed and paired too (repeatable)",
    )
    parser.add_argument(
        "--recorded",
        type=Path,
        action="append",
        default=[],
        help="a finished cell without its checkpoint: its recorded protocol-view scores",
    )
    parser.add_argument("--save", type=Path, help="write every score listed here as JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"F1 % on the val split, each room scored on FPS view seeds 0 .. {args.views - 1}")
    print("(seed 0 is the protocol's view).")
    print()
    header = " | ".join(f"view {v}" for v in range(args.views))
    print(f"| weights | seed | {header} | mean | s.d. over views |")
    print("|---|---|" + "---|" * args.views + "---|---|")
    earlier = [s for path in args.load for s in load_scores(path)]
    earlier += [s for cell in args.recorded for s in recorded_scores(cell)]
    scored = []
    new = (s for cell in sorted(args.cells) for s in score_cell(cell, args.views))
    for s in itertools.chain(earlier, new):  # new cells are printed as they are scored
        if len(s.f1) not in (1, args.views):
            raise SystemExit(f"{s.key} seed {s.seed}: {len(s.f1)} views, not {args.views}")
        scored.append(s)
        cells = " | ".join(f"{f:.1f}" for f in s.f1) + " | " * (args.views - len(s.f1))
        spread = f"{np.mean(s.f1):.1f} | {np.std(s.f1):.1f}" if len(s.f1) > 1 else "|"
        print(f"| {s.key} | {s.seed} | {cells} | {spread} |", flush=True)
    if args.save is not None:
        save_scores(args.save, scored)
    if not args.reference:
        return
    print()
    print(f"Paired by seed against {args.reference}, in F1 points: on the protocol's view")
    print("(view 0) and on the mean over views; the mean over seeds and its s.d.")
    print()
    print("| weights | per seed, view 0 | per seed, mean of views | mean, view 0 | mean, views |")
    print("|---|---|---|---|---|")
    for key, by_seed in sorted(paired(scored, args.reference).items()):
        seeds = sorted(by_seed)
        first = [by_seed[s][0] for s in seeds]
        averaged = [by_seed[s][1] for s in seeds]
        print(
            f"| {key} | {' / '.join(signed(d) for d in first)} | "
            f"{' / '.join(signed(d) for d in averaged)} | "
            f"{mean_and_spread(first)} | {mean_and_spread(averaged)} |"
        )


if __name__ == "__main__":
    main()
