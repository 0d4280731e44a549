"""Synthetic generator speed (scans/second per domain) and the realised statistics
of both domains beside the real ScanNet sample.

    .venv/bin/python benchmarks/bench_synth.py [--quick]

Single process, numpy only (no torch). Writes ``benchmarks/results/synth.md``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

# One BLAS thread: the generator is meant to run one scan per core.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from harness import provenance, publish

from omnipq.data.synth import DOMAINS, generate_room_with_plan, scan_id_for, scan_rng  # noqa: E402
from omnipq.viz import distance_to_quads  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "scannet_sample"


def _wall_support(
    points: np.ndarray, quad: np.ndarray, cell: float = 0.25, tol: float = 0.05
) -> float:
    c, n, w, h = quad[:3], quad[3:6], quad[6], quad[7]
    t = np.array([n[1], -n[0], 0.0])
    rel = points - c
    d, a, b = rel @ n, rel @ t, rel[:, 2]
    on = (np.abs(d) < tol) & (np.abs(a) < w / 2) & (np.abs(b) < h / 2)
    na, nb = max(1, int(w / cell)), max(1, int(h / cell))
    ia = np.clip(((a[on] + w / 2) / w * na).astype(int), 0, na - 1)
    ib = np.clip(((b[on] + h / 2) / h * nb).astype(int), 0, nb - 1)
    return len(np.unique(ia * nb + ib)) / (na * nb)


def bench_domain(domain: str, num_scans: int) -> dict:
    cpu, times, counts, wall, floor, ceil, support, walls = ([] for _ in range(8))
    generate_room_with_plan(domain, scan_rng(999, 0), "warmup")
    for i in range(num_scans):
        start, start_cpu = time.perf_counter(), time.process_time()
        scan, plan = generate_room_with_plan(domain, scan_rng(0, i), scan_id_for(domain, 0, i))
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        pts = scan.points.astype(np.float64)
        q = scan.walls.astype(np.float64)
        dist = distance_to_quads(pts, q)
        counts.append(scan.num_points)
        wall.append(np.mean(dist < 0.05))
        floor.append(np.mean(np.abs(pts[:, 2] - plan.floor_z) < 0.05))
        ceil.append(np.mean(np.abs(pts[:, 2] - plan.floor_z - plan.height) < 0.05))
        support.append(np.mean([_wall_support(pts, w) for w in q]))
        walls.append(len(q))
    t = np.array(times)
    return {
        "domain": f"synthetic-{domain}",
        "scans": num_scans,
        "CPU s/scan (median)": f"{np.median(cpu):.3f}",
        "scans/s per core (CPU)": f"{num_scans / np.sum(cpu):.2f}",
        "wall s/scan (median)": f"{np.median(t):.3f}",
        "points": f"{np.mean(counts):,.0f}",
        "GT walls": f"{np.mean(walls):.1f}",
        "% near a GT wall": f"{100 * np.mean(wall):.0f}",
        "% floor": f"{100 * np.mean(floor):.0f}",
        "% ceiling": f"{100 * np.mean(ceil):.1f}",
        "wall cells covered": f"{np.mean(support):.2f}",
    }


def real_row() -> dict | None:
    files = sorted(REAL.glob("*_vert.npy"))
    if not files:
        return None
    labels = [np.load(str(f).replace("_vert.npy", "_sem_label.npy")) for f in files]
    return {
        "domain": "real ScanNet sample (semantic labels)",
        "scans": len(files),
        "CPU s/scan (median)": "-",
        "scans/s per core (CPU)": "-",
        "wall s/scan (median)": "-",
        "points": f"{np.mean([len(x) for x in labels]):,.0f}",
        "GT walls": "-",
        "% near a GT wall": f"{100 * np.mean([np.mean(x == 1) for x in labels]):.0f} (label wall)",
        "% floor": f"{100 * np.mean([np.mean(x == 2) for x in labels]):.0f}",
        "% ceiling": f"{100 * np.mean([np.mean(x == 22) for x in labels]):.1f}",
        "wall cells covered": "-",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="5 scans per domain instead of 40")
    args = parser.parse_args()
    num = 5 if args.quick else 40
    rows = [bench_domain(d, num) for d in DOMAINS]
    real = real_row()
    if real:
        rows.append(real)
    cols = list(rows[0])
    table = "\n".join(
        ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        + ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    )
    header = (
        "\n".join(provenance("a single process, numpy only")) + "\n\n"
        "'% near a GT wall': points within 5 cm of a GT wall rectangle; '% floor' / '% ceiling': "
        "points within 5 cm of those heights; 'wall cells covered': mean fraction of 0.25 m "
        "wall cells with a point within 5 cm. CPU time (process_time) is the robust speed "
        "figure on a shared machine; wall time includes waiting for the CPU. The real row "
        "uses ScanNet's semantic labels (wall=1, floor=2, ceiling=22).\n"
    )
    publish(
        f"## Synthetic generator\n\n{header}\n{table}", ROOT / "benchmarks" / "results" / "synth.md"
    )


if __name__ == "__main__":
    main()
