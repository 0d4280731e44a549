"""Model benchmark: inference, FLOP rate, FPS / ball query, training throughput and memory.

    .venv/bin/python benchmarks/bench_model.py [--quick] [--threads 1]

Everything runs on the CPU with ``torch.set_num_threads(--threads)`` (default 1: the
machine is shared). Ratios are measured side by side in one run. The table is printed
and written to ``benchmarks/results/model.md``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time
from pathlib import Path

import numpy as np
import torch
from harness import best_time, provenance, publish
from torch.utils.flop_counter import FlopCounterMode

from omnipq.config import LossConfig, ModelConfig, model_preset
from omnipq.losses.supervised import layout_loss
from omnipq.model.pointnet2 import ball_query, farthest_point_sample, gather_points
from omnipq.model.pq_transformer import build_model, count_parameters

RESULTS = Path(__file__).resolve().parent / "results" / "model.md"


def synthetic_room(num_points: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on the 6 faces of a 5 x 4 x 2.7 m box room and its 4 walls.

    Returns (N, 3) float32 points and (4, 8) walls ``[c, n, w, h]`` (normals point inwards).
    """
    rng = np.random.default_rng(seed)
    size = np.array([5.0, 4.0, 2.7])
    points = rng.random((num_points, 3)) * size
    face = rng.integers(0, 6, num_points)
    axis, side = face // 2, face % 2
    points[np.arange(num_points), axis] = side * size[axis] + rng.normal(0, 0.01, num_points)
    walls = np.array(
        [
            [0.0, 2.0, 1.35, 1, 0, 0, 4.0, 2.7],
            [5.0, 2.0, 1.35, -1, 0, 0, 4.0, 2.7],
            [2.5, 0.0, 1.35, 0, 1, 0, 5.0, 2.7],
            [2.5, 4.0, 1.35, 0, -1, 0, 5.0, 2.7],
        ]
    )
    return torch.from_numpy(points.astype(np.float32)), torch.from_numpy(walls.astype(np.float32))


def room_batch(batch: int, num_points: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rooms = [synthetic_room(num_points, seed) for seed in range(batch)]
    points = torch.stack([r[0] for r in rooms])
    walls = torch.stack([r[1] for r in rooms])
    return points, walls, torch.ones(walls.shape[:2], dtype=torch.bool)


def matmul_gflops(repeats: int) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return 2 * 2048**3 / best_time(lambda: a @ b, repeats) / 1e9


def preset(name: str) -> ModelConfig:
    return ModelConfig(preset=name, **model_preset(name))


def bench_inference(name: str, batch: int, repeats: int) -> dict:
    config = preset(name)
    torch.manual_seed(0)
    model = build_model(config).eval()
    points, _, _ = room_batch(batch, config.num_points)
    with torch.no_grad():
        total = best_time(lambda: model(points), repeats)
        plan = model.plan_sampling(points)
        network = best_time(lambda: model(points, plan), repeats)
        with FlopCounterMode(display=False) as counter:
            model(points, plan)
    flops = counter.get_total_flops()
    return dict(
        name=name,
        batch=batch,
        points=config.num_points,
        params=count_parameters(model),
        ms_total=1e3 * total / batch,
        ms_network=1e3 * network / batch,
        gflop=flops / batch / 1e9,
        gflops_rate=flops / network / 1e9,
    )


def _train_worker(name: str, batch: int, steps: int, threads: int, queue) -> None:
    """Run in a fresh process so that its peak RSS belongs to this preset alone."""
    torch.set_num_threads(threads)
    config = preset(name)
    torch.manual_seed(0)
    model = build_model(config).train()
    optim = torch.optim.AdamW(model.parameters(), lr=1e-3)
    points, walls, mask = room_batch(batch, config.num_points)
    labelled = torch.ones(batch, dtype=torch.bool)
    plan = model.plan_sampling(points)

    def step(precomputed: bool) -> float:
        out = model(points, plan if precomputed else None)
        loss = layout_loss(out, walls, mask, labelled, LossConfig())
        optim.zero_grad(set_to_none=True)
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.1)
        optim.step()
        return loss.total.item()

    step(True)  # warm-up
    times = {}
    for precomputed in (False, True):
        start = time.perf_counter()
        for _ in range(steps):
            step(precomputed)
        times[precomputed] = (time.perf_counter() - start) / steps
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    queue.put(
        dict(
            name=name,
            batch=batch,
            steps=steps,
            s_step=times[False],
            s_step_plan=times[True],
            scans_s=batch / times[False],
            scans_s_plan=batch / times[True],
            peak_mib=peak_mib,
        )
    )


def bench_training(name: str, batch: int, steps: int, threads: int) -> dict:
    context = mp.get_context("spawn")
    queue = context.Queue()
    process = context.Process(target=_train_worker, args=(name, batch, steps, threads, queue))
    process.start()
    result = queue.get()
    process.join()
    return result


def numpy_fps(xyz: np.ndarray, num_samples: int) -> np.ndarray:
    chosen = np.zeros(num_samples, np.int64)
    min_dist = np.full(len(xyz), np.inf)
    for i in range(1, num_samples):
        min_dist = np.minimum(min_dist, ((xyz - xyz[chosen[i - 1]]) ** 2).sum(-1))
        chosen[i] = np.argmax(min_dist)
    return chosen


def bench_fps(num_points: int, num_samples: int, repeats: int) -> dict:
    import open3d as o3d

    xyz, _ = synthetic_room(num_points, seed=0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.double().numpy()))
    xyz64 = xyz.double().numpy()
    return dict(
        case=f"{num_points} -> {num_samples}",
        torch=1e3 * best_time(lambda: farthest_point_sample(xyz[None], num_samples), repeats),
        torch_b4=1e3
        * best_time(lambda: farthest_point_sample(xyz.expand(4, -1, -1), num_samples), 1)
        / 4,
        open3d=1e3 * best_time(lambda: cloud.farthest_point_down_sample(num_samples), repeats),
        numpy=1e3 * best_time(lambda: numpy_fps(xyz64, num_samples), 1),
    )


def bench_ball_query(batch: int, num_points: int, num_centers: int, radius: float, k: int) -> dict:
    points, _, _ = room_batch(batch, num_points)
    centers = gather_points(points, farthest_point_sample(points, num_centers))
    seconds = best_time(lambda: ball_query(points, centers, radius, k), 1)
    return dict(
        case=f"B={batch}, {num_centers} x {num_points}, r={radius}, k={k}", ms=1e3 * seconds
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, paper model lightly")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 1 if args.quick else 3

    lines = [
        *provenance(f"torch threads {args.threads} (shared machine: absolute times are noisy)"),
        "",
    ]
    gflops = matmul_gflops(repeats)
    lines += [f"float32 matmul 2048^3: **{gflops:.0f} GFLOP/s** (the compute ceiling)", ""]

    lines += [
        "| inference | batch | points | params | ms/scan (with FPS+ball query) "
        "| ms/scan (sampling precomputed) | GFLOP/scan | GFLOP/s | % of matmul |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, batch in (("small", 4), ("paper", 1)):
        r = bench_inference(name, batch, 1 if name == "paper" else repeats)
        lines.append(
            f"| {name} | {batch} | {r['points']} | {r['params']:,} | {r['ms_total']:.0f} "
            f"| {r['ms_network']:.0f} | {r['gflop']:.2f} | {r['gflops_rate']:.0f} "
            f"| {100 * r['gflops_rate'] / gflops:.0f} % |"
        )
        print(lines[-1], flush=True)

    lines += [
        "",
        "| FPS (one scan) | torch (ours) ms | torch, per scan of B=4 ms | open3d ms | numpy ms "
        "| ours vs numpy | ours vs open3d |",
        "|---|---|---|---|---|---|---|",
    ]
    for num_points, num_samples in ((8192, 1024), (40000, 2048)):
        r = bench_fps(num_points, num_samples, repeats)
        lines.append(
            f"| {r['case']} | {r['torch']:.0f} | {r['torch_b4']:.0f} | {r['open3d']:.0f} "
            f"| {r['numpy']:.0f} | {r['numpy'] / r['torch']:.1f}x faster "
            f"| {r['torch'] / r['open3d']:.1f}x slower |"
        )
        print(lines[-1], flush=True)

    lines += ["", "| ball query | ms |", "|---|---|"]
    for case in ((4, 8192, 1024, 0.2, 32), (1, 40000, 2048, 0.2, 64)):
        r = bench_ball_query(*case)
        lines.append(f"| {r['case']} | {r['ms']:.0f} |")
        print(lines[-1], flush=True)

    lines += [
        "",
        "| training (fwd+bwd+AdamW) | batch | steps | s/step | scans/s "
        "| s/step (sampling precomputed) | scans/s (precomputed) | peak RSS MiB |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, batch, steps in (
        ("small", 4, 3 if args.quick else 10),
        ("paper", 2, 1 if args.quick else 2),
    ):
        r = bench_training(name, batch, steps, args.threads)
        lines.append(
            f"| {name} | {batch} | {steps} | {r['s_step']:.2f} | {r['scans_s']:.2f} "
            f"| {r['s_step_plan']:.2f} | {r['scans_s_plan']:.2f} | {r['peak_mib']:.0f} |"
        )
        print(lines[-1], flush=True)

    print()
    publish("\n".join(lines), RESULTS)


if __name__ == "__main__":
    main()
