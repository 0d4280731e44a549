"""The ``omnipq`` command line: one subcommand per user task.

Handlers are imported lazily so that ``omnipq --help`` is instant and the
local modes never import Ray.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

DESCRIPTION = """\
omnipq: room layouts (walls as quads) from indoor point clouds, trained with
few labelled scans and many unlabelled ones (Quad Mean Teacher + Gamma Mixture
Filtering on a PQ-Transformer).

typical use:
  omnipq data synth --domain scannet --num-scans 160 --seed 0 --out data/demo/train
  omnipq data synth --domain scannet --num-scans 40 --seed 1 --out data/demo/val
  omnipq train --config jobs/demo.toml
  omnipq eval --checkpoint runs/demo/checkpoint.pt --data data/demo/val
  omnipq predict --checkpoint runs/demo/checkpoint.pt --input scans/ --output pred.json
  python -m omnipq.job --config jobs/smoke.toml      # the Ray service
"""


def _handler(dotted: str):
    """'module:function' -> a callable that imports the module only when run."""
    module_name, function_name = dotted.split(":")

    def run(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(module_name), function_name)(args) or 0

    return run


def _add_postprocess_arguments(parser: argparse.ArgumentParser) -> None:
    """The weights and eval-section overrides ``predict`` and ``eval`` share
    (training.predict reads them)."""
    parser.add_argument(
        "--weights",
        choices=("auto", "student", "teacher"),
        default="auto",
        help="auto: the EMA teacher when the checkpoint has one (as the training's evaluation)",
    )
    parser.add_argument("--score-threshold", type=float, default=None)
    parser.add_argument("--nms-iou", type=float, default=None)
    parser.add_argument(
        "--refine-steps",
        type=int,
        default=None,
        help="refit the kept walls to the scan's points N times (0: off; default: the job's)",
    )
    parser.add_argument(
        "--min-coverage",
        type=float,
        default=None,
        help="drop walls whose face has in-plane points in fewer than this share of its "
        "0.4 m cells (beyond the protocol; 0: off; default: the job's)",
    )


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="omnipq", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    data = commands.add_parser("data", help="generate, convert and inspect scan datasets")
    data_commands = data.add_subparsers(dest="data_command", required=True, metavar="DATA_COMMAND")
    synth = data_commands.add_parser(
        "synth", help="generate synthetic rooms with exact wall labels"
    )
    synth.add_argument("--domain", choices=["scannet", "arkit"], required=True)
    synth.add_argument("--num-scans", type=_positive_int, required=True)
    synth.add_argument("--seed", type=_non_negative_int, default=0)
    synth.add_argument("--out", required=True, help="output folder or s3://bucket/prefix")
    synth.add_argument(
        "--random-yaw",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="rotate every room by a random yaw (or not), whatever the domain does (diagnostics)",
    )
    synth.set_defaults(run=_handler("omnipq.data.synth:run_synth"))

    convert = data_commands.add_parser("convert", help="convert real scans into the npz dataset")
    convert.add_argument("--format", choices=["scannet", "arkit", "pointcloud"], required=True)
    convert.add_argument("--input", required=True, help="a scan file or a folder")
    convert.add_argument("--annotations", default=None, help="ARKitScenes annotation folder")
    convert.add_argument("--out", required=True)
    convert.add_argument("--normals", action="store_true", help="estimate point normals (open3d)")
    convert.add_argument(
        "--overwrite", action="store_true", help="replace scans already in --out (default: skip)"
    )
    convert.set_defaults(run=_handler("omnipq.data.convert:run_convert"))

    stats = data_commands.add_parser("stats", help="print statistics of a dataset folder")
    stats.add_argument("folder")
    stats.set_defaults(run=_handler("omnipq.data.store:run_stats"))

    train = commands.add_parser("train", help="train in the local single-process mode (no Ray)")
    train.add_argument("--config", required=True, help="job TOML file (see jobs/)")
    again = train.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    again.add_argument(
        "--overwrite",
        action="store_true",
        help="start again over a run folder that holds a checkpoint (replaces it and its log)",
    )
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a config value (TOML literal), e.g. --set train.num_steps=50",
    )
    train.set_defaults(run=_handler("omnipq.training.local:run_train"))

    # Listed for --help; main() hands everything after "job" to omnipq.job untouched.
    commands.add_parser(
        "job", help="run a job on Ray: omnipq job --config J.toml (python -m omnipq.job)"
    )

    predict = commands.add_parser("predict", help="predict walls for a scan file or folder")
    predict.add_argument("--checkpoint", required=True)
    predict.add_argument("--input", required=True, help="npz/ply/pcd file or a folder of them")
    predict.add_argument("--output", required=True, help="predictions JSON")
    _add_postprocess_arguments(predict)
    predict.set_defaults(run=_handler("omnipq.training.predict:run_predict"))

    evaluate = commands.add_parser("eval", help="predict and score a labelled dataset")
    evaluate.add_argument("--checkpoint", required=True)
    evaluate.add_argument("--data", required=True)
    _add_postprocess_arguments(evaluate)
    evaluate.set_defaults(run=_handler("omnipq.training.predict:run_eval"))

    score = commands.add_parser("score", help="score a predictions file against a labelled dataset")
    score.add_argument("--predictions", required=True)
    score.add_argument("--data", required=True)
    score.add_argument("--score-threshold", type=float, default=None)
    score.add_argument("--nms-iou", type=float, default=None)
    score.set_defaults(run=_handler("omnipq.evaluation.predictions:run_score"))

    viz = commands.add_parser("viz", help="render a scan with its GT and predicted walls to PNG")
    viz.add_argument("--input", required=True)
    viz.add_argument("--out", required=True)
    viz.add_argument("--predictions", default=None)
    viz.add_argument("--checkpoint", default=None)
    viz.set_defaults(run=_handler("omnipq.viz:run_viz"))

    info = commands.add_parser("model-info", help="parameter counts of the model presets")
    info.add_argument("--preset", choices=["small", "paper"], default=None)
    info.set_defaults(run=_handler("omnipq.model.pq_transformer:run_model_info"))

    experiment = commands.add_parser(
        "experiment", help="run the resumable semi/omni-supervised experiment grid"
    )
    experiment.add_argument("--grid", required=True, help="grid TOML (see benchmarks/grids/)")
    experiment.add_argument("--out", default="benchmarks/results/cells")
    experiment.add_argument("--only", default=None, help="run only cells whose name contains this")
    experiment.add_argument("--max-hours", type=float, default=2.0)
    experiment.add_argument("--summarize", action="store_true", help="only write the tables")
    experiment.add_argument(
        "--students",
        action="store_true",
        help="score the student weights of finished cells that had a teacher, then the tables",
    )
    experiment.set_defaults(run=_handler("omnipq.experiments:run_experiment"))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["job"]:
        return importlib.import_module("omnipq.job").main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.run(args))
    except (ValueError, FileNotFoundError, OSError) as error:
        # Data, config and checkpoint errors carry a message naming the file; no traceback.
        if args.verbose:
            raise
        print(f"omnipq: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
