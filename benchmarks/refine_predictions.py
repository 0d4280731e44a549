"""Can a scan's own points fix the ends of predicted walls? A test-time refinement trial.

The trained models place walls with the right orientation but their ends off along the
wall (benchmarks/results/recipes.md), while the points that show where a wall ends are in
the scan. This scores a checkpoint on a labelled folder three ways, side by side:
- ``model``: the predictions as they are (what ``omnipq eval`` prints);
- ``gmf``: every kept prediction replaced by the Gamma Mixture Filtering re-estimate of
  Sec. III-B (the pseudo-label rule: mean, mean normal, quantile sizes), iterated;
- ``extent``: the same kept points, but the wall spans their robust extent (the 2nd to 98th
  percentile along the wall and in z), iterated, so a quad grows along its own wall.

    python benchmarks/refine_predictions.py CHECKPOINT data/demo/val --iterations 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch

from omnipq.data.store import read_folder
from omnipq.evaluation.metric import evaluate_layouts, postprocess_quads
from omnipq.semi.gmf import (
    _horizontal_axis,
    _nearest_candidates,
    fit_gamma_mixture,
    hybrid_point_quad_metric,
    mixture_keep_mask,
    mixture_threshold,
    refine_quads_from_points,
)
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import validation_scans
from omnipq.training.predict import predict_raw


def kept_points(points, normals, quads, num_candidates):
    """(N, 3), (N, 3), (P, 8) -> the GMF candidates and keep mask of every quad."""
    m = quads.shape[0]
    pts = points[None].expand(m, -1, -1)
    nrm = normals[None].expand(m, -1, -1)
    sign = torch.where((nrm * quads[:, None, 3:6]).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    nrm = nrm * sign
    metric = hybrid_point_quad_metric(pts, nrm, quads)
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    metric, pts, nrm, mask = _nearest_candidates(metric, pts, nrm, mask, num_candidates)
    fit = fit_gamma_mixture(metric.total, mask)
    keep = mixture_keep_mask(fit, metric.total, mask, mixture_threshold(fit)) & fit.valid[:, None]
    return pts, nrm, keep


def extent_quads(pts, nrm, keep, quads, low=0.02, high=0.98):
    """Quads spanning the robust extent of their kept points.  -> (P, 8)."""
    out = quads.clone()
    for i in range(quads.shape[0]):
        k = keep[i]
        if k.sum() < 20:
            continue
        p, n = pts[i][k].double(), nrm[i][k].double()
        normal = n.sum(0)
        normal[2] = 0
        if normal.norm() < 1e-9:
            continue
        normal = normal / normal.norm()
        tangent = _horizontal_axis(normal)
        along = p @ tangent
        z = p[:, 2]
        a0, a1 = torch.quantile(along, low), torch.quantile(along, high)
        z0, z1 = torch.quantile(z, low), torch.quantile(z, high)
        across = (p @ normal).median()
        center = normal * across + tangent * (a0 + a1) / 2
        center[2] = (z0 + z1) / 2
        out[i] = torch.cat([center, normal, torch.stack([a1 - a0, z1 - z0])]).float()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("data")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--num-scans", type=int, default=0)
    parser.add_argument("--low", type=float, default=0.02, help="extent: lower percentile")
    parser.add_argument("--high", type=float, default=0.98, help="extent: upper percentile")
    args = parser.parse_args()

    weights = "teacher" if checkpoint_has_teacher(args.checkpoint) else "student"
    model, config = load_model_for_inference(args.checkpoint, "cpu", weights)
    scans = validation_scans(read_folder(args.data).scans, config.data)
    if args.num_scans:
        scans = scans[: args.num_scans]
    raw = predict_raw(model, scans, config.model)
    gt = {s.scan_id: s.walls for s in scans}
    variants = {"model": {}, "gmf": {}, "extent": {}}
    generator = torch.Generator().manual_seed(0)
    for scan in scans:
        kept = postprocess_quads(raw[scan.scan_id], config.eval)
        variants["model"][scan.scan_id] = kept
        points = torch.from_numpy(scan.points).float()
        normals = torch.from_numpy(scan.normals).float()
        for name in ("gmf", "extent"):
            quads = torch.from_numpy(kept[:, :8].copy()).float()
            for _ in range(args.iterations if len(quads) else 0):
                pts, nrm, keep = kept_points(points, normals, quads, config.semi.gmf_num_candidates)
                if name == "gmf":
                    refined = refine_quads_from_points(
                        pts, nrm, keep, quads, config.semi.gmf_num_size_samples, generator
                    )
                    valid = keep.sum(1) >= config.semi.gmf_min_points
                    quads = torch.where(valid[:, None], refined, quads)
                else:
                    quads = extent_quads(pts, nrm, keep, quads, args.low, args.high)
            variants[name][scan.scan_id] = np.concatenate([quads.numpy(), kept[:, 8:9]], axis=1)
    rows = {}
    for name, predictions in variants.items():
        result = evaluate_layouts(predictions, gt, config.eval)
        rows[name] = {
            k: v
            for k, v in dataclasses.asdict(result).items()
            if k in ("precision", "recall", "f1", "strict_f1", "num_pred", "tp")
        }
    print(json.dumps({"checkpoint": args.checkpoint, **vars(args), **rows}))


if __name__ == "__main__":
    main()
