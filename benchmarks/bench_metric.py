"""Cost of the layout metric and of the scan store.

    .venv/bin/python benchmarks/bench_metric.py [--quick]

Table 1: the F1 protocol over a ScanNet-val-sized set of synthetic rooms with 256
proposals per scene clustered around the walls (the hard case for NMS), with the score
threshold applied before NMS (what ``postprocess_quads`` does; the kept set is identical)
and after it, side by side.
Table 2: local store throughput for 50,000-point scans, the uncompressed ``.npz`` the store
writes next to ``np.savez_compressed``.
Single-threaded numpy (``torch.set_num_threads(1)``; torch is imported only for its version).
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from harness import provenance, publish

from omnipq.config import EvalConfig
from omnipq.data.scan import Scan
from omnipq.data.store import decode_scan, encode_scan, read_folder, write_scan
from omnipq.evaluation.metric import evaluate_layouts
from omnipq.evaluation.nms import nms_walls

RESULTS = Path(__file__).resolve().parent / "results" / "metric.md"


def synthetic_room(rng: np.random.Generator, num_proposals: int) -> tuple[np.ndarray, np.ndarray]:
    """(G, 8) walls of a rectangular room, (Q, 9) noisy proposals around them."""
    sx, sy = rng.uniform(3, 8, size=2)
    h = 2.6
    gt = np.array(
        [
            [sx / 2, 0, h / 2, -1, 0, 0, sy, h],
            [-sx / 2, 0, h / 2, 1, 0, 0, sy, h],
            [0, sy / 2, h / 2, 0, -1, 0, sx, h],
            [0, -sy / 2, h / 2, 0, 1, 0, sx, h],
        ]
    )
    pick = rng.integers(0, len(gt), size=num_proposals)
    pred = np.concatenate([gt[pick], rng.uniform(0, 1, size=(num_proposals, 1))], axis=1)
    pred[:, :3] += rng.normal(scale=0.15, size=(num_proposals, 3))
    pred[:, 6:8] *= rng.uniform(0.8, 1.1, size=(num_proposals, 2))
    return gt, pred


def bench_metric(num_scenes: int, num_proposals: int) -> list[str]:
    rng = np.random.default_rng(0)
    rooms = [synthetic_room(rng, num_proposals) for _ in range(num_scenes)]
    gt = {f"s{i}": g for i, (g, _) in enumerate(rooms)}
    pred = {f"s{i}": p for i, (_, p) in enumerate(rooms)}
    config = EvalConfig()

    start = time.perf_counter()
    result = evaluate_layouts(pred, gt, config)
    t_eval = time.perf_counter() - start

    # The other order of step 1: NMS over all proposals, then the threshold.
    start = time.perf_counter()
    for p in pred.values():
        kept = p[nms_walls(p, config.nms_iou, config.wall_thickness)]
        kept = kept[kept[:, 8] > config.score_threshold]
    t_nms_all = time.perf_counter() - start
    return [
        "| what | scenes | proposals/scene | total s | ms/scene |",
        "|---|---|---|---|---|",
        f"| evaluate_layouts (threshold, then NMS) | {num_scenes} | {num_proposals} "
        f"| {t_eval:.2f} | {1e3 * t_eval / num_scenes:.1f} |",
        f"| NMS over all proposals, then threshold | {num_scenes} | {num_proposals} "
        f"| {t_nms_all:.2f} | {1e3 * t_nms_all / num_scenes:.1f} |",
        f"| ratio (all-NMS / evaluate_layouts) | | | {t_nms_all / t_eval:.1f}x | |",
        "",
        f"F1 on this synthetic set (sanity only): {result.f1:.3f}, strict {result.strict_f1:.3f}, "
        f"{result.num_pred} kept predictions, {result.num_gt} GT walls.",
    ]


def bench_store(num_scans: int) -> list[str]:
    rng = np.random.default_rng(1)
    scans = [
        Scan(
            f"scan_{i:04d}",
            points=rng.uniform(-4, 4, size=(50_000, 3)).astype(np.float32),
            colors=rng.integers(0, 256, size=(50_000, 3), dtype=np.uint8),
            walls=np.array([[0, 0, 1.3, 1, 0, 0, 4, 2.6]], np.float32),
            domain="scannet",
        )
        for i in range(num_scans)
    ]
    rows = ["| format | scans | MB/scan | write scans/s | read scans/s |", "|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        folder = os.path.join(tmp, "ds")
        start = time.perf_counter()
        for s in scans:
            write_scan(s, folder)
        t_write = time.perf_counter() - start
        start = time.perf_counter()
        report = read_folder(folder)
        t_read = time.perf_counter() - start
        assert report.num_ok == num_scans
        size = os.path.getsize(os.path.join(folder, "scan_0000.npz")) / 1e6
        rows.append(
            f"| store .npz (uncompressed) | {num_scans} | {size:.2f} "
            f"| {num_scans / t_write:.0f} | {num_scans / t_read:.0f} |"
        )

        # Same arrays through np.savez_compressed, decoded by the same decode_scan.
        blobs = []
        start = time.perf_counter()
        for s in scans:
            with np.load(io.BytesIO(encode_scan(s))) as archive:
                arrays = {k: archive[k] for k in archive.files}
            buffer = io.BytesIO()
            np.savez_compressed(buffer, **arrays)
            blobs.append(buffer.getvalue())
        t_cwrite = time.perf_counter() - start
        start = time.perf_counter()
        for i, blob in enumerate(blobs):
            decode_scan(blob, f"scan_{i:04d}.npz")
        t_cread = time.perf_counter() - start
        rows.append(
            f"| np.savez_compressed | {num_scans} | {len(blobs[0]) / 1e6:.2f} "
            f"| {num_scans / t_cwrite:.0f} | {num_scans / t_cread:.0f} |"
        )
    ratios = f"{t_cwrite / t_write:.1f}x | {t_cread / t_read:.1f}x"
    rows.append(f"| ratio uncompressed / compressed | | | {ratios} |")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    num_scenes, num_scans = (40, 20) if args.quick else (312, 100)
    header = [
        "## Layout metric and scan store",
        "",
        *provenance("1 torch thread"),
        "",
    ]
    lines = header + bench_metric(num_scenes, 256) + [""] + bench_store(num_scans)
    publish("\n".join(lines), RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
