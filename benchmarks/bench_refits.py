"""One training step's GMF refits: one by one (``refine_request`` in a loop) vs together
(``refine_requests``, one batched fit), same requests, same run.

The local trainer refits one teacher quad per unlabelled scene at every step, each on the
scene's ``model.num_points`` points; with half of a batch of 8 unlabelled, that is 4
requests of the same size. The requests here are synthetic scannet-like rooms
(``omnipq.data.synth``) at ``jobs/experiment.toml``'s ``model.num_points``, each with a wall
quad moved by 5 cm, refit with that job's GMF settings (the quantile size rule, its minimum
of kept points) at the 1024 candidates of the joint grids and at the job's 4096. Both paths
start from one seeded generator and must return the same bits; the script stops if they
do not.

    .venv/bin/python benchmarks/bench_refits.py [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np
import torch
from harness import best_time, provenance, publish

from omnipq.config import load_config
from omnipq.data.synth import generate_room
from omnipq.semi.refiner import RefineRequest, refine_request, refine_requests

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "refits.md"
JOB = ROOT / "jobs" / "experiment.toml"


def step_requests(count: int, num_points: int, rng: np.random.Generator) -> list[RefineRequest]:
    """``count`` requests of ``num_points`` points each, one per synthetic room."""
    requests = []
    for i in range(count):
        scan = generate_room("scannet", rng, f"bench_{i:03d}")
        pick = rng.choice(len(scan.points), num_points, replace=len(scan.points) < num_points)
        quad = scan.walls[rng.integers(len(scan.walls))].astype(np.float32)
        quad[:3] += rng.normal(0.0, 0.05, 3).astype(np.float32)
        requests.append(
            RefineRequest(
                scan.scan_id,
                0,
                quad,
                scan.points[pick].astype(np.float32),
                scan.normals[pick].astype(np.float32),
            )
        )
    return requests


def same_refits(a, b) -> bool:
    return all(
        x.num_kept == y.num_kept
        and (x.quad is None) == (y.quad is None)
        and (x.quad is None or np.array_equal(x.quad, y.quad))
        for x, y in zip(a, b, strict=True)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 requests only; 2 repeats")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    job = load_config(JOB)
    num_points = job.model.num_points
    counts = [4] if args.quick else [1, 4, 8, 16]
    repeats = 2 if args.quick else 5
    rng = np.random.default_rng(0)
    pool = step_requests(max(counts), num_points, rng)
    load = os.getloadavg()[0]
    rows = []
    for candidates in (1024, 4096):
        config = dataclasses.replace(job.semi, gmf_num_candidates=candidates)
        for count in counts:
            requests = pool[:count]
            generator = torch.Generator().manual_seed(1)
            alone = [refine_request(r, config, generator) for r in requests]
            together = refine_requests(requests, config, torch.Generator().manual_seed(1))
            if not same_refits(alone, together):
                sys.exit(f"{count} requests, {candidates} candidates: the two paths differ")
            loop = best_time(
                lambda rs=requests, c=config: [
                    refine_request(r, c, torch.Generator().manual_seed(1)) for r in rs
                ],
                repeats,
            )
            batch = best_time(
                lambda rs=requests, c=config: refine_requests(
                    rs, c, torch.Generator().manual_seed(1)
                ),
                repeats,
            )
            valid = sum(r.quad is not None for r in together)
            rows.append((candidates, count, loop, batch, valid))
            print(rows[-1], flush=True)
    lines = [
        "# One training step's GMF refits: one by one vs one batched fit",
        "",
        *provenance(f"load at start {load:.1f}"),
        "",
        f"- torch.set_num_threads(1); {num_points} points per request (model.num_points of "
        f"jobs/experiment.toml), synthetic scannet-like rooms, wall quads moved by 5 cm, that "
        f"job's GMF settings (gmf_min_points {job.semi.gmf_min_points}); every time = best of "
        f"{repeats} after a warm-up; both paths give the same bits (checked on every row)",
        "",
        "| candidates | requests | one by one (ms) | together (ms) | speed-up | valid refits |",
        "|---|---|---|---|---|---|",
    ]
    for candidates, count, loop, batch, valid in rows:
        lines.append(
            f"| {candidates} | {count} | {1000 * loop:.0f} | {1000 * batch:.0f} | "
            f"{loop / batch:.2f}x | {valid}/{count} |"
        )
    publish("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
