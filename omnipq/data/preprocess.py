"""Sampling a scan to the model's input size, student/teacher views, normals on demand.

The two views of Quad Mean Teacher (Sec. III-A) differ first of all by two independent
farthest-point subsamples (the paper's "invariant transformation"); the equivariant flip /
rotate / scale part lives in :mod:`omnipq.geometry.transforms` (:func:`transform_scan`).
"""

from __future__ import annotations

import numpy as np

from omnipq.data.pointcloud import estimate_normals, open3d
from omnipq.data.scan import Scan
from omnipq.geometry.transforms import SceneTransform


def fps_start_index(num_points: int, seed: int) -> int:
    """The random FPS start point a seed selects."""
    return int(np.random.default_rng(seed).integers(num_points))


def farthest_point_indices(
    points: np.ndarray, k: int, seed: int, start_index: int | None = None
) -> np.ndarray:
    """Seeded farthest-point sampling.

    Args:
        points: (N, 3).
        k: number of samples.
        seed: picks the start point (:func:`fps_start_index`) unless ``start_index`` is given.
    Returns:
        (k,) int64 indices into ``points``. For k <= N: k distinct indices in ascending order
        (open3d returns the selection as a mask, so the greedy order is not kept). For k > N:
        every index once, then repeats drawn with the seed (the input is shorter than the
        model's size). A scan with fewer distinct positions than k (duplicated points, as
        some exporters write): every distinct position, then the other indices drawn with
        the seed, so the view still has k points.
    """
    n = int(points.shape[0])
    if n == 0 or k <= 0:
        raise ValueError(f"farthest_point_indices: need N > 0 and k > 0, got N={n}, k={k}")
    if k >= n:
        extra = np.random.default_rng(seed).integers(n, size=k - n)
        return np.concatenate([np.arange(n), extra]).astype(np.int64)
    start = fps_start_index(n, seed) if start_index is None else int(start_index)
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    # open3d's C++ FPS takes a start index (0.18+) but returns points, not indices: carry
    # each point's index through as its colour (float64, exact for any N < 2**53).
    index = np.repeat(np.arange(n, dtype=np.float64)[:, None], 3, axis=1)
    cloud.colors = o3d.utility.Vector3dVector(index)
    picked = cloud.farthest_point_down_sample(k, start)
    indices = np.asarray(picked.colors)[:, 0].astype(np.int64)
    if len(indices) < k:  # open3d stops once every distinct position is taken
        rest = np.setdiff1d(np.arange(n), indices)
        fill = np.random.default_rng(seed).choice(rest, size=k - len(indices), replace=False)
        indices = np.sort(np.concatenate([indices, fill]))
    return indices


def select_points(scan: Scan, indices: np.ndarray) -> Scan:
    """The scan with points, colours and normals taken at ``indices`` (K,); walls unchanged."""
    take = lambda a: None if a is None else a[indices]  # noqa: E731
    return scan.with_(
        points=scan.points[indices], colors=take(scan.colors), normals=take(scan.normals)
    )


def sample_scan(scan: Scan, num_points: int, seed: int) -> Scan:
    """FPS-subsample a scan to ``num_points`` (padding by repetition when it is smaller)."""
    return select_points(scan, farthest_point_indices(scan.points, num_points, seed))


def prepare_views(scan: Scan, num_points: int, seed: int) -> tuple[Scan, Scan]:
    """(student view, teacher view): two FPS subsamples from two distinct start points.

    The student view is ``sample_scan(scan, num_points, seed)``, the sample a run without a
    teacher takes with the same seed, so a labelled scan's student input does not depend on
    whether the method also draws a teacher view: a baseline and a teacher method on one seed
    train on the same labelled samples. The teacher's seed is derived from ``seed``.
    """
    n = scan.num_points
    teacher_seed = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
    start = fps_start_index(n, seed)
    # Any other point: an offset in [1, n - 1] from the student's start (the same one when n = 1).
    other = (start + 1 + fps_start_index(n - 1, teacher_seed)) % n if n > 1 else start
    teacher = farthest_point_indices(scan.points, num_points, teacher_seed, other)
    return sample_scan(scan, num_points, seed), select_points(scan, teacher)


def ensure_normals(scan: Scan, k: int = 30) -> Scan:
    """The scan with interior-facing normals, estimated once if it has none."""
    if scan.normals is not None:
        return scan
    return scan.with_(normals=estimate_normals(scan.points, k=k))


def transform_scan(scan: Scan, transform: SceneTransform) -> Scan:
    """Apply a scene transform to a scan's points, normals and walls."""
    apply = lambda f, a: None if a is None else f(a)  # noqa: E731
    return scan.with_(
        points=transform.apply_points(scan.points),
        normals=apply(transform.apply_normals, scan.normals),
        walls=apply(transform.apply_quads, scan.walls),
    )
