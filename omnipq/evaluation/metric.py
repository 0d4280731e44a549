"""The layout F1 (PQ-Transformer / Omni-PQ protocol) and its strict one-to-one variant.

Protocol (reference_implementations.md, "Evaluation"):
1. predictions -> thin boxes, 3D NMS at IoU 0.25 by score, keep score > 0.5;
2. corners ``c +- (w/2) t +- (h/2) z`` in the fixed order of :mod:`omnipq.geometry.quads`;
3. a prediction is a true positive if some GT wall has all four corresponding corners
   within 0.4 m (Euclidean, per corner), in the direct or the mirrored corner order;
   duplicates of one wall all count (standard), or each GT wall at most once (strict);
4. counts pooled over scenes: P = TP / #pred, R = TP / #GT walls, F1 = 2PR / (P + R)
   (walls only, as Omni-PQ; PQ-Transformer's ScanNet recall counted every SceneCAD
   polygon, floors and ceilings included).

Pure numpy; no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from omnipq.config import EvalConfig
from omnipq.evaluation.nms import SCORE, nms_walls
from omnipq.geometry.quads import MIRRORED_CORNER_ORDER, normalize_horizontal, quad_corners
from omnipq.training.records import EvalResult

PRED_DIM = 9  # [cx, cy, cz, nx, ny, nz, w, h, score]


def _as_quads(quads: np.ndarray, min_cols: int, name: str) -> np.ndarray:
    quads = np.asarray(quads, dtype=np.float64)
    if quads.size == 0:
        return np.zeros((0, max(min_cols, quads.shape[-1] if quads.ndim == 2 else 0)))
    if quads.ndim != 2 or quads.shape[1] < min_cols:
        raise ValueError(f"{name} has shape {quads.shape}, expected (n, {min_cols})")
    return quads


def postprocess_quads(quads: np.ndarray, config: EvalConfig) -> np.ndarray:
    """Step 1 of the protocol: (Q, 9) raw proposals -> (P, 9) kept quads, highest score first.

    Thresholding before NMS gives the same set as NMS then thresholding: greedy NMS
    decides a quad using only higher-scored quads, all of which pass the threshold too.
    It is only cheaper.
    """
    quads = _as_quads(quads, PRED_DIM, "predictions")
    confident = quads[quads[:, SCORE] > config.score_threshold]
    keep = nms_walls(confident, config.nms_iou, config.wall_thickness)
    return confident[keep]


def corner_distance_matrix(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(P, >=8), (G, 8) -> (P, G): the worst of the four corner distances, taking the better
    of the direct and the mirrored corner order (so the normal's sign does not matter).

    Predicted normals are projected to the horizontal plane and renormalised first: a quad
    is defined by a horizontal unit normal, and the corners assume one.
    """
    pred = np.array(pred[:, :8], dtype=np.float64)
    gt = np.array(gt[:, :8], dtype=np.float64)
    pred[:, 3:6] = normalize_horizontal(pred[:, 3:6])
    gt[:, 3:6] = normalize_horizontal(gt[:, 3:6])
    pred_corners = quad_corners(pred)  # (P, 4, 3)
    gt_corners = quad_corners(gt)  # (G, 4, 3)
    diff = pred_corners[:, None] - gt_corners[None]  # (P, G, 4, 3)
    direct = np.linalg.norm(diff, axis=-1).max(axis=-1)  # (P, G)
    mirrored_gt = gt_corners[:, list(MIRRORED_CORNER_ORDER)]
    diff = pred_corners[:, None] - mirrored_gt[None]
    mirrored = np.linalg.norm(diff, axis=-1).max(axis=-1)
    return np.minimum(direct, mirrored)


def candidate_matches(pred: np.ndarray, gt: np.ndarray, tolerance: float) -> np.ndarray:
    """(P, >=8), (G, 8) -> (P, G) bool: all four corners within ``tolerance`` metres."""
    pred = _as_quads(pred, 8, "predictions")
    gt = _as_quads(gt, 8, "ground truth")
    if len(pred) == 0 or len(gt) == 0:
        return np.zeros((len(pred), len(gt)), dtype=bool)
    return corner_distance_matrix(pred, gt) <= tolerance


def match_walls(pred: np.ndarray, gt: np.ndarray, tolerance: float = 0.4) -> np.ndarray:
    """Standard protocol: (P, >=8), (G, 8) -> (P,) bool true positives.

    No one-to-one assignment: every prediction close to some GT wall counts, duplicates too.
    """
    return candidate_matches(pred, gt, tolerance).any(axis=1)


def match_walls_strict(pred: np.ndarray, gt: np.ndarray, tolerance: float = 0.4) -> np.ndarray:
    """Strict protocol: (P, >=8), (G, 8) -> (P,) bool, each GT wall matched at most once.

    A maximum-cardinality bipartite matching on the candidate pairs: the assignment that
    minimises the number of non-candidate pairs used maximises the candidate pairs matched.
    """
    candidates = candidate_matches(pred, gt, tolerance)
    matched = np.zeros(len(candidates), dtype=bool)
    if not candidates.any():
        return matched
    # Cost 0 on candidate pairs, 1 elsewhere.
    rows, cols = linear_sum_assignment((~candidates).astype(np.float64))
    good = candidates[rows, cols]
    matched[rows[good]] = True
    return matched


class SceneCounts(NamedTuple):
    """Counts for one scene after post-processing."""

    num_pred: int
    num_gt: int
    tp: int
    strict_tp: int


def count_scene(kept_pred: np.ndarray, gt: np.ndarray, tolerance: float) -> SceneCounts:
    """(P, >=8) post-processed predictions, (G, 8) GT -> the scene's counts."""
    kept_pred = _as_quads(kept_pred, 8, "predictions")
    gt = _as_quads(gt, 8, "ground truth")
    return SceneCounts(
        num_pred=len(kept_pred),
        num_gt=len(gt),
        tp=int(match_walls(kept_pred, gt, tolerance).sum()),
        strict_tp=int(match_walls_strict(kept_pred, gt, tolerance).sum()),
    )


def precision_recall_f1(tp: int, num_pred: int, num_gt: int) -> tuple[float, float, float]:
    """P = TP / #pred, R = TP / #GT, F1 = 2PR / (P + R); a ratio over zero is 0."""
    precision = tp / num_pred if num_pred else 0.0
    recall = tp / num_gt if num_gt else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f1


def pool_counts(counts: list[SceneCounts]) -> EvalResult:
    """Step 4: pool the counts of all scenes and form P/R/F1 (standard and strict)."""
    num_pred = sum(c.num_pred for c in counts)
    num_gt = sum(c.num_gt for c in counts)
    tp = sum(c.tp for c in counts)
    strict_tp = sum(c.strict_tp for c in counts)
    precision, recall, f1 = precision_recall_f1(tp, num_pred, num_gt)
    strict_p, strict_r, strict_f1 = precision_recall_f1(strict_tp, num_pred, num_gt)
    return EvalResult(
        precision=precision,
        recall=recall,
        f1=f1,
        strict_precision=strict_p,
        strict_recall=strict_r,
        strict_f1=strict_f1,
        num_pred=num_pred,
        num_gt=num_gt,
        tp=tp,
        strict_tp=strict_tp,
        num_scans=len(counts),
    )


def evaluate_layouts(
    predictions: Mapping[str, np.ndarray],
    ground_truth: Mapping[str, np.ndarray],
    config: EvalConfig,
) -> EvalResult:
    """The layout metric over a dataset.

    Args:
        predictions: scan_id -> (P, 9) raw predicted quads with scores (NMS and the score
            threshold are applied here). A scan of ``ground_truth`` missing here has zero
            predictions.
        ground_truth: scan_id -> (G, 8) GT walls; defines the evaluated scans.
    Raises:
        ValueError if a prediction names a scan without ground truth (it would otherwise be
        dropped silently and flatter the precision).
    """
    unknown = sorted(set(predictions) - set(ground_truth))
    if unknown:
        shown = ", ".join(unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise ValueError(f"{len(unknown)} predicted scans have no ground truth: {shown}")
    empty = np.zeros((0, PRED_DIM))
    counts = [
        count_scene(
            postprocess_quads(predictions.get(scan_id, empty), config),
            ground_truth[scan_id],
            config.corner_tolerance,
        )
        for scan_id in sorted(ground_truth)
    ]
    return pool_counts(counts)
