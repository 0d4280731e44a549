"""Do a model's quadness scores rank its true walls above its false positives?

The standard protocol keeps every quad scoring above 0.5 after NMS. On the arkit-like rooms
every omni model keeps 50-53 quads per room for 7.45 walls (long10_analysis.md), so
precision is what holds its F1 down. This scores each cell's teacher (or student) once on
its own val split and applies the protocol at a range of score thresholds: if precision
rises with the threshold while recall holds, the scores rank the false positives low and
only their level is off in the new domain; if both fall together, the scores do not tell
a wall from a false positive there. Diagnostic only: every reported F1 uses the
protocol's 0.5.

    .venv/bin/python benchmarks/score_threshold.py \
        benchmarks/results/omni_1000_cand1024/cells/omni-qmt_gmf-p1-s*

(the command behind results/score_threshold.md is printed there).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from omnipq.data.store import read_folder
from omnipq.evaluation.metric import evaluate_layouts
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import validation_scans
from omnipq.training.predict import predict_raw

THRESHOLDS = (0.5, 0.7, 0.9, 0.95, 0.98, 0.99)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("cells", nargs="+", type=Path, help="cell folders with checkpoint.pt")
    parser.add_argument("--weights", default="teacher", choices=("teacher", "student"))
    parser.add_argument("--thresholds", type=float, nargs="+", default=THRESHOLDS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        "| cell | threshold | P | R | F1 | strict R | strict F1 | predictions / scan |\n"
        "|---|---|---|---|---|---|---|---|"
    )
    for cell in args.cells:
        checkpoint = cell / "checkpoint.pt"
        weights = args.weights if checkpoint_has_teacher(checkpoint) else "student"
        model, config = load_model_for_inference(checkpoint, "cpu", weights)
        scans = validation_scans(read_folder(config.data.val).scans, config.data)
        raw = predict_raw(model, scans, config.model)
        truth = {s.scan_id: s.walls for s in scans}
        for threshold in args.thresholds:
            eval_config = dataclasses.replace(config.eval, score_threshold=threshold)
            r = evaluate_layouts(raw, truth, eval_config)
            print(
                f"| {cell.name} ({weights}) | {threshold:g} | {100 * r.precision:.1f} | "
                f"{100 * r.recall:.1f} | {100 * r.f1:.1f} | {100 * r.strict_recall:.1f} | "
                f"{100 * r.strict_f1:.1f} | {r.num_pred / r.num_scans:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
