"""Does a short local training repeat bit for bit? Runs the same job N times in this process
and counts the log lines (losses, grad norms, pseudo-label counts) that differ from the
first run's.

The job is the local resume test's (``tests/test_local_training.py``: the tiny model, four
box rooms, two labelled, batches of two labelled scans), with the GMF delivery lag, the
unlabelled scans per step and the torch threads given on the command line:

    .venv/bin/python benchmarks/local_repeats.py --runs 16 --lag 0 --unlabelled 1 --threads 2

With two threads and three scans a step, runs differed in the last bits on a loaded machine
until ``gather_points`` moved from advanced indexing to ``index_select``
(``benchmarks/bench_gather.py``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_local_training import TIMING_KEYS, read_lines, resume_job, write_rooms  # noqa: E402

from omnipq.training.local import train_local  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--lag", type=int, default=0, help="0: synchronous refits")
    parser.add_argument("--unlabelled", type=int, default=1, help="semi.unlabelled_per_batch")
    parser.add_argument("--threads", type=int, default=2, help="train.num_threads")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="local-repeats-"))
    write_rooms(root / "train", 4, seed=10)
    write_rooms(root / "val", 2, seed=11, prefix="val")
    data = {"train": root / "train", "val": root / "val"}
    runs = []
    for i in range(args.runs):
        job = resume_job(data, root / f"run{i}", "qmt_gmf")
        semi = replace(
            job.semi,
            gmf_async=args.lag > 0,
            gmf_delivery_lag=args.lag,
            unlabelled_per_batch=args.unlabelled,
        )
        job = replace(job, semi=semi, train=replace(job.train, num_threads=args.threads))
        train_local(
            job, resume=False, progress=False, max_steps_this_run=args.steps, overwrite=True
        )
        runs.append(read_lines(job))
    differing_runs = differing_lines = 0
    for run in runs[1:]:
        changed_lines = 0
        for first, line in zip(runs[0], run, strict=True):
            changed = sorted(k for k in first if k not in TIMING_KEYS and first[k] != line.get(k))
            if changed:
                changed_lines += 1
                print(f"step {first['step']} ({first['kind']}): {changed}")
        differing_runs += changed_lines > 0
        differing_lines += changed_lines
    print(
        f"{vars(args)}: {differing_runs} of {args.runs - 1} runs differ from the first "
        f"({differing_lines} log lines)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
