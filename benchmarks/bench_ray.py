"""Ray service throughput, each ratio measured side by side in one run.

1. Ray Data streaming (read + decode + FPS views, into a Train worker) vs a plain local
   loop over the same files (target >= 0.8).
2. Per-worker training throughput, 2 Train workers vs 1 (0.5 CPU each; overhead <= 20 %).
3. GMF refits/s: actor pool with 1 and 2 actors vs the in-process refiner.

    .venv/bin/python benchmarks/bench_ray.py [--quick] [--parts data,train,gmf]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "ray.md"


def wall_request(scan_id: str, seed: int):
    from omnipq.semi.refiner import RefineRequest

    rng = np.random.default_rng(seed)
    n_wall, n_clutter = 6000, 4000
    wall = np.stack(
        [
            1.5 + rng.normal(0, 0.01, n_wall),
            rng.uniform(-2, 2, n_wall),
            rng.uniform(0, 2.5, n_wall),
        ],
        1,
    )
    clutter = rng.uniform([-1.5, -2, 0], [1.0, 2, 2.5], (n_clutter, 3))
    normals = rng.normal(size=(n_clutter, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    quad = np.array([1.6, 0.0, 1.25, 1.0, 0.0, 0.0, 4.0, 2.5], np.float32)
    return RefineRequest(
        scan_id,
        0,
        quad,
        np.concatenate([wall, clutter]).astype(np.float32),
        np.concatenate([np.tile([1.0, 0, 0], (n_wall, 1)), normals]).astype(np.float32),
    )


def bench_gmf(num_requests: int) -> list[tuple[str, float, float]]:

    from omnipq.config import RayConfig, SemiConfig
    from omnipq.distributed.gmf_pool import GmfActorPool
    from omnipq.semi.refiner import InProcessRefiner

    semi = SemiConfig()
    requests = [wall_request(f"s{i}", i) for i in range(num_requests)]
    rows = []
    refiner = InProcessRefiner(semi, seed=0)
    refiner.submit(requests[:1])  # warm-up
    refiner.poll()
    start = time.perf_counter()
    refiner.submit(requests)
    done = len(refiner.poll())
    rate_local = done / (time.perf_counter() - start)
    rows.append(("GMF in-process (sync)", rate_local, 1.0))
    for actors in (1, 2):
        pool = GmfActorPool(
            semi,
            RayConfig(
                num_gmf_actors=actors,
                cpus_per_gmf_actor=0.5,
                gmf_queue_size=num_requests,
                gmf_timeout_s=600,
            ),
            seed=0,
        )
        pool.submit(requests[:actors])
        while pool.queue_depth:
            pool.poll(1.0)
        start = time.perf_counter()
        pool.submit(requests)
        done = 0
        while pool.queue_depth:
            done += len(pool.poll(1.0))
        rate = done / (time.perf_counter() - start)
        pool.close()
        rows.append((f"GMF actor pool, {actors} actor(s)", rate, rate / rate_local))
    return rows


def _count_worker(loop_config: dict) -> None:
    import ray.train

    from omnipq.distributed.data import CyclingShard

    shard = CyclingShard(ray.train.get_dataset_shard("labelled"), loop_config["batch_size"], True)
    shard.next()  # pipeline start-up (task launch, first read) is not throughput
    start = time.perf_counter()
    count = 0
    while True:
        student, _ = shard.next()
        if shard.epoch > 0:  # the next pass began: the first one (3 epochs) is complete
            break
        count += student.size
    seconds = time.perf_counter() - start
    # Train keeps metrics only when they come with a checkpoint.
    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "done").write_text("1")
        ray.train.report(
            {"scans": count, "seconds": seconds},
            checkpoint=ray.train.Checkpoint.from_directory(folder),
        )


def bench_data(config, paths: list[str]) -> list[tuple[str, float, float]]:
    import ray.train
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    from omnipq.distributed.data import prepare_row, scan_dataset

    k = config.model.num_points
    start = time.perf_counter()
    for path in paths:  # the plain loop: read, decode, sample two views
        prepare_row({"bytes": Path(path).read_bytes(), "path": path}, k, 0, False, False)
    rate_local = len(paths) / (time.perf_counter() - start)  # one epoch: no start-up to pay
    # Three epochs in one streamed pass, as a training run streams them (build_datasets):
    # the worker start-up and the first read are paid once, not per epoch.
    ds = scan_dataset(paths, None, k, 0, False, False, config.ray, num_passes=3)
    with tempfile.TemporaryDirectory() as storage:
        trainer = TorchTrainer(
            _count_worker,
            train_loop_config={"batch_size": 1},
            scaling_config=ScalingConfig(num_workers=1, resources_per_worker={"CPU": 0.5}),
            run_config=RunConfig(storage_path=storage, name="bench-data"),
            datasets={"labelled": ds},
            dataset_config=ray.train.DataConfig(datasets_to_split="all"),
        )
        result = trainer.fit()
    rate_ray = result.metrics["scans"] / result.metrics["seconds"]
    return [
        ("local loop (read+decode+2 FPS views)", rate_local, 1.0),
        ("Ray Data streaming into 1 Train worker", rate_ray, rate_ray / rate_local),
    ]


def bench_train(config) -> list[tuple[str, float, float]]:
    from omnipq.distributed.trainer import run_training

    rows, per_worker = [], {}  # workers -> (steps/s with data wait, compute-only steps/s)
    for workers in (1, 2):
        c = replace(
            config,
            run=replace(config.run, name=f"bench-train-{workers}w-{os.getpid()}"),
            # The same CPU share per worker in both runs
            # (2 x 0.75 + the 0.25 GMF actor fill 2 CPUs).
            ray=replace(config.ray, num_workers=workers, cpus_per_worker=0.75),
        )
        # The pools are preprocessed before the timed run, so no data task competes with the
        # workers for the cores: what remains is DDP communication and Ray's own overhead.
        summary = run_training(c, evaluate=False, materialize=True)
        totals = summary.metrics["totals"]
        per_worker[workers] = (
            totals["steps"] / (totals["step_s"] + totals["data_wait_s"]),
            totals["steps"] / totals["step_s"],
        )
    for workers in (1, 2):
        wall, compute = per_worker[workers]
        rows.append(
            (
                f"train steps/s per worker (with data wait), {workers} worker(s)",
                wall,
                wall / per_worker[1][0],
            )
        )
        rows.append(
            (
                f"train steps/s per worker (compute only), {workers} worker(s)",
                compute,
                compute / per_worker[1][1],
            )
        )
    return rows


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--parts", default="data,train,gmf")
    args = parser.parse_args()
    torch.set_num_threads(1)  # Ray workers run single-threaded too (OMP_NUM_THREADS=1)
    import ray

    from omnipq.job import absolute_local_paths, ensure_synthetic_data, load_job

    parts = set(args.parts.split(","))
    tmp = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    steps = 8 if args.quick else 20
    config, specs = load_job(
        str(REPO / "jobs" / "smoke.toml"),
        [
            f'run.out_dir="{tmp / "runs"}"',
            f'data.train="{tmp / "train"}"',
            'data.val=""',
            f"train.num_steps={steps}",
            f"train.checkpoint_every={steps}",
            f"synthesize.train.num_scans={16 if args.quick else 32}",
            "ray.cpus_per_data_task=0.25",
            "ray.cpus_per_gmf_actor=0.25",
        ],
    )
    specs.pop("val", None)
    config = absolute_local_paths(config)
    ensure_synthetic_data(config, specs)
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    rows = []
    if "data" in parts:
        from omnipq.data.store import list_scan_paths

        rows += bench_data(config, list_scan_paths(config.data.train))
    if "train" in parts:
        rows += bench_train(config)
    if "gmf" in parts:
        rows += bench_gmf(8 if args.quick else 24)
    ray.shutdown()
    lines = [
        f"command: `{' '.join([Path(sys.executable).name, *sys.argv])}`  ",
        f"date: {datetime.datetime.now().isoformat(timespec='seconds')}  ",
        f"machine: {platform.platform()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"ray {ray.__version__}, torch threads 1  ",
        "",
        "| what | rate (scans or steps or refits / s) | ratio to the first row of its group |",
        "|---|---|---|",
        *[f"| {name} | {rate:.3f} | {ratio:.2f} |" for name, rate, ratio in rows],
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
