"""How many neighbours should the point normals GMF reads be estimated from?

GMF's hybrid metric (Eqs. 4-7) compares each point's normal with the teacher quad's, so
noisy normals blur the two populations the mixture separates. omnipq estimates normals by
a PCA fit over the k nearest neighbours (``omnipq.data.pointcloud.estimate_normals``,
open3d); the reference code precomputed them with k = 100. This scores k on the real
ScanNet scans of ``../shared/data/scannet_sample``, whose annotators labelled every wall
point with a wall instance:

- the reference normal of a point is that of the least-squares plane (float64 SVD) of its
  wall instance; only planar, vertical instances count (RMS residual under
  ``--max-rms`` metres, |n_z| < 0.2, at least 500 points), and only their points within
  ``INLIER_M`` of the plane, so clutter labelled wall does not score;
- the error is the unsigned angle between the estimated normal and the plane's;
- scans are scored as stored (50,000 points, the Ray path estimates there) and presampled
  to ``--presample`` points (the local mode's ``data.presample_points``): a fixed k covers
  a patch about sqrt(50000 / 16384) = 1.7 times wider on the presampled scan.

    .venv/bin/python benchmarks/normal_quality.py ../shared/data/scannet_sample
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from omnipq.data.pointcloud import estimate_normals
from omnipq.data.scannet import (
    WALL_MAX_ABS_NZ,
    load_votenet_scan,
    plane_normal,
    scan_ids_in_folder,
    wall_point_mask,
)
from omnipq.training.data import presample_indices

INLIER_M = 0.02  # metres: a point this near its instance's plane is scored
MIN_INSTANCE_POINTS = 500


def planar_wall_reference(
    points: np.ndarray, instance: np.ndarray, wall: np.ndarray, max_rms: float
) -> tuple[np.ndarray, np.ndarray]:
    """Reference normals of the points on planar wall instances.

    Args:
        points: (N, 3); instance: (N,) instance ids; wall: (N,) bool wall label.
    Returns:
        (M,) int indices of the scored points and (M, 3) float64 unit plane normals.
    """
    indices, normals = [], []
    for label in np.unique(instance[wall]):
        members = np.flatnonzero(wall & (instance == label))
        if len(members) < MIN_INSTANCE_POINTS:
            continue
        xyz = points[members].astype(np.float64)
        normal = plane_normal(xyz)
        offset = (xyz - xyz.mean(axis=0)) @ normal
        if abs(normal[2]) >= WALL_MAX_ABS_NZ or np.sqrt(np.mean(offset**2)) >= max_rms:
            continue
        inliers = np.abs(offset) < INLIER_M
        indices.append(members[inliers])
        normals.append(np.repeat(normal[None], inliers.sum(), axis=0))
    if not indices:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(indices), np.concatenate(normals)


def angle_errors_deg(estimated: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(M, 3), (M, 3) -> (M,) unsigned angle in degrees (a normal's sign is its orientation)."""
    cos = np.abs(np.einsum("mc,mc->m", estimated.astype(np.float64), reference))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a VoteNet-layout ScanNet folder")
    parser.add_argument("--neighbours", type=int, nargs="+", default=[10, 20, 30, 50, 100])
    parser.add_argument("--presample", type=int, default=16384)
    parser.add_argument("--max-rms", type=float, default=0.03)
    args = parser.parse_args()

    scan_ids = scan_ids_in_folder(args.folder)
    densities = {"as stored": 0, f"presampled to {args.presample}": args.presample}
    errors: dict[tuple[str, int], list[np.ndarray]] = {}
    counts = {name: 0 for name in densities}
    for scan_id in scan_ids:
        full = load_votenet_scan(args.folder, scan_id)
        wall = wall_point_mask(args.folder, scan_id)
        instance = np.load(args.folder / f"{scan_id}_ins_label.npy", allow_pickle=False)
        for name, size in densities.items():
            # The local loader's presampled subset, with its points' labels.
            keep = presample_indices(scan_id, full.num_points, size)
            points = full.points[keep]
            where, reference = planar_wall_reference(
                points, instance[keep], wall[keep], args.max_rms
            )
            counts[name] += len(where)
            for k in args.neighbours:
                estimated = estimate_normals(points, k=k)[where]
                errors.setdefault((name, k), []).append(angle_errors_deg(estimated, reference))

    print(
        f"`{args.folder}`: {len(scan_ids)} real ScanNet scans, points on planar wall "
        f"instances (plane RMS < {100 * args.max_rms:.0f} cm, within {100 * INLIER_M:.0f} cm "
        "of it); unsigned angle to the instance plane's normal"
    )
    print()
    print("| points per scan | k | scored points | median error | 90th percentile | within 10° |")
    print("|---|---|---|---|---|---|")
    for (name, k), parts in errors.items():
        e = np.concatenate(parts)
        print(
            f"| {name} | {k} | {counts[name]} | {np.median(e):.1f}° "
            f"| {np.percentile(e, 90):.1f}° | {100 * np.mean(e < 10):.0f} % |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
