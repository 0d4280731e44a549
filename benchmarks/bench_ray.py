"""Ray service throughput, each ratio measured side by side in one run.

1. Ray Data streaming (read + decode + FPS views, into a Train worker; 0.5 and 0.25 CPU
   per data task) vs a plain local loop over the same files, alternated and paired
   (target >= 0.8).
2. Per-worker training throughput, 2 Train workers vs 1 (0.75 CPU each; overhead <= 20 %).
   On 2 cores a lone worker also gets the idle core for Ray's own processes, so the 1-worker
   run is measured twice: alone, and beside a task doing a worker's compute (no DDP), which
   loads the cores as the 2-worker run does; the difference to that row is communication.
3. GMF refits/s: actor pool with 1 and 2 actors vs the in-process refiner.
4. (``schedule``) What the delivery schedule costs: a QMT + GMF run with 2 workers and the
   actor pool, each refit handed to the bank 2 steps after its request (the default) vs as
   soon as it is back (``semi.gmf_delivery_lag = 0``), alternated and paired.

    .venv/bin/python benchmarks/bench_ray.py [--quick] [--parts data,train,gmf,split,schedule]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from harness import provenance, publish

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
    shard.next()  # the first row: task launch and the first read
    start = time.perf_counter()
    count, warm_start, warm_count = 0, None, 0
    while True:
        student = shard.next().student
        if shard.passes > 0:  # the next pass began: the streamed one (all its epochs) is complete
            break
        count += student.size
        if warm_start is None and count >= loop_config["warmup_scans"]:
            warm_start = time.perf_counter()  # the data workers are up: steady state from here
        elif warm_start is not None:
            warm_count += student.size
    end = time.perf_counter()
    # Train keeps metrics only when they come with a checkpoint.
    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "done").write_text("1")
        ray.train.report(
            {
                "scans": count,
                "seconds": end - start,
                "steady_scans": warm_count,
                "steady_seconds": end - warm_start,
            },
            checkpoint=ray.train.Checkpoint.from_directory(folder),
        )


def paired_median_rows(
    reference: tuple[str, list[float]], others: list[tuple[str, list[float]]]
) -> list[tuple[str, float, float]]:
    """Table rows of rates measured in alternation: the median rate of each, and for the
    others the median of their per-repeat ratios to the reference (each ratio pairs runs
    made minutes apart, which this drifting machine needs)."""
    label, base = reference
    base_a = np.array(base)
    n = f"median of {len(base)}"
    rows = [(f"{label}, {n}", float(np.median(base_a)), 1.0)]
    for name, rates in others:
        rates_a = np.array(rates)
        rows.append(
            (
                f"{name}, {n} (ratio: median of pairs)",
                float(np.median(rates_a)),
                float(np.median(rates_a / base_a)),
            )
        )
    return rows


def _stream_into_worker(config, paths: list[str]) -> tuple[float, float]:
    """(scans/s over 4 streamed epochs incl. start-up, steady-state scans/s of epochs 2-4)."""
    import ray.train
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer

    from omnipq.distributed.data import ordered_ingest_options, scan_dataset

    # Four epochs in one streamed pass, as a training run streams them (pool_dataset):
    # the worker start-up and the first read are paid once, not per epoch. The first epoch
    # is the warm-up (Ray Data starts its task workers, each importing torch and open3d,
    # while it runs); a real pool of thousands of scans streams at the steady-state rate.
    ds = scan_dataset(
        paths, None, config.model.num_points, 0, False, False, config.ray, num_passes=4
    )
    with tempfile.TemporaryDirectory() as storage:
        trainer = TorchTrainer(
            _count_worker,
            train_loop_config={"batch_size": 1, "warmup_scans": len(paths)},
            scaling_config=ScalingConfig(num_workers=1, resources_per_worker={"CPU": 0.5}),
            run_config=RunConfig(storage_path=storage, name="bench-data"),
            # As a training run ingests (build_trainer): the rank's own dataset, in order.
            datasets={"labelled": ds},
            dataset_config=ray.train.DataConfig(
                datasets_to_split=[], execution_options=ordered_ingest_options()
            ),
        )
        metrics = trainer.fit().metrics
    return (
        metrics["scans"] / metrics["seconds"],
        metrics["steady_scans"] / metrics["steady_seconds"],
    )


# CPU shares of one Ray Data task: 0.5 is the default (and the semi / omni jobs'); 0.25 is
# the smoke job's, which fits 2 workers and a GMF actor on 2 CPUs but lets Ray Data run twice
# as many tasks at once, each in its own worker process, on the same 2 cores.
DATA_TASK_CPUS = (0.5, 0.25)


def bench_data(config, paths: list[str], repeats: int) -> list[tuple[str, float, float]]:
    """Local loop and Ray Data (once per :data:`DATA_TASK_CPUS` share), alternated
    ``repeats`` times: this shared machine's speed drifts by several times within minutes,
    so each ratio pairs a local pass with the Ray runs right after it, and the rows give
    medians."""
    from omnipq.distributed.data import prepare_row

    k = config.model.num_points
    local = []
    ray_rates = {share: ([], []) for share in DATA_TASK_CPUS}  # share -> (total, steady)
    for _ in range(repeats):
        start = time.perf_counter()
        for path in paths:  # the plain loop: read, decode, sample two views
            prepare_row(path, 0, k, 0, False, False)
        local.append(len(paths) / (time.perf_counter() - start))  # one epoch: no start-up
        for share, (total, steady) in ray_rates.items():
            shared = replace(config, ray=replace(config.ray, cpus_per_data_task=share))
            rate_total, rate_steady = _stream_into_worker(shared, paths)
            total.append(rate_total)
            steady.append(rate_steady)
    others = []
    for share, (total, steady) in ray_rates.items():
        others += [
            (
                f"Ray Data ({share} CPU per task) into 1 Train worker, 4 epochs incl. start-up",
                total,
            ),
            (
                f"Ray Data ({share} CPU per task) into 1 Train worker, steady state (epochs 2-4)",
                steady,
            ),
        ]
    return paired_median_rows(("local loop (read+decode+2 FPS views)", local), others)


def bench_split(config, paths: list[str], repeats: int) -> list[tuple[str, float, float]]:
    """Where the streaming loses: the same 4-epoch dataset read in the driver directly, in
    the order its tasks finish and in the order of its visits (``preserve_order``, what a
    training run's ingest does), and through ``streaming_split(1, equal=True)`` (what
    Train's DataConfig does to a split dataset), steady state."""
    from omnipq.distributed.data import ViewsCollate, scan_dataset

    def steady_rate(batches) -> float:
        count, start, first = 0, None, 0
        for _ in batches:
            count += 1
            if start is None and count >= len(paths):  # epoch 1 is the warm-up
                start, first = time.perf_counter(), count
        return (count - first) / (time.perf_counter() - start)

    def dataset(ordered: bool = False):
        k = config.model.num_points
        ds = scan_dataset(paths, None, k, 0, False, False, config.ray, num_passes=4)
        ds.context.execution_options.preserve_order = ordered
        return ds

    direct, ordered, through = [], [], []
    for _ in range(repeats):  # alternated and paired, as bench_data
        direct.append(steady_rate(dataset().iter_batches(batch_size=1)))
        ordered.append(steady_rate(dataset(ordered=True).iter_batches(batch_size=1)))
        split = dataset().streaming_split(1, equal=True)[0]
        through.append(
            steady_rate(
                split.iter_torch_batches(
                    batch_size=1, collate_fn=ViewsCollate(True), prefetch_batches=1
                )
            )
        )
    return paired_median_rows(
        ("Ray Data into the driver, iter_batches, steady state", direct),
        [
            ("Ray Data into the driver, iter_batches in visit order, steady state", ordered),
            ("Ray Data through streaming_split(1) into the driver, steady state", through),
        ],
    )


def _busy_student(model_config, batch_size: int) -> None:
    """Most of one Train worker's compute, without its communication: the student's
    forward + backward + AdamW of the same model on random views, until cancelled. No
    teacher pass, so it loads the cores a little less than a second worker: the
    comparison leans against the 2-worker run."""
    torch.set_num_threads(1)
    from omnipq.model.pq_transformer import build_model

    model = build_model(model_config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    points = torch.rand(batch_size, model_config.num_points, 3) * 4
    while True:
        output = model(points)
        loss = sum(t.float().mean() for head in output.heads for t in head)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def bench_train(config) -> list[tuple[str, float, float]]:
    """Per-worker steps/s: 1 worker alone, 1 worker beside a competitor doing a worker's
    compute (so both runs load the cores alike), and 2 DDP workers."""
    import ray

    from omnipq.distributed.trainer import run_training

    cpus = 0.75  # the same CPU share per worker (2 x 0.75 + the 0.25 GMF actor fill 2 CPUs)
    per_worker = {}  # label -> (steps/s with data wait, compute-only steps/s)
    for label, workers, competitor in (
        ("1 worker", 1, False),
        ("1 worker + 1 busy competitor", 1, True),
        ("2 workers", 2, False),
    ):
        c = replace(
            config,
            run=replace(config.run, name=f"bench-train-{workers}w{int(competitor)}-{os.getpid()}"),
            ray=replace(config.ray, num_workers=workers, cpus_per_worker=cpus),
        )
        busy = None
        if competitor:
            busy = (
                ray.remote(_busy_student)
                .options(num_cpus=cpus)
                .remote(config.model, config.train.batch_size)
            )
        # The pools are preprocessed before the timed run, so no data task competes with the
        # workers for the cores: what remains is DDP communication and Ray's own overhead.
        summary = run_training(c, evaluate=False, materialize=True)
        if busy is not None:
            ray.cancel(busy, force=True)
        totals = summary.metrics["totals"]
        per_worker[label] = (
            totals["steps"] / (totals["step_s"] + totals["data_wait_s"]),
            totals["steps"] / totals["step_s"],
        )
    rows = []
    for label, (wall, compute) in per_worker.items():
        rows.append(
            (
                f"train steps/s per worker (with data wait), {label}",
                wall,
                wall / per_worker["1 worker"][0],
            )
        )
        rows.append(
            (
                f"train steps/s per worker (compute only), {label}",
                compute,
                compute / per_worker["1 worker"][1],
            )
        )
    two, loaded = per_worker["2 workers"], per_worker["1 worker + 1 busy competitor"]
    rows.append(("2 workers vs 1 worker + competitor (with data wait)", two[0], two[0] / loaded[0]))
    rows.append(("2 workers vs 1 worker + competitor (compute only)", two[1], two[1] / loaded[1]))
    return rows


def bench_schedule(config, repeats: int) -> list[tuple[str, float, float]]:
    """Steps/s per worker of the smoke job's 2 workers (data wait included) with
    asynchronous refits, as they come back (lag 0) and scheduled (lag 2, the default),
    alternated ``repeats`` times."""
    from omnipq.distributed.trainer import run_training

    rates: dict[int, list[float]] = {0: [], 2: []}
    for repeat in range(repeats):
        for lag, out in rates.items():
            c = replace(
                config,
                run=replace(config.run, name=f"bench-schedule-{lag}-{repeat}-{os.getpid()}"),
                semi=replace(config.semi, gmf_async=True, gmf_delivery_lag=lag),
            )
            totals = run_training(c, evaluate=False).metrics["totals"]
            out.append(totals["steps"] / (totals["step_s"] + totals["data_wait_s"]))
    return paired_median_rows(
        ("QMT + GMF steps/s per worker, 2 workers, refits as they come back (lag 0)", rates[0]),
        [("QMT + GMF steps/s per worker, 2 workers, scheduled (lag 2)", rates[2])],
    )


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--parts", default="data,train,gmf")
    parser.add_argument("--out", default=str(RESULTS), help="markdown file for the table")
    args = parser.parse_args()
    torch.set_num_threads(1)  # Ray workers run single-threaded too (OMP_NUM_THREADS=1)
    import ray

    from omnipq.config import load_job
    from omnipq.data.synth import ensure_synthetic_data
    from omnipq.job import absolute_local_paths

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
            "ray.cpus_per_data_task=0.5",  # the default; bench_data also measures 0.25
            "ray.cpus_per_gmf_actor=0.25",
        ],
    )
    specs.pop("val", None)
    config = absolute_local_paths(config)
    ensure_synthetic_data(config.data, specs)
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    rows = []
    from omnipq.data.store import list_scan_paths

    paths, repeats = list_scan_paths(config.data.train), 3 if args.quick else 5
    if "data" in parts:
        rows += bench_data(config, paths, repeats)
    if "split" in parts:
        rows += bench_split(config, paths, repeats)
    if "train" in parts:
        rows += bench_train(config)
    if "gmf" in parts:
        rows += bench_gmf(8 if args.quick else 24)
    if "schedule" in parts:
        rows += bench_schedule(config, repeats)
    ray.shutdown()
    lines = [
        *provenance("1 torch thread"),
        "",
        "| what | rate (scans or steps or refits / s) | ratio (to the first row of its group; "
        "the last two train rows: to the loaded 1-worker row) |",
        "|---|---|---|",
        *[f"| {name} | {rate:.3f} | {ratio:.2f} |" for name, rate, ratio in rows],
    ]
    publish("\n".join(lines), Path(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
