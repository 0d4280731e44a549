"""The predictions file and ``omnipq score``.

Format (JSON)::

    {"scans": [{"scan_id": "scene0000_00",
                "walls": [[cx, cy, cz, nx, ny, nz, w, h, score], ...]}, ...]}

Local paths and URLs (``s3://...``) both work. Every error names the file.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from dataclasses import replace

import fsspec
import numpy as np

from omnipq.config import EvalConfig, check_ranges
from omnipq.data.store import read_folder, resolve_location
from omnipq.evaluation.metric import PRED_DIM, evaluate_layouts
from omnipq.training.records import EvalResult

log = logging.getLogger(__name__)


class PredictionsError(ValueError):
    """A malformed predictions file; the message names the file and the problem."""

    def __init__(self, source: str, problem: str):
        super().__init__(f"{source}: {problem}")
        self.source = source
        self.problem = problem


def predictions_to_json(predictions: Mapping[str, np.ndarray]) -> dict:
    """scan_id -> (P, 9) -> the JSON document (scans sorted by id)."""
    scans = []
    for scan_id in sorted(predictions):
        walls = np.asarray(predictions[scan_id], dtype=np.float64).reshape(-1, PRED_DIM)
        scans.append({"scan_id": scan_id, "walls": [[float(v) for v in row] for row in walls]})
    return {"scans": scans}


def predictions_from_json(document, source: str) -> dict[str, np.ndarray]:
    """The JSON document -> scan_id -> (P, 9) float64. Raises PredictionsError naming ``source``."""
    if not isinstance(document, dict) or not isinstance(document.get("scans"), list):
        raise PredictionsError(source, 'expected an object {"scans": [...]}')
    out: dict[str, np.ndarray] = {}
    for index, entry in enumerate(document["scans"]):
        where = f"scans[{index}]"
        if not isinstance(entry, dict):
            raise PredictionsError(source, f"{where} is not an object")
        scan_id = entry.get("scan_id")
        if not isinstance(scan_id, str) or not scan_id:
            raise PredictionsError(source, f"{where} has no string 'scan_id'")
        if scan_id in out:
            raise PredictionsError(source, f"{where}: scan_id {scan_id!r} appears twice")
        walls = entry.get("walls")
        if not isinstance(walls, list):
            raise PredictionsError(source, f"{where} ({scan_id}) has no list 'walls'")
        for row_index, row in enumerate(walls):
            valid = (
                isinstance(row, list)
                and len(row) == PRED_DIM
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row)
            )
            if not valid:
                raise PredictionsError(
                    source,
                    f"{where} ({scan_id}) wall {row_index} is not a list of {PRED_DIM} numbers "
                    "[cx, cy, cz, nx, ny, nz, w, h, score]",
                )
            if not all(math.isfinite(v) for v in row):
                raise PredictionsError(source, f"{where} ({scan_id}) wall {row_index} has NaN/inf")
            if row[6] < 0 or row[7] < 0:  # a width or height, as the protocol's boxes read it
                raise PredictionsError(
                    source,
                    f"{where} ({scan_id}) wall {row_index} has size w={row[6]}, h={row[7]}; "
                    "both must be >= 0",
                )
        out[scan_id] = np.asarray(walls, dtype=np.float64).reshape(-1, PRED_DIM)
    return out


def write_predictions(
    path: str, predictions: Mapping[str, np.ndarray], fs: fsspec.AbstractFileSystem | None = None
) -> str:
    """Write the predictions file; returns its path."""
    fs, inner = resolve_location(path, fs)
    parent = inner.rsplit("/", 1)[0] if "/" in inner else ""
    if parent:
        fs.makedirs(parent, exist_ok=True)
    fs.pipe_file(inner, json.dumps(predictions_to_json(predictions)).encode())
    return path


def read_predictions(
    path: str, fs: fsspec.AbstractFileSystem | None = None
) -> dict[str, np.ndarray]:
    """Read and validate a predictions file -> scan_id -> (P, 9) float64."""
    fs, inner = resolve_location(path, fs)
    try:
        raw = fs.cat_file(inner)
    except FileNotFoundError as err:
        raise PredictionsError(path, "file not found") from err
    except OSError as err:
        raise PredictionsError(path, f"cannot read file ({err})") from err
    try:
        document = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PredictionsError(path, f"not valid JSON ({err})") from err
    return predictions_from_json(document, path)


def score_predictions(
    predictions: Mapping[str, np.ndarray],
    data_folder: str,
    config: EvalConfig,
    source: str = "predictions",
) -> EvalResult:
    """Score predictions against the labelled scans of a folder.

    Labelled scans without predictions count as zero predictions, with a warning and their
    number in ``extra['num_without_predictions']``. A prediction for a scan
    the folder lacks is an error; one for an unlabelled scan is skipped with a warning
    (counted in ``extra['num_unlabelled_skipped']``). Unreadable scans are an error: a
    score over part of the set would look like a score over all of it.
    """
    report = read_folder(data_folder)
    if report.errors:
        first_path, first_problem = report.errors[0]
        raise PredictionsError(
            data_folder,
            f"{report.num_bad} unreadable scans (first: {first_path}: {first_problem})",
        )
    ground_truth = {s.scan_id: s.walls for s in report.scans if s.walls is not None}
    unlabelled = {s.scan_id for s in report.scans if s.walls is None}
    unknown = sorted(set(predictions) - set(ground_truth) - unlabelled)
    if unknown:
        shown = ", ".join(unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise PredictionsError(source, f"{len(unknown)} scans are not in {data_folder}: {shown}")
    skipped = sorted(set(predictions) & unlabelled)
    if skipped:
        log.warning("%s: %d predicted scans are unlabelled, not scored", source, len(skipped))
    if not ground_truth:
        raise PredictionsError(data_folder, "no labelled scans to score against")
    scored = {k: v for k, v in predictions.items() if k in ground_truth}
    missing = len(ground_truth) - len(scored)
    if missing:
        # Counted as scans with no wall predicted, which is the protocol; but a file that
        # covers part of the folder is more often a partial run than an empty prediction.
        log.warning(
            "%s: %d of the %d labelled scans in %s have no predictions; scored as no walls",
            source,
            missing,
            len(ground_truth),
            data_folder,
        )
    result = evaluate_layouts(scored, ground_truth, config)
    return replace(
        result,
        extra={"num_unlabelled_skipped": len(skipped), "num_without_predictions": missing},
    )


def run_score(args) -> int:
    """``omnipq score --predictions P.json --data DIR``: print one JSON object of the metric.

    ``args``: ``.predictions``, ``.data``, optional ``.score_threshold``, ``.nms_iou``.
    Raises PredictionsError / ScanError (ValueError) on bad input; the CLI prints them.
    """
    config = EvalConfig()
    overrides = {
        name: getattr(args, name)
        for name in ("score_threshold", "nms_iou")
        if getattr(args, name, None) is not None
    }
    config = replace(config, **overrides)
    check_ranges(config, "eval")
    predictions = read_predictions(args.predictions)
    result = score_predictions(predictions, args.data, config, source=args.predictions)
    print(json.dumps(result.as_dict()))
    return 0
