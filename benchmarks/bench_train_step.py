"""Train-step throughput of the shared ``train_step`` per method, and the data-feeding cost.

Run: ``.venv/bin/python benchmarks/bench_train_step.py [--quick]``. One torch thread
(the machine is shared); all methods measured side by side in one run on the same scans.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from harness import provenance, publish

from omnipq.config import JobConfig, ModelConfig, SemiConfig, TrainConfig
from omnipq.data.synth import generate_room
from omnipq.semi.refiner import InProcessRefiner, PseudoLabelBank
from omnipq.training.data import StepInputStream
from omnipq.training.state import build_train_state, step_generator
from omnipq.training.step import train_step

METHODS = ("supervised", "qmt", "gmf", "qmt_gmf")


def _wait(device: torch.device) -> None:
    """CUDA runs asynchronously: a timer must wait for the queued kernels."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def step_config(
    method: str, num_points: int, batch_size: int, model: ModelConfig | None = None
) -> JobConfig:
    """The job of one measured ``method`` (default model: the small preset)."""
    config = JobConfig(
        semi=SemiConfig(method=method), train=TrainConfig(num_steps=1000, batch_size=batch_size)
    )
    return replace(config, model=replace(model or config.model, num_points=num_points))


def step_stream(scans, config: JobConfig) -> StepInputStream:
    """The labelled scans, and for the semi methods the last half unlabelled as well."""
    teacher = config.semi.method != "supervised"
    batch_size = config.train.batch_size
    return StepInputStream(
        [s for s in scans if s.walls is not None],
        [s.with_(walls=None) for s in scans[len(scans) // 2 :]],
        num_points=config.model.num_points,
        batch_size=batch_size,
        num_unlabelled=batch_size if teacher else 0,
        with_teacher_view=teacher,
        seed=0,
        prefetch=False,
    )


def measure(
    method: str,
    scans,
    num_points: int,
    batch_size: int,
    num_steps: int,
    device: str = "cpu",
    model: ModelConfig | None = None,
) -> dict:
    """Median data-prep and train-step seconds of ``method`` on ``device`` (default: small)."""
    config = step_config(method, num_points, batch_size, model)
    device = torch.device(device)
    torch.manual_seed(0)
    state = build_train_state(config, device)
    teacher = method != "supervised"
    stream = step_stream(scans, config)
    refiner, bank = InProcessRefiner(config.semi), PseudoLabelBank()
    data_s, step_s = [], []
    for step in range(num_steps + 1):  # the first step is warm-up, not timed
        t0 = time.perf_counter()
        inputs = stream.batch_at(step)
        t1 = time.perf_counter()
        train_step(state, inputs, config, refiner, bank, step_generator(0, step))
        _wait(device)
        t2 = time.perf_counter()
        if step:
            data_s.append(t1 - t0)
            step_s.append(t2 - t1)
    scans_per_step = batch_size * (2 if teacher else 1)
    return {
        "method": method,
        "scans_per_step": scans_per_step,
        "data_s": float(np.median(data_s)),
        "step_s": float(np.median(step_s)),
        "scans_per_s": scans_per_step / float(np.median(step_s)),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    num_points = 2048 if args.quick else 4096
    num_steps = 3 if args.quick else 8
    batch_size = 2
    rng = np.random.default_rng(0)
    scans = [generate_room("scannet", rng, f"bench{i}") for i in range(6)]
    rows = [measure(m, scans, num_points, batch_size, num_steps) for m in METHODS]
    base = rows[0]["step_s"]
    header = [
        *provenance("1 torch thread"),
        f"model: small preset, {num_points} points, batch {batch_size} labelled "
        f"(+{batch_size} unlabelled for the semi methods), median of {num_steps} steps "
        "after one warm-up",
        "",
        "| method | scans/step | data prep (s) | train step (s) | scans/s | step vs supervised |",
        "|---|---|---|---|---|---|",
    ]
    lines = header + [
        f"| {r['method']} | {r['scans_per_step']} | {r['data_s']:.3f} | {r['step_s']:.3f} | "
        f"{r['scans_per_s']:.2f} | {r['step_s'] / base:.2f}x |"
        for r in rows
    ]
    publish("\n".join(lines), Path(__file__).resolve().parent / "results" / "train_step.md")


if __name__ == "__main__":
    main()
