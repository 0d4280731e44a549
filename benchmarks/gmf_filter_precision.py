"""Does GMF's mixture keep the teacher quad's wall, and only it?

GMF (Sec. III-B) fits a two-gamma mixture to the hybrid metric of the
``semi.gmf_num_candidates`` points nearest a teacher quad and keeps the points below the
crossing of the two weighted densities; the pseudo-label is re-estimated from them. The
synthetic scans keep their GT walls, so the filter itself can be scored: for ``--num-scans``
scans of a folder (one FPS view each), the teacher's top-scoring quad (the ``best`` pick,
the quad nearest a wall most often, ``pseudo_label_quality.md``) is filtered once for each
``--candidates`` count, and each run reports (medians over the quads):

- the mixture's threshold (hybrid metric units) and how many points it kept;
- precision: the share of kept points on the GT wall nearest the teacher quad (within
  0.1 m of its rectangle), and on any GT wall;
- recall: the share of that wall's points of the view that were kept.

    .venv/bin/python benchmarks/gmf_filter_precision.py \\
        benchmarks/results/omni_1000_eq10/cells/pretrain-supervised-p1-s0/weights.pt \\
        data/experiments/synth-arkit/train --candidates 4096 2048 1024
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import torch

from omnipq.data.batch import collate_scans
from omnipq.data.preprocess import ensure_normals, sample_scan
from omnipq.data.store import read_folder
from omnipq.evaluation.metric import corner_distance_matrix
from omnipq.losses.supervised import seed_to_wall_distance
from omnipq.semi.gmf import filter_quad_points
from omnipq.training.checkpoint import load_model_for_inference
from omnipq.training.step import request_refits

ON_WALL_TOLERANCE = 0.1  # metres: a point this near a GT wall's rectangle lies on it


def wall_distances(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(N, G) distance of each point to each GT wall rectangle (``seed_to_wall_distance``).

    points: (N, 3); walls: (G, 8) ``[c, n, w, h]``.
    """
    as_torch = lambda a: torch.as_tensor(a, dtype=torch.float64)[None]  # noqa: E731
    return seed_to_wall_distance(as_torch(points), as_torch(walls))[0].numpy()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a cell's checkpoint (or weights.pt)")
    parser.add_argument("folder", help="a folder of scans with GT walls")
    parser.add_argument("--candidates", type=int, nargs="+", default=[4096, 1024])
    parser.add_argument("--num-scans", type=int, default=64)
    parser.add_argument(
        "--fraction", type=float, default=0.0, help="labelled share of the sorted ids to skip"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--weights", default="student", choices=("teacher", "student"), help="which to use"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    model, config = load_model_for_inference(args.checkpoint, "cpu", args.weights)
    scans = sorted(read_folder(args.folder).scans, key=lambda s: s.scan_id)
    scans = scans[int(len(scans) * args.fraction) :][: args.num_scans]
    rng = np.random.default_rng(args.seed)
    # Per candidate count: (threshold, kept, precision on the wall, on any wall, recall).
    rows: dict[int, list[tuple[float, int, float, float, float]]] = {n: [] for n in args.candidates}
    for i, scan in enumerate(scans):
        walls = np.asarray(scan.walls, dtype=np.float64)
        view = sample_scan(
            ensure_normals(scan.with_(walls=None)), config.model.num_points, args.seed + i
        )
        batch = collate_scans([view])
        with torch.no_grad():
            pred = model(batch.points).final
        requests = request_refits(pred, batch, 0, config.semi.gmf_min_score, rng, "best")
        if not requests:
            continue
        (request,) = requests
        wall = int(np.argmin(corner_distance_matrix(request.quad[None], walls)[0]))
        points = torch.from_numpy(request.points)[None].float()  # (1, N, 3)
        normals = torch.from_numpy(request.normals)[None].float()
        quad = torch.from_numpy(np.asarray(request.quad, np.float32))[None]  # (1, 8)
        own_all = wall_distances(request.points, walls)[:, wall] <= ON_WALL_TOLERANCE
        for count in args.candidates:
            semi = replace(config.semi, gmf_filter="mixture", gmf_num_candidates=count)
            kept = filter_quad_points(points, normals, None, quad, semi)
            keep = kept.keep[0].numpy()
            candidates = kept.points[0].numpy()
            near = wall_distances(candidates, walls) <= ON_WALL_TOLERANCE  # (K, G)
            own, anywall = near[:, wall], near.any(1)
            num_kept = int(keep.sum())
            rows[count].append(
                (
                    float(kept.threshold[0]),
                    num_kept,
                    float(own[keep].mean()) if num_kept else 0.0,
                    float(anywall[keep].mean()) if num_kept else 0.0,
                    float((own & keep).sum() / max(1, own_all.sum())),
                )
            )

    print(
        f"`{args.checkpoint}` ({args.weights}) on `{args.folder}`: the best quad of "
        f"{len(scans)} scans, one {config.model.num_points}-point view each; medians"
    )
    print()
    print(
        "| candidates | quads | threshold | kept points | kept on the quad's wall "
        "| kept on any wall | the wall's points kept |"
    )
    print("|---|---|---|---|---|---|---|")
    for count, values in rows.items():
        a = np.asarray(values, dtype=np.float64).reshape(-1, 5)
        med = np.median(a, axis=0) if len(a) else np.full(5, np.nan)
        print(
            f"| {count} | {len(a)} | {med[0]:.3f} | {med[1]:.0f} | {100 * med[2]:.0f} % "
            f"| {100 * med[3]:.0f} % | {100 * med[4]:.0f} % |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
