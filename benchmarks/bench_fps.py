"""Seeded farthest-point sampling: open3d's C++ FPS (``farthest_point_indices``) vs a
float64 numpy greedy FPS, side by side on a real ScanNet scan (50,000 points).

    .venv/bin/python benchmarks/bench_fps.py [--quick]

numpy element-wise ops and open3d's FPS are single-threaded; torch threads set to 1.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from harness import provenance, publish

from omnipq.data.preprocess import farthest_point_indices, fps_start_index

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scannet_sample"
SEED = 0
RESULTS = Path(__file__).resolve().parent / "results" / "fps.md"


def numpy_fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """(N, 3), k, start -> (k,) greedy FPS in float64 numpy."""
    points = points.astype(np.float64)
    chosen = np.empty(k, np.int64)
    chosen[0] = start
    dist = np.sum((points - points[start]) ** 2, axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        np.minimum(dist, np.sum((points - points[chosen[i]]) ** 2, axis=1), out=dist)
    return chosen


def timed(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="only the 4,096-point case")
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = DATA / "scene0000_00_vert.npy"
    if path.is_file():
        points, source = np.load(path)[:, :3], "scene0000_00 (real, 50,000 points)"
    else:
        points, source = (
            np.random.default_rng(0).uniform(0, 5, (50000, 3)).astype(np.float32),
            "random",
        )
    sizes = [4096] if args.quick else [4096, 40000]
    rows = []
    for k in sizes:
        start = fps_start_index(len(points), SEED)
        t_o3d, got = timed(
            lambda k=k: farthest_point_indices(points, k, SEED), 1 if k > 10000 else 3
        )
        t_np, ref = timed(lambda k=k, s=start: numpy_fps(points, k, s), 1)
        same = np.array_equal(np.sort(got), np.sort(ref))
        rows.append((k, t_o3d, t_np, t_np / t_o3d, same))
    lines = [
        *provenance(),
        f"input: {source}; best of 3 (1 for k=40,000); numpy single-threaded",
        "",
        "| k | open3d FPS (s) | numpy float64 FPS (s) | speed-up | same index set |",
        "|---|---|---|---|---|",
        *(f"| {k} | {a:.3f} | {b:.3f} | {r:.1f}x | {s} |" for k, a, b, r, s in rows),
    ]
    publish("\n".join(lines), RESULTS)


if __name__ == "__main__":
    main()
