"""The distributed entry point: ``python -m omnipq.job --config jobs/smoke.toml``.

Works directly (starts a fresh local Ray cluster, or joins ``ray.address`` /
``RAY_ADDRESS``) and under
``ray job submit --working-dir . -- python -m omnipq.job --config ...`` (joins the
job's cluster). Prints the run summary as one ``OMNIPQ_SUMMARY {json}`` line,
writes ``<run_dir>/summary.json`` and exits 0 only when training finished.

A job file may carry a ``[synthesize]`` table (:class:`omnipq.config.SynthSpec`): each
entry names a data folder key and the synthetic rooms to generate there when it is
missing. The local ``omnipq train`` reads it the same way.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import replace
from pathlib import Path

from omnipq.config import JobConfig, load_job
from omnipq.data.synth import ensure_synthetic_data

log = logging.getLogger("omnipq.job")


def output_root(cwd: Path | None = None) -> Path:
    """Where relative output folders (``run.out_dir``, ``ray.storage_path``) resolve.

    The cwd, except under ``ray job submit --working-dir``: there the cwd is the upload's
    package copy (``.../_ray_pkg_<content hash>``), which a changed file replaces (so a
    rerun would not find its checkpoints) and the Ray session deletes. There: ~/omnipq.
    """
    cwd = cwd or Path.cwd()
    if any(part.startswith("_ray_pkg_") for part in cwd.parts):
        return Path.home() / "omnipq"
    return cwd


def absolute_local_paths(config: JobConfig, cwd: Path | None = None) -> JobConfig:
    """Local data and output folders as absolute paths: Ray workers have another cwd.

    Data resolves against the cwd (files uploaded with the working dir live there);
    outputs against :func:`output_root`.
    """
    cwd = cwd or Path.cwd()
    outputs = output_root(cwd)

    def fix(location: str, root: Path = cwd) -> str:
        if not location or "://" in location:
            return location
        return str((root / Path(location).expanduser()).resolve())

    data = replace(
        config.data,
        train=fix(config.data.train),
        val=fix(config.data.val),
        unlabelled=fix(config.data.unlabelled),
    )
    run = replace(config.run, out_dir=fix(config.run.out_dir, outputs))
    ray_section = replace(config.ray, storage_path=fix(config.ray.storage_path, outputs))
    return replace(config, data=data, run=run, ray=ray_section)


def connect_ray(config: JobConfig) -> None:
    """Join ``ray.address`` / ``RAY_ADDRESS`` (``ray job submit`` sets it) or start Ray locally."""
    import ray

    if ray.is_initialized():
        return
    if config.ray.address:
        ray.init(address=config.ray.address)
    elif os.environ.get("RAY_ADDRESS"):
        ray.init()
    else:
        kwargs = {}
        if config.ray.object_store_memory_mb:
            kwargs["object_store_memory"] = config.ray.object_store_memory_mb * 2**20
        # "local": a fresh cluster, never a stale one recorded in /tmp/ray.
        ray.init(address="local", **kwargs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m omnipq.job", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--config", required=True, help="job TOML file (jobs/*.toml)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set train.num_steps=4 (repeatable)",
    )
    parser.add_argument("--no-eval", action="store_true", help="skip the evaluation on data.val")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from omnipq.distributed.trainer import check_inputs, run_training, write_summary

    # Bad input ends the job here with one line; what fails later (in training, in the
    # evaluation) keeps its traceback.
    try:
        config, specs = load_job(args.config, args.set)
        config = absolute_local_paths(config)
        ensure_synthetic_data(config.data, specs)
        pools = check_inputs(config, evaluate=not args.no_eval)
    except (ValueError, OSError) as error:  # a bad job file, a missing folder, no scans
        print(f"error: {error}", file=sys.stderr)
        return 2
    connect_ray(config)
    summary = run_training(config, evaluate=not args.no_eval, pools=pools)
    path = write_summary(summary, config)
    print("OMNIPQ_SUMMARY " + json.dumps(summary.as_dict()), flush=True)
    print(f"summary written to {path}", flush=True)
    done = summary.steps >= config.train.num_steps
    if not done:
        print(
            f"error: run stopped at step {summary.steps} of {config.train.num_steps}",
            file=sys.stderr,
        )
    if "error" in summary.eval:
        print(f"error: the evaluation failed: {summary.eval['error']}", file=sys.stderr)
    return 0 if done and "error" not in summary.eval else 1


if __name__ == "__main__":
    raise SystemExit(main())
