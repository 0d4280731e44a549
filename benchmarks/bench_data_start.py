"""How long a rank waits for its data when its pipelines are cold, on a small node.

A rank reads two datasets (labelled; unlabelled with normals), a batch of each per step, as
the Ray trainer does (``CyclingShard.next``). Measured: the seconds to the first step's two
batches, and to a whole pass of both (16 scans, 8 steps of 2 + 2), for

- ``ray.max_data_tasks`` = 0 (no cap: as many tasks as the 0.25 CPU share allows), 2 and 1;
- the two datasets' first batches fetched at once (two threads, no cap), against one after
  the other.

Each trial runs in a process of its own with a fresh local Ray (2 CPUs, as on a 2-core
laptop), so that every pipeline is cold: its worker processes start and import torch and
open3d, then the first block is read and sampled. The ways are taken in turn, the order
rotating each trial; the table gives medians and each way's paired ratio to no cap.

    .venv/bin/python benchmarks/bench_data_start.py [--trials 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from harness import provenance, publish

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "data_start.md"
# (label, max_data_tasks, first batches fetched at once)
WAYS = [
    ("no cap (as many tasks as the CPU share allows)", 0, False),
    ("`ray.max_data_tasks = 2`", 2, False),
    ("`ray.max_data_tasks = 1`", 1, False),
    ("no cap, the two first batches fetched at once", 0, True),
]


def seconds_to_batches(paths: list[str], num_points: int, max_tasks: int, at_once: bool):
    """(seconds to the first step's two batches, seconds to a whole pass of both), from
    cold pipelines on a fresh Ray. The pipelines are left running: the process ends next."""
    import ray

    from omnipq.config import RayConfig
    from omnipq.distributed.data import CyclingShard, scan_dataset

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray_config = RayConfig(cpus_per_data_task=0.25, max_data_tasks=max_tasks)
    shards = [
        CyclingShard(
            scan_dataset(paths, None, num_points, 0, unlabelled, unlabelled, ray_config),
            2,
            labelled=not unlabelled,
        )
        for unlabelled in (False, True)
    ]
    steps = len(paths) // 2
    start = time.perf_counter()
    if at_once:
        threads = [threading.Thread(target=shard.next) for shard in shards]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    else:
        for shard in shards:
            shard.next()
    first = time.perf_counter() - start
    for _ in range(steps - 1):
        for shard in shards:
            shard.next()
    whole = time.perf_counter() - start
    assert all(shard.passes == 0 for shard in shards)
    return first, whole


def run_trial(folder: Path, num_points: int, max_tasks: int, at_once: bool) -> tuple:
    """:func:`seconds_to_batches` in a new Python process."""
    command = [sys.executable, __file__, "--one", json.dumps([max_tasks, at_once])]
    command += ["--folder", str(folder), "--num-points", str(num_points)]
    done = subprocess.run(command, check=True, capture_output=True, text=True)
    return tuple(json.loads(done.stdout.strip().splitlines()[-1]))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--folder", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--num-points", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    if args.one:  # one trial, in this process (see run_trial())
        from omnipq.data.store import list_scan_paths

        max_tasks, at_once = json.loads(args.one)
        paths = list_scan_paths(str(args.folder))
        print(json.dumps(seconds_to_batches(paths, args.num_points, max_tasks, at_once)))
        sys.stdout.flush()
        os._exit(0)  # the pipelines' threads would hold a normal exit

    from omnipq.config import load_job
    from omnipq.data.store import list_scan_paths
    from omnipq.data.synth import ensure_synthetic_data
    from omnipq.job import absolute_local_paths

    tmp = Path(tempfile.mkdtemp(prefix="bench-data-start-"))
    config, specs = load_job(
        str(REPO / "jobs" / "smoke.toml"), [f'data.train="{tmp / "train"}"', 'data.val=""']
    )
    specs.pop("val", None)
    config = absolute_local_paths(config)
    ensure_synthetic_data(config.data, specs)
    paths = list_scan_paths(config.data.train)
    times: list[list[tuple[float, float]]] = [[] for _ in WAYS]
    for trial in range(args.trials):
        for i in range(len(WAYS)):
            way = (i + trial) % len(WAYS)  # each trial in another order
            label, max_tasks, at_once = WAYS[way]
            first, whole = run_trial(
                Path(config.data.train), config.model.num_points, max_tasks, at_once
            )
            times[way].append((first, whole))
            print(f"trial {trial}: {label}: first {first:.1f} s, pass {whole:.1f} s", flush=True)

    def cell(way: int, part: int) -> str:
        values = [t[part] for t in times[way]]
        ratios = [a[part] / b[part] for a, b in zip(times[way], times[0], strict=True)]
        each = " / ".join(f"{v:.1f}" for v in values)
        return f"{statistics.median(values):.1f} ({each}; {statistics.median(ratios):.2f})"

    lines = [
        *provenance(),
        f"{len(paths)} synthetic scans (jobs/smoke.toml), {config.model.num_points} points a "
        "view, 4 scans a block, 0.25 CPU a data task, a fresh 2-CPU Ray each trial, read "
        "in the driver",
        "",
        "Seconds, median (each trial; the median paired ratio to no cap):",
        "",
        "| a rank's two datasets | to the first step's two batches | to a whole pass of both |",
        "|---|---|---|",
        *[f"| {label} | {cell(i, 0)} | {cell(i, 1)} |" for i, (label, _, _) in enumerate(WAYS)],
    ]
    publish("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
