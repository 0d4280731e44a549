"""Does QMT make a model's walls agree with themselves under the paper's transforms?

QMT (Eqs. 1-3) pulls the student's quads on T(X) towards the teacher's quads on X mapped by
T. If the term does what it is built for, a model trained with it should be more
equivariant than one trained without: its predictions on a transformed, re-sampled scan
should land where its predictions on the scan itself, transformed, land. This measures it
for the weights of each cell, on a split of scans, with two transforms per scan drawn as
in training (flip, rotation, scale; Sec. IV-A):

- view A: the scan sampled as at evaluation (FPS seed 0); view B: sampled with another FPS
  seed and transformed by T; one set of weights predicts both;
- ``Eq. 3``: the confidence-weighted consistency of Eq. (3) between the predictions on B
  (as the student) and T(predictions on A) (as the teacher), the quantity QMT minimises,
  here with one set of weights on both sides; ``Eq. 1``: its unweighted mean distance;
- ``self F1``: the protocol's F1 (and the strict one-to-one F1) of the walls kept on B
  scored against T(the walls kept on A) as if they were ground truth: how much of what the
  model finds survives the transform and the re-sampling;
- ``F1 on T(B)``: the protocol's F1 of the walls kept on B against the transformed walls
  (the F1 under the training transforms); ``F1 on A``: the same on view A in the scan's own
  frame, which is the evaluation itself and must equal the cell's recorded F1 on val.

Diagnostic only; the command behind results/equivariance.md is printed there:

    .venv/bin/python benchmarks/equivariance.py --scans pool \
        benchmarks/results/long10_1000_m99/cells/{ablation-ema_control,semi-qmt_gmf}-p0.1-s*
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from omnipq.config import AugmentConfig, JobConfig
from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import sample_scan
from omnipq.data.scan import Scan
from omnipq.data.store import read_folder
from omnipq.evaluation.metric import (
    match_walls,
    match_walls_strict,
    postprocess_quads,
    precision_recall_f1,
)
from omnipq.experiments.grid import cell_model_file
from omnipq.geometry.transforms import apply_to_batch, apply_to_prediction, sample_transform
from omnipq.semi.qmt import consistency_loss
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import split_labelled, validation_scans
from omnipq.training.predict import PREDICT_SEED

# FPS seed of view B (view A uses the evaluation's PREDICT_SEED), and of the transforms.
OTHER_VIEW_SEED = 1
TRANSFORM_SEED = 0
TRANSFORMS_PER_SCAN = 2
BATCH = 4


class Agreement(NamedTuple):
    """Pooled over every (scan, transform) pair of one split.

    Fields:
        eq3: mean confidence-weighted Eq. (3) (B's quads against T(A's)).
        eq1: mean unweighted Eq. (1) distance of every A quad to its nearest-centre B quad.
        self_f1, self_strict_f1: F1 % of B's kept walls against T(A's kept walls).
        f1: F1 % of B's kept walls against the transformed ground-truth walls.
        f1_a: F1 % of A's kept walls against the ground-truth walls, both untransformed.
        kept_a, kept_b: mean kept walls per view.
    """

    eq3: float
    eq1: float
    self_f1: float
    self_strict_f1: float
    f1: float
    f1_a: float
    kept_a: float
    kept_b: float


def split_scans(config: JobConfig, which: str) -> list[Scan]:
    """``val``; ``labelled`` (the labelled training rooms); ``pool`` (the scans the
    unlabelled terms trained on: the unlabelled folder, else the rest of the train split;
    the synthetic rooms keep their walls, so they can be scored)."""
    if which == "val":
        return validation_scans(read_folder(config.data.val).scans, config.data)
    labelled, rest = split_labelled(
        read_folder(config.data.train).scans, config.data.labelled_fraction
    )
    if which == "labelled":
        return validation_scans(labelled, config.data)
    if config.data.unlabelled:
        return validation_scans(read_folder(config.data.unlabelled).scans, config.data)
    return validation_scans(rest, config.data)


def agreement(
    model: torch.nn.Module,
    config: JobConfig,
    scans: list[Scan],
    num_transforms: int,
    other_seed: int = OTHER_VIEW_SEED,
) -> Agreement:
    """The measures of the module doc for one set of weights on ``scans``, each scan with
    ``num_transforms`` transforms (the same ones for every model: a fixed seed); view B is
    sampled with FPS seed ``other_seed``."""
    rng = np.random.default_rng(TRANSFORM_SEED)
    pairs = [
        (scan, sample_transform(rng, config.data.augment))
        for _ in range(num_transforms)
        for scan in scans
    ]
    num_points = config.model.num_points
    eq3 = eq1 = 0.0
    # self tp, self strict tp, #B, #A, tp vs GT, #GT, pairs, tp of A and #A in A's frame
    counts = np.zeros(9)
    for start in range(0, len(pairs), BATCH):
        chunk = pairs[start : start + BATCH]
        transforms = [t for _, t in chunk]
        view_a = collate_scans([sample_scan(s, num_points, PREDICT_SEED) for s, _ in chunk])
        view_b = apply_to_batch(
            transforms,
            collate_scans([sample_scan(s, num_points, other_seed) for s, _ in chunk]),
        )
        with torch.no_grad():
            raw_a = model(view_a.points).final
            pred_a = apply_to_prediction(transforms, raw_a)
            pred_b = model(view_b.points).final
            consistency = consistency_loss(pred_b, pred_a)
        eq3 += float(consistency.total) * len(chunk)
        eq1 += float(consistency.mean_distance) * len(chunk)
        quads_a, quads_b = pred_a.as_quads().numpy(), pred_b.as_quads().numpy()
        own_a = raw_a.as_quads().numpy()
        for b in range(len(chunk)):
            kept_a = postprocess_quads(quads_a[b], config.eval)
            kept_b = postprocess_quads(quads_b[b], config.eval)
            walls = view_b.walls[b][view_b.wall_mask[b]].numpy()
            own_walls = view_a.walls[b][view_a.wall_mask[b]].numpy()
            tolerance = config.eval.corner_tolerance
            # NMS is not invariant under T (its boxes are 0.1 m thick at any scale), so the
            # walls kept on A in its own frame are counted apart.
            own_kept = postprocess_quads(own_a[b], config.eval)
            counts += [
                match_walls(kept_b, kept_a[:, :8], tolerance).sum(),
                match_walls_strict(kept_b, kept_a[:, :8], tolerance).sum(),
                len(kept_b),
                len(kept_a),
                match_walls(kept_b, walls, tolerance).sum(),
                len(walls),
                1,
                match_walls(own_kept, own_walls, tolerance).sum(),
                len(own_kept),
            ]
    self_tp, strict_tp, num_b, num_a, tp, num_gt, num_pairs, tp_a, num_own = counts
    return Agreement(
        eq3=eq3 / num_pairs,
        eq1=eq1 / num_pairs,
        self_f1=100 * precision_recall_f1(self_tp, num_b, num_a)[2],
        self_strict_f1=100 * precision_recall_f1(strict_tp, num_b, num_a)[2],
        f1=100 * precision_recall_f1(tp, num_b, num_gt)[2],
        f1_a=100 * precision_recall_f1(tp_a, num_own, num_gt)[2],
        kept_a=num_a / num_pairs,
        kept_b=num_b / num_pairs,
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "cells", nargs="+", type=Path, help="cell folders with checkpoint.pt or weights.pt"
    )
    parser.add_argument("--scans", choices=("val", "labelled", "pool"), default="val")
    parser.add_argument("--transforms", type=int, default=TRANSFORMS_PER_SCAN)
    parser.add_argument(
        "--view-seed", type=int, default=OTHER_VIEW_SEED, help="the FPS seed of view B"
    )
    parser.add_argument(
        "--no-transform",
        action="store_true",
        help="T = identity: view B differs from A by its FPS seed alone",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"{args.scans} scans, "
        + ("no transform (T = identity). " if args.no_transform else "")
        + f"{args.transforms} transforms each, view B's FPS seed {args.view_seed}. "
        "Eq. 3 and Eq. 1: lower is more equivariant; self F1: higher is."
    )
    print()
    print(
        "| cell | weights | Eq. 3 | Eq. 1 | self F1 | self strict F1 | F1 on T(B) | F1 on A |"
        " kept A / B |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for cell in args.cells:
        checkpoint = cell_model_file(cell)
        kinds = ["student", "teacher"] if checkpoint_has_teacher(checkpoint) else ["student"]
        for weights in kinds:
            model, config = load_model_for_inference(checkpoint, "cpu", weights)
            if args.no_transform:
                still = AugmentConfig(flip=False, rotate=False, scale=False)
                config = replace(config, data=replace(config.data, augment=still))
            scans = split_scans(config, args.scans)
            if not scans:
                raise SystemExit(f"{cell}: its {args.scans} split holds no scan with walls")
            a = agreement(model, config, scans, args.transforms, args.view_seed)
            print(
                f"| {cell.name} | {weights} | {a.eq3:.3f} | {a.eq1:.3f} | {a.self_f1:.1f} | "
                f"{a.self_strict_f1:.1f} | {a.f1:.1f} | {a.f1_a:.1f} | "
                f"{a.kept_a:.1f} / {a.kept_b:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
