"""What a long run's seeded order costs a rank's dataset before its first read.

Each rank's dataset lists its visits of the whole order up front (``scan_dataset``: the
order, the rank's slots of it, and a Ray Data block per ``ray.scans_per_block`` visits), and
the driver builds one per pool and rank at the start and at every restart of the worker
group. The order holds as many epochs as the run needs (``passes_for_run``), so a few
labelled scans trained for many steps make a long list: this measures, for 16 labelled
scans, 2 ranks of batch 4 and runs of 250 to 8000 steps, the seconds to build one rank's
dataset (nothing is read: the files are read when the dataset is iterated), beside the
size of its list. ``MAX_ORDER_VISITS`` bounds the list at 100,000 visits of the order.

    .venv/bin/python benchmarks/bench_order.py [--trials 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

from harness import provenance, publish

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "order.md"
POOL = 16  # labelled scans: 10 % of the benchmark's 160
WORLD, PER_RANK = 2, 4
STEPS = [250, 2000, 8000]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    import ray

    from omnipq.config import RayConfig
    from omnipq.distributed.data import RankSlots, passes_for_run, scan_dataset

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    paths = [f"/data/scannet/train/scene{i:04d}_00.npz" for i in range(POOL)]
    ray_config = RayConfig()
    rows = []
    for steps in STEPS:
        passes = passes_for_run(POOL, WORLD * PER_RANK, steps)
        seconds = []
        for _ in range(args.trials):
            start = time.perf_counter()
            scan_dataset(
                paths,
                None,
                num_points=1024,
                base_seed=0,
                drop_walls=False,
                need_normals=False,
                ray_config=ray_config,
                num_passes=passes,
                slots=RankSlots(0, WORLD, PER_RANK),
            )
            seconds.append(time.perf_counter() - start)
        visits = passes * POOL // WORLD
        each = " / ".join(f"{s:.1f}" for s in seconds)
        rows.append(
            f"| {steps} | {passes} | {visits} | {-(-visits // ray_config.scans_per_block)} "
            f"| {statistics.median(seconds):.1f} ({each}) |"
        )
        print(rows[-1], flush=True)
    lines = [
        *provenance(),
        f"{POOL} labelled scans, {WORLD} ranks of batch {PER_RANK}, "
        f"{ray_config.scans_per_block} visits a block, a local 2-CPU Ray",
        "",
        "Seconds to build rank 0's dataset of the pool (median; each trial):",
        "",
        "| steps | epochs in the order | the rank's visits | blocks | seconds |",
        "|---|---|---|---|---|",
        *rows,
    ]
    publish("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
