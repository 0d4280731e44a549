"""The test-time refit of predicted walls (``eval.refine_steps``), scored side by side.

For one checkpoint and one or more labelled folders, the standard and the strict one-to-one
metric of: the model's walls as they are; refitted 1 / 3 / 5 ... times with the extent rule
(``omnipq eval --refine-steps N``); refitted with the paper's Sec. III-B re-estimation
(mean centre, quantile sizes) instead, to show why the extent rule is used. Writes a
markdown table and the numbers as JSON.

    python benchmarks/bench_refine.py runs/demo/checkpoint.pt --data data/demo/val \
        data/demo/test --steps 0 1 3 5 --out benchmarks/results/refine.md
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import torch

from omnipq.data.store import read_folder
from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
from omnipq.training.data import validation_scans
from omnipq.training.predict import REFINE_FILTER, evaluate_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--data", nargs="+", required=True, help="labelled folders")
    parser.add_argument("--steps", nargs="+", type=int, default=[0, 1, 3, 5])
    parser.add_argument("--out", default="benchmarks/results/refine.md")
    parser.add_argument(
        "--candidates",
        nargs="*",
        type=int,
        default=[],
        help="also the extent rule at the most steps with these gmf_num_candidates",
    )
    parser.add_argument("--num-scans", type=int, default=0, help="the first N scans only")
    args = parser.parse_args()
    torch.set_num_threads(1)

    weights = "teacher" if checkpoint_has_teacher(args.checkpoint) else "student"
    model, config = load_model_for_inference(args.checkpoint, "cpu", weights)
    paper_rule = dataclasses.replace(REFINE_FILTER, gmf_size_rule="quantile")
    variants = [(f"extent rule, {n} steps" if n else "model", n, REFINE_FILTER) for n in args.steps]
    variants.append((f"Sec. III-B rule, {max(args.steps)} steps", max(args.steps), paper_rule))
    for k in args.candidates:
        refit = dataclasses.replace(REFINE_FILTER, gmf_num_candidates=k)
        variants.append(
            (f"extent rule, {max(args.steps)} steps, {k} candidates", max(args.steps), refit)
        )
    rows = []
    for folder in args.data:
        scans = validation_scans(read_folder(folder).scans, config.data)
        scans = scans[: args.num_scans] if args.num_scans else scans
        for name, steps, refit in variants:
            eval_config = dataclasses.replace(config.eval, refine_steps=steps)
            started = time.perf_counter()
            result = evaluate_model(model, scans, config.model, eval_config, refit=refit)
            seconds = (time.perf_counter() - started) / len(scans)
            rows.append(
                {"data": folder, "variant": name, "seconds_per_scan": seconds, **result.as_dict()}
            )
            print(json.dumps(rows[-1]), flush=True)

    lines = [
        f"Test-time refit of `{args.checkpoint}` ({weights} weights), "
        f"{time.strftime('%Y-%m-%d')}, {platform.machine()} CPU, one torch thread.",
        "",
        f"    python benchmarks/bench_refine.py {args.checkpoint} --data {' '.join(args.data)} "
        f"--steps {' '.join(map(str, args.steps))}"
        + (f" --candidates {' '.join(map(str, args.candidates))}" if args.candidates else "")
        + (f" --num-scans {args.num_scans}" if args.num_scans else "")
        + f" --out {args.out}",
        "",
        "Standard metric (duplicates count, so recall can pass 1) and strict one-to-one F1.",
        "",
        "| data | variant | F1 | P | R | strict F1 | strict P | strict R | predictions "
        "| s / scan |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['data']} | {r['variant']} | {r['f1']:.3f} | {r['precision']:.3f} | "
            f"{r['recall']:.3f} | {r['strict_f1']:.3f} | {r['strict_precision']:.3f} | "
            f"{r['strict_recall']:.3f} | {r['num_pred']} | {r['seconds_per_scan']:.2f} |"
        )
    out = Path(args.out)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
