"""Inference: raw quads of a model, post-processed predictions, the dataset metric.

Also the ``omnipq predict`` and ``omnipq eval`` command handlers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from omnipq.config import EvalConfig, JobConfig, ModelConfig, SemiConfig, check_ranges
from omnipq.data.batch import collate_scans
from omnipq.data.scan import Scan
from omnipq.training.records import EvalResult

log = logging.getLogger(__name__)

# Inference samples every scan with this seed, so a prediction is reproducible.
PREDICT_SEED = 0
POINT_CLOUD_SUFFIXES = (".ply", ".pcd")
# The test-time refit: scans are subsampled (seeded by scan id) to REFINE_POINTS and the
# mixture is fitted to each quad's nearest quarter of them, with the extent rule. Fixed
# rather than the run's semi settings, which are sized for the model's sampled views. Chosen
# on 10 demo val scans (candidates 1024 / 2048 / 4096 / 6000 / 10000 of 16384 points gave
# F1 0.25 / 0.38 / 0.43 / 0.42 / 0.29 at 5 steps; benchmarks/results/refine_tuning.md).
REFINE_POINTS = 16384
REFINE_FILTER = SemiConfig(gmf_size_rule="extent", gmf_num_candidates=REFINE_POINTS // 4)


def _device_of(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def _predicted_views(
    model: nn.Module,
    scans: Sequence[Scan],
    model_config: ModelConfig,
    batch_size: int,
    view_seed: int = PREDICT_SEED,
) -> Iterator[tuple[Scan, np.ndarray]]:
    """(the ``model_config.num_points`` view of each scan, sampled with the fixed FPS seed
    ``view_seed``, its (Q, 9) raw final-head quads ``[c, n, w, h, score]`` before NMS), in
    scan order."""
    from omnipq.data.preprocess import sample_scan

    was_training = model.training
    model.eval()
    device = _device_of(model)
    try:
        for start in range(0, len(scans), batch_size):
            chunk = [
                sample_scan(s, model_config.num_points, view_seed)
                for s in scans[start : start + batch_size]
            ]
            with torch.no_grad():
                quads = model(collate_scans(chunk).points.to(device)).final.as_quads()
            yield from zip(chunk, quads.cpu().numpy(), strict=True)
    finally:
        model.train(was_training)


def predict_views(
    model: nn.Module,
    scans: Sequence[Scan],
    model_config: ModelConfig,
    batch_size: int = 4,
    view_seed: int = PREDICT_SEED,
) -> dict[str, tuple[np.ndarray, Scan]]:
    """scan_id -> ((Q, 9) raw quads, the view they were predicted from); the views are what
    the support filter reads (:func:`drop_unsupported`)."""
    return {
        view.scan_id: (quads, view)
        for view, quads in _predicted_views(model, scans, model_config, batch_size, view_seed)
    }


def predict_raw(
    model: nn.Module,
    scans: Sequence[Scan],
    model_config: ModelConfig,
    batch_size: int = 4,
    view_seed: int = PREDICT_SEED,
) -> dict[str, np.ndarray]:
    """scan_id -> (Q, 9) raw final-head quads ``[c, n, w, h, score]`` (before NMS).

    Each scan is first sampled to ``model_config.num_points`` with the FPS seed ``view_seed``.
    """
    return {
        view.scan_id: quads
        for view, quads in _predicted_views(model, scans, model_config, batch_size, view_seed)
    }


def refine_predictions(
    scan: Scan, kept: np.ndarray, eval_config: EvalConfig, refit: SemiConfig = REFINE_FILTER
) -> np.ndarray:
    """(P, 9) kept walls -> (P', 9) refitted ``eval_config.refine_steps`` times to the scan's
    points (:func:`omnipq.semi.gmf.refine_walls_iteratively` with the filter and size rule of
    ``refit``, scores kept), then NMS again: duplicates of one wall converge onto it and
    merge. A no-op for 0 steps."""
    from omnipq.data.preprocess import ensure_normals
    from omnipq.evaluation.metric import postprocess_quads
    from omnipq.semi.gmf import refine_walls_iteratively
    from omnipq.training.data import presample

    if eval_config.refine_steps <= 0 or len(kept) == 0:
        return kept
    scan = ensure_normals(presample(scan, REFINE_POINTS))
    quads = refine_walls_iteratively(
        torch.from_numpy(scan.points).float(),
        torch.from_numpy(scan.normals).float(),
        torch.from_numpy(np.ascontiguousarray(kept[:, :8])).float(),
        refit,
        eval_config.refine_steps,
    ).quads
    refined = np.concatenate([quads.numpy(), kept[:, 8:9]], axis=1).astype(kept.dtype)
    return postprocess_quads(refined, eval_config)


def drop_unsupported(view: Scan, kept: np.ndarray, eval_config: EvalConfig) -> np.ndarray:
    """(P, 9) kept walls -> the ones whose face has in-plane points of ``view`` in at least
    ``eval_config.min_coverage`` of its cells (a no-op at 0). ``view`` is the sample the
    model predicted from (:func:`predict_views`), so the coverage is the one
    ``semi.support_weight`` trains on."""
    from omnipq.data.preprocess import ensure_normals
    from omnipq.semi.support import quad_point_coverage

    if eval_config.min_coverage <= 0 or len(kept) == 0:
        return kept
    view = ensure_normals(view)
    coverage = quad_point_coverage(
        torch.from_numpy(view.points).double()[None],
        torch.from_numpy(view.normals).double()[None],
        torch.from_numpy(np.ascontiguousarray(kept[:, :8])).double()[None],
    )[0]
    return kept[coverage.numpy() >= eval_config.min_coverage]


def postprocess_scan(
    scan: Scan,
    raw: np.ndarray,
    view: Scan,
    eval_config: EvalConfig,
    refit: SemiConfig = REFINE_FILTER,
) -> np.ndarray:
    """(Q, 9) raw quads of ``scan``, predicted from ``view`` -> (P, 9) walls: the protocol's
    score threshold and NMS, then the refit to the whole scan (``eval_config.refine_steps``
    > 0) and the support filter on the view (``eval_config.min_coverage`` > 0), both beyond
    the protocol and off by default."""
    from omnipq.evaluation.metric import postprocess_quads

    kept = refine_predictions(scan, postprocess_quads(raw, eval_config), eval_config, refit)
    return drop_unsupported(view, kept, eval_config)


def predict_scan(
    model: nn.Module, scan: Scan, model_config: ModelConfig, eval_config: EvalConfig
) -> np.ndarray:
    """(P, 9) walls of one scan (:func:`postprocess_scan`), highest score first."""
    raw, view = predict_views(model, [scan], model_config, batch_size=1)[scan.scan_id]
    return postprocess_scan(scan, raw, view, eval_config)


def evaluate_model(
    model: nn.Module,
    scans: Sequence[Scan],
    model_config: ModelConfig,
    eval_config: EvalConfig,
    batch_size: int = 4,
    refit: SemiConfig = REFINE_FILTER,
    view_seed: int = PREDICT_SEED,
) -> EvalResult:
    """The layout metric of ``model`` on the labelled ``scans`` (unlabelled ones are skipped);
    ``refit``: see :func:`refine_predictions`. ``view_seed``: the FPS seed of the one view
    each scan is scored on; the protocol's is PREDICT_SEED, others measure how much a score
    owes to that one sample (benchmarks/view_f1.py)."""
    from omnipq.evaluation.metric import evaluate_layouts

    labelled = [s for s in scans if s.walls is not None]
    if not labelled:
        raise ValueError("evaluate_model: no labelled scans to evaluate on")
    if eval_config.refine_steps > 0 or eval_config.min_coverage > 0:
        views = predict_views(model, labelled, model_config, batch_size, view_seed)
        predictions = {
            s.scan_id: postprocess_scan(s, *views[s.scan_id], eval_config, refit) for s in labelled
        }
    else:
        predictions = predict_raw(model, labelled, model_config, batch_size, view_seed)
    ground_truth = {s.scan_id: s.walls for s in labelled}
    return evaluate_layouts(predictions, ground_truth, eval_config)


def eval_config_from_args(config: EvalConfig, args: argparse.Namespace) -> EvalConfig:
    """``--score-threshold`` / ``--nms-iou`` / ``--refine-steps`` / ``--min-coverage``
    override the checkpoint's eval section."""
    changes = {}
    if getattr(args, "score_threshold", None) is not None:
        changes["score_threshold"] = float(args.score_threshold)
    if getattr(args, "nms_iou", None) is not None:
        changes["nms_iou"] = float(args.nms_iou)
    if getattr(args, "refine_steps", None) is not None:
        changes["refine_steps"] = int(args.refine_steps)
    if getattr(args, "min_coverage", None) is not None:
        changes["min_coverage"] = float(args.min_coverage)
    config = dataclasses.replace(config, **changes)
    check_ranges(config, "eval")
    return config


def read_input_scans(path: str) -> tuple[list[Scan], list[tuple[str, str]]]:
    """One scan file (npz / ply / pcd) or a folder of them: (the scans, the bad files as
    (path, problem)); in a folder bad files are logged and skipped, a single one raises."""
    from omnipq.data.scan import ScanError
    from omnipq.data.store import read_folder, read_scan

    local = Path(path)
    if "://" not in path and local.is_dir():
        report = read_folder(path)
        scans, bad = list(report.scans), list(report.errors)
        for file in sorted(local.iterdir()):
            if file.suffix.lower() in POINT_CLOUD_SUFFIXES:
                try:
                    scans.append(_read_point_cloud(file))
                except ScanError as error:
                    log.warning("skipping %s", error)
                    bad.append((str(file), error.problem))
        if not scans:
            raise FileNotFoundError(f"{path}: no readable .npz/.ply/.pcd scans in this folder")
        return scans, bad
    if local.suffix.lower() in POINT_CLOUD_SUFFIXES:
        return [_read_point_cloud(local)], []
    return [read_scan(path)], []


def _read_point_cloud(path: Path) -> Scan:
    from omnipq.data.pointcloud import load_point_cloud

    return load_point_cloud(str(path))


def inference_model(
    checkpoint: str | Path, weights: str = "auto"
) -> tuple[nn.Module, JobConfig, str]:
    """The model ``predict``, ``eval`` and ``viz`` use, as the training's own validation did:
    ``weights`` ``auto`` takes the EMA teacher when the checkpoint has one.

    Returns:
        (model in eval mode, its job config, the weights taken: ``student`` | ``teacher``)
    """
    from omnipq.training.checkpoint import checkpoint_has_teacher, load_model_for_inference
    from omnipq.training.state import resolve_device

    if weights == "auto":
        weights = "teacher" if checkpoint_has_teacher(checkpoint) else "student"
    model, config = load_model_for_inference(checkpoint, resolve_device("auto"), weights)
    return model, config, weights


def predict_walls(
    model: nn.Module, config: JobConfig, scan: Scan, eval_config: EvalConfig
) -> np.ndarray:
    """(P, 9) walls of a scan as ``omnipq eval`` scores them: :func:`predict_scan` on the
    scan presampled as the training presampled its scans, so the model sees the same view."""
    from omnipq.training.data import presample

    return predict_scan(
        model, presample(scan, config.data.presample_points), config.model, eval_config
    )


def run_predict(args: argparse.Namespace) -> int:
    """``omnipq predict --checkpoint CK --input PATH --output P.json``."""
    from omnipq.evaluation.predictions import write_predictions

    model, config, weights = inference_model(args.checkpoint, getattr(args, "weights", "auto"))
    eval_config = eval_config_from_args(config.eval, args)
    scans, bad = read_input_scans(args.input)
    predictions = {s.scan_id: predict_walls(model, config, s, eval_config) for s in scans}
    write_predictions(args.output, predictions)
    total = sum(len(p) for p in predictions.values())
    summary = {
        "output": str(args.output),
        "num_scans": len(scans),
        "num_walls": total,
        "num_bad_files": len(bad),
        "bad_files": [f"{file}: {problem}" for file, problem in bad],
    }
    print(json.dumps({**summary, "weights": weights}))
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """``omnipq eval --checkpoint CK --data DIR``: prints the metric JSON (as ``omnipq score``)."""
    from omnipq.data.store import read_folder
    from omnipq.training.data import validation_scans

    model, config, weights = inference_model(args.checkpoint, getattr(args, "weights", "auto"))
    eval_config = eval_config_from_args(config.eval, args)
    report = read_folder(args.data)
    if report.errors:
        # As ``omnipq score``: a score over part of the set would look like one over all of it.
        path, problem = report.errors[0]
        raise ValueError(
            f"{args.data}: {report.num_bad} unreadable scans (first: {path}: {problem})"
        )
    unlabelled = sum(s.walls is None for s in report.scans)
    # Presampled as the training presampled its validation scans (all of them here), so a
    # run's own validation and this command give the same numbers on the same folder.
    scans = validation_scans(report.scans, dataclasses.replace(config.data, max_val_scans=0))
    result = evaluate_model(model, scans, config.model, eval_config)
    result = dataclasses.replace(
        result, extra={**result.extra, "num_unlabelled_skipped": unlabelled, "weights": weights}
    )
    print(json.dumps(result.as_dict()))
    return 0
