"""Supervised quality of the small model: F1 on held-out synthetic rooms, and its learning curve.

Trains ``omnipq train --config JOB`` (100 % labels, the job's data) unless ``--from-run``
names a finished run folder, then reads that run's ``metrics.jsonl`` evaluations and writes
``benchmarks/results/supervised.md`` and ``benchmarks/results/supervised_curve.png``
(precision, recall, F1 and strict F1 against the step).

    .venv/bin/python benchmarks/bench_supervised.py --config jobs/supervised.toml
    .venv/bin/python benchmarks/bench_supervised.py --from-run runs/supervised
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


def read_evaluations(run_dir: Path) -> list[dict]:
    """The run's ``kind == "eval"`` records by step (a resumed run may repeat one: last wins)."""
    by_step: dict[int, dict] = {}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") == "eval":
            by_step[int(record["step"])] = record
    return [by_step[s] for s in sorted(by_step)]


def plot_curve(evaluations: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [e["step"] for e in evaluations]
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for key, style in (("f1", "-o"), ("strict_f1", "--o"), ("precision", ":"), ("recall", ":")):
        if all(key in e for e in evaluations):
            ax.plot(steps, [100 * e[key] for e in evaluations], style, label=key, markersize=3)
    ax.axhline(60, color="grey", lw=0.8, ls="-.", label="target F1 60")
    ax.set_xlabel("training step (batch 4)")
    ax.set_ylabel("%  (held-out val)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(evaluations: list[dict], summary: dict, command: str, run_dir: Path) -> str:
    trained = datetime.datetime.fromtimestamp((run_dir / "metrics.jsonl").stat().st_mtime)
    lines = [
        f"Command: `{command}`  ",
        f"date: {datetime.datetime.now().isoformat(timespec='seconds')} (run folder {run_dir}, "
        f"trained until {trained.isoformat(timespec='seconds')})  ",
        f"machine: {platform.platform()}, device {summary.get('device', 'cpu')}  ",
        f"run: {summary.get('run')}, {summary.get('steps')} steps in "
        f"{summary.get('seconds', 0) / 60:.1f} min ({summary.get('scans_per_second', 0):.2f} "
        f"scans/s), {summary.get('num_labelled')} labelled train scans, "
        f"{summary.get('num_val')} val scans",
        "",
        "| step | precision | recall | F1 | strict F1 | predictions | GT walls |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in evaluations:
        lines.append(
            f"| {e['step']} | {e['precision']:.3f} | {e['recall']:.3f} | **{e['f1']:.3f}** | "
            f"{e.get('strict_f1', float('nan')):.3f} | {e.get('num_pred', '-')} | "
            f"{e.get('num_gt', '-')} |"
        )
    lines += ["", "![learning curve](supervised_curve.png)", ""]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="jobs/supervised.toml")
    parser.add_argument("--from-run", help="a finished run folder: only report it")
    parser.add_argument("--set", action="append", default=[], help="passed to omnipq train")
    args = parser.parse_args()
    if args.from_run:
        run_dir = Path(args.from_run)
        command = f"python benchmarks/bench_supervised.py --from-run {args.from_run}"
    else:
        from omnipq.config import load_config, parse_overrides

        config = load_config(args.config, parse_overrides(args.set))
        run_dir = Path(config.run.out_dir) / config.run.name
        # A fresh training each time the benchmark runs (the run folder may hold the last one).
        train = [
            sys.executable,
            "-m",
            "omnipq.cli",
            "train",
            "--config",
            args.config,
            "--overwrite",
        ]
        for item in args.set:
            train += ["--set", item]
        subprocess.run(train, check=True, cwd=REPO)
        command = (
            "python benchmarks/bench_supervised.py --config "
            + args.config
            + "".join(f" --set {item}" for item in args.set)
        )
    evaluations = read_evaluations(run_dir)
    if not evaluations:
        print(f"{run_dir}/metrics.jsonl holds no evaluation", file=sys.stderr)
        return 1
    summary_path = run_dir / "metrics.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    RESULTS.mkdir(parents=True, exist_ok=True)
    plot_curve(evaluations, RESULTS / "supervised_curve.png", f"{summary.get('run', run_dir.name)}")
    (RESULTS / "supervised.md").write_text(markdown(evaluations, summary, command, run_dir))
    print(json.dumps(evaluations[-1], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
