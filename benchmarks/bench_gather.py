"""Row gathers: ``index_select`` against advanced indexing, on speed and on repeatability.

    .venv/bin/python benchmarks/bench_gather.py [--quick] [--out FILE]

``omnipq.model.pointnet2.gather_points`` picks the rows of every ball-query group. Its
backward adds the gradients of rows picked many times. With advanced indexing
(``flat[index]``) the CPU adds them with atomic float adds split across threads, so with
two torch threads their order, and the last bits, follow thread timing whenever the
threads' halves of the index share rows: always for one scan, whose rows both threads add
into at once; for a batch of three, the middle scan's rows, which the two threads reach
at different times unless the machine's load shifts them. ``index_select`` adds them in
index order. Side by side in one run:

1. the gather alone, forward + backward, at the small and paper presets' second grouping
   (the second level's groups of the first level's features, one scan): best time per
   call, and how many of R repeats differ in any bit from the first;
2. the small model's forward + backward on a batch of three rooms with one and two
   threads, each repeat from the same weights and dropout seed: how many repeats'
   gradients differ from the first's, the step time, and whether on one thread the two
   gathers give the same gradient bits (the grids train on one).

The table is printed and written to ``benchmarks/results/gather.md`` (or ``--out``: the
same run beside other work, where the load shifts the threads' timing).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_model import preset, room_batch  # noqa: E402
from harness import best_time, provenance, publish  # noqa: E402

import omnipq.model.pointnet2 as pointnet2  # noqa: E402
import omnipq.model.pq_transformer as pq_transformer  # noqa: E402
from omnipq.config import LossConfig  # noqa: E402
from omnipq.losses.supervised import layout_loss  # noqa: E402
from omnipq.model.pq_transformer import build_model  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "gather.md"
BATCH = 3  # rooms per model step (the resume test's two labelled scans and one unlabelled)


def advanced_indexing(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``gather_points`` as it was before: (B, N, C), (B, ...) long -> (B, ..., C)."""
    batch, num_points, channels = features.shape
    offset = (torch.arange(batch) * num_points).view(batch, *([1] * (idx.dim() - 1)))
    flat = features.reshape(batch * num_points, channels)
    return flat[(idx + offset).reshape(-1)].view(*idx.shape, channels)


GATHERS: dict[str, Callable] = {
    "index_select (omnipq)": pointnet2.gather_points,
    "advanced indexing": advanced_indexing,
}


def differing(results: list[torch.Tensor]) -> int:
    """How many of ``results[1:]`` differ in any bit from ``results[0]``."""
    return sum(not torch.equal(results[0], r) for r in results[1:])


def bench_op(name: str, gather: Callable, repeats: int) -> dict:
    """The preset's second grouping: S groups of K rows of the N x C features that the
    first level put out, for one scan."""
    config = preset(name)
    first, second = config.set_abstraction[:2]
    n, c = first.num_centers, first.mlp[-1]
    s, k = second.num_centers, second.num_neighbors
    generator = torch.Generator().manual_seed(0)
    feats = torch.randn(1, n, c, generator=generator, requires_grad=True)
    idx = torch.randint(0, n, (1, s, k), generator=generator)
    weight = torch.randn(1, s, k, c, generator=generator)

    def step() -> torch.Tensor:
        feats.grad = None
        (gather(feats, idx) * weight).sum().backward()
        return feats.grad.clone()

    row = dict(shape=f"{n} x {c} -> {s} x {k}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        row[f"ms_{threads}"] = 1e3 * best_time(step, repeats)
        row[f"differ_{threads}"] = differing([step() for _ in range(repeats + 1)])
    return row


def bench_model_grads(gather: Callable, threads: int, repeats: int) -> dict:
    """The small model's gradients on three rooms, ``repeats + 1`` times."""
    pointnet2.gather_points = pq_transformer.gather_points = gather
    try:
        torch.set_num_threads(threads)
        config = preset("small")
        torch.manual_seed(0)
        model = build_model(config).train()
        points, walls, mask = room_batch(BATCH, config.num_points)
        labelled = torch.ones(BATCH, dtype=torch.bool)
        plan = model.plan_sampling(points)

        def step() -> torch.Tensor:
            torch.manual_seed(1)  # the same dropout masks every time
            model.zero_grad(set_to_none=True)
            layout_loss(model(points, plan), walls, mask, labelled, LossConfig()).total.backward()
            return torch.cat([p.grad.reshape(-1) for p in model.parameters()])

        seconds = best_time(step, repeats)
        grads = [step() for _ in range(repeats + 1)]
        return dict(s_step=seconds, differ=differing(grads), grad=grads[0])
    finally:
        pointnet2.gather_points = pq_transformer.gather_points = GATHERS["index_select (omnipq)"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--out", type=Path, default=RESULTS, help="where the table goes")
    args = parser.parse_args()
    repeats = 5 if args.quick else 20
    lines = [
        "## Row gathers: index_select against advanced indexing",
        "",
        *provenance(),
        "",
        f"1. The gather alone on one scan, forward + backward (best of {repeats}; 'differ': "
        f"repeats of {repeats} that differ in any bit from the first):",
        "",
        "| preset | gather | shape | 1 thread ms | 2 threads ms | differ, 1 thread | "
        "differ, 2 threads |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in ("small", "paper"):
        for label, gather in GATHERS.items():
            row = bench_op(name, gather, repeats)
            lines.append(
                f"| {name} | {label} | {row['shape']} | {row['ms_1']:.2f} | {row['ms_2']:.2f} "
                f"| {row['differ_1']} | {row['differ_2']} |"
            )
    model_repeats, rounds = (3, 1) if args.quick else (10, 3)
    lines += [
        "",
        f"2. The small model's forward + backward on {BATCH} rooms (the gathers alternated over "
        f"{rounds} rounds of {model_repeats} repeats: the best step time, and how many repeats "
        "of a round differ in any bit from its first, summed over the rounds):",
        "",
        "| gather | threads | s per step | differ |",
        "|---|---|---|---|",
    ]
    first_grads = {}
    for threads in (1, 2):
        best, differ = dict.fromkeys(GATHERS, float("inf")), dict.fromkeys(GATHERS, 0)
        for _ in range(rounds):
            for label, gather in GATHERS.items():
                row = bench_model_grads(gather, threads, model_repeats)
                first_grads[label, threads] = row["grad"]
                best[label] = min(best[label], row["s_step"])
                differ[label] += row["differ"]
        for label in GATHERS:
            lines.append(f"| {label} | {threads} | {best[label]:.3f} | {differ[label]} |")
    same = torch.equal(*(first_grads[label, 1] for label in GATHERS))
    lines += [
        "",
        f"On one thread (as the grids train) the two gathers' gradients are the same bits: {same}.",
    ]
    publish("\n".join(lines), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
