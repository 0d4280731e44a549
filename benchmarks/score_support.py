"""Do a kept quad's supporting points tell a wall from a false positive better than its score?

On the arkit-like rooms every omni model keeps about 50 quads per room for 7.45 walls after
NMS (precision 7.5-9.6 %), and its quadness scores are saturated there (score_threshold.md).
This measures, for every quad a cell's model keeps on its own val split (score > 0.5, then
NMS), whether it matches a wall (all four corners within the protocol's 0.4 m) and three
measures of the points behind it, in the 4096-point view the model saw; an unmatched quad
is "on a wall's plane" when its centre lies within 0.15 m of a wall's plane and inside its
width, with its normal within 15 degrees of the wall's (the wrong extent on a real wall),
else "off every wall":

- ``score``: the model's quadness;
- ``density``: points within 0.1 m of the quad's plane, inside its extent, with a normal
  within 30 degrees of the quad's, per square metre of the quad;
- ``coverage``: the share of 0.4 m x 0.4 m cells of the quad's face holding such a point
  (omnipq.semi.support.quad_point_coverage, what semi.support_weight trains on);
- ``gmf``: the points GMF's mixture filter keeps (1024 candidates) per square metre.

It prints the AUC of each measure for "matches a wall" (0.5: no better than chance) and the
F1 of the protocol when quads whose coverage is below a threshold are also dropped: what a
score trained on the unlabelled scans' own points could at most buy. Diagnostic only.

    .venv/bin/python benchmarks/score_support.py \
        benchmarks/results/omni_1000_eq10/cells/omni-*-p1-s*

(the command behind results/score_support.md is printed there).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from omnipq.config import JobConfig, SemiConfig
from omnipq.data.preprocess import ensure_normals
from omnipq.data.scan import Scan
from omnipq.data.store import read_folder
from omnipq.evaluation.metric import (
    match_walls,
    match_walls_strict,
    postprocess_quads,
    precision_recall_f1,
)
from omnipq.experiments.grid import cell_model_file
from omnipq.semi.gmf import filter_quad_points
from omnipq.semi.support import quad_point_support
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import split_labelled, validation_scans
from omnipq.training.predict import predict_views

COVERAGE_THRESHOLDS = (0.0, 0.2, 0.4, 0.6, 0.8)
GMF_FILTER = SemiConfig(gmf_num_candidates=1024)


def support_measures(points: np.ndarray, normals: np.ndarray, quads: np.ndarray):
    """(N, 3) points, (N, 3) normals, (P, >=8) quads -> (density, coverage, gmf), (P,) each."""
    if len(quads) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    quads_t = torch.from_numpy(np.ascontiguousarray(quads[:, :8])).double()
    pts = torch.from_numpy(points).double()[None].expand(len(quads), -1, -1)
    nrm = torch.from_numpy(normals).double()[None].expand(len(quads), -1, -1)
    support = quad_point_support(pts[:1], nrm[:1], quads_t[None])
    area = (quads_t[:, 6] * quads_t[:, 7]).clamp(min=1e-3)
    density = support.supports[0].sum(1) / area
    coverage = support.coverage[0]
    kept = filter_quad_points(pts.float(), nrm.float(), None, quads_t.float(), GMF_FILTER)
    gmf = kept.keep.sum(1).double() / area
    return density.numpy(), coverage.numpy(), gmf.numpy()


def on_a_wall_plane(quads: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(P, >=8) quads, (G, 8) walls -> (P,) bool: the quad's centre lies within 0.15 m of a
    wall's plane and inside its width, its normal within 15 degrees of the wall's."""
    if len(quads) == 0:
        return np.zeros(0, dtype=bool)
    normal = walls[:, 3:6] / np.linalg.norm(walls[:, 3:6], axis=1, keepdims=True)  # (G, 3)
    axis = np.stack([normal[:, 1], -normal[:, 0], np.zeros(len(walls))], axis=1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    offset = quads[:, None, 0:3] - walls[None, :, 0:3]  # (P, G, 3)
    across = np.abs((offset * normal).sum(-1))
    along = np.abs((offset * axis).sum(-1)) - walls[None, :, 6] / 2
    quad_normal = quads[:, 3:6] / np.linalg.norm(quads[:, 3:6], axis=1, keepdims=True)
    cos = np.abs(quad_normal @ normal.T)
    return ((across < 0.15) & (along < 0) & (cos > np.cos(np.radians(15.0)))).any(axis=1)


def auc(values: np.ndarray, positive: np.ndarray) -> float:
    """Mann-Whitney AUC of ``values`` for ``positive`` (ties count half)."""
    pos, neg = values[positive], values[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def scored_scans(config: JobConfig, which: str, folder: str | None) -> list[Scan]:
    """The labelled scans a cell is scored on: ``val`` (its val split, or ``folder``) or
    ``labelled`` (the labelled share of its training rooms, all a user has walls for)."""
    if which == "labelled":
        labelled, _ = split_labelled(
            read_folder(config.data.train).scans, config.data.labelled_fraction
        )
        return validation_scans(labelled, config.data)
    return validation_scans(read_folder(folder or config.data.val).scans, config.data)


def score_cell(
    cell: Path, which: str, folder: str | None, thresholds: list[float], weights: str = "auto"
) -> str:
    """One table row: the kinds of kept quads, the AUCs, the F1 at each coverage threshold.

    ``weights``: ``auto`` scores the teacher where the checkpoint has one (what every
    reported F1 scores), ``student`` the student (an EMA control's student is the
    supervised baseline)."""
    checkpoint = cell_model_file(cell)
    if weights == "auto":
        weights = "teacher" if checkpoint_has_teacher(checkpoint) else "student"
    model, config = load_model_for_inference(checkpoint, "cpu", weights)
    scans = scored_scans(config, which, folder)
    views = predict_views(model, scans, config.model)
    rows, num_gt = [], 0
    counts = {t: [0, 0, 0] for t in thresholds}  # tp, strict tp, predictions
    for scan in scans:
        raw, view = views[scan.scan_id]
        view = ensure_normals(view)
        kept = postprocess_quads(raw, config.eval)
        tp = match_walls(kept, scan.walls, config.eval.corner_tolerance)
        density, coverage, gmf = support_measures(view.points, view.normals, kept)
        plane = on_a_wall_plane(kept, scan.walls) & ~tp
        rows.append(np.stack([kept[:, 8], density, coverage, gmf, tp, plane], axis=1))
        num_gt += len(scan.walls)
        for t in thresholds:
            # The threshold drops quads after the protocol's NMS; a recall a stricter NMS
            # would recover is not counted.
            keep = coverage >= t
            counts[t][0] += int(tp[keep].sum())
            counts[t][1] += int(match_walls_strict(kept[keep], scan.walls).sum())
            counts[t][2] += int(keep.sum())
    table = np.concatenate(rows)
    positive = table[:, 4] > 0
    aucs = [auc(table[:, k], positive) for k in range(4)]
    f1s = [100 * precision_recall_f1(tp, n, num_gt)[2] for tp, _, n in counts.values()]
    strict = [100 * precision_recall_f1(tp, n, num_gt)[2] for _, tp, n in counts.values()]
    best = int(np.argmax(f1s))  # the first of equals: the loosest filter
    return (
        f"| {cell.name} ({weights}) | {len(table) / len(scans):.1f} | "
        f"{100 * positive.mean():.1f} % | {100 * table[:, 5].mean():.1f} % | "
        f"{100 * (1 - positive.mean() - table[:, 5].mean()):.1f} % | "
        + " | ".join(f"{a:.2f}" for a in aucs)
        + " | "
        + " / ".join(f"{f:.1f}" for f in f1s)
        + " | "
        + " / ".join(f"{f:.1f}" for f in strict)
        + f" | {thresholds[best]:g} ({f1s[best]:.1f}) |"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "cells", nargs="+", type=Path, help="cell folders with checkpoint.pt or weights.pt"
    )
    parser.add_argument(
        "--scans",
        choices=("val", "labelled"),
        default="val",
        help="score on the val split, or on the cell's labelled training rooms",
    )
    parser.add_argument("--val", default=None, help="a labelled folder instead of the val split")
    parser.add_argument("--thresholds", type=float, nargs="+", default=list(COVERAGE_THRESHOLDS))
    parser.add_argument(
        "--weights",
        choices=("auto", "student", "teacher"),
        default="auto",
        help="auto: the teacher where the checkpoint has one",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        "| cell | kept / scan | on a wall | on a wall's plane, not matched | off every wall |"
        " AUC score | AUC density | AUC coverage | AUC gmf | F1 at coverage >= "
        + " / ".join(f"{t:g}" for t in args.thresholds)
        + " | strict F1, the same | best coverage (F1) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for cell in args.cells:
        print(score_cell(cell, args.scans, args.val, args.thresholds, args.weights), flush=True)


if __name__ == "__main__":
    main()
