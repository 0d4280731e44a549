"""Render a scan with its ground-truth and predicted walls to a PNG (matplotlib, Agg).

Two panels: a top view and an oblique 3D view. Points are grey, wall points red
(within :data:`WALL_DISTANCE` of a GT quad's rectangle, or given by a mask, e.g.
the semantic wall label of a real ScanNet scan); GT quads are green outlines with
normal arrows, predictions blue dashed outlines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from omnipq.data.scan import Scan  # noqa: E402
from omnipq.geometry.quads import quad_corners, quad_tangent  # noqa: E402

WALL_DISTANCE = 0.1  # metres: a point this close to a GT rectangle is drawn as a wall point
MAX_DRAWN_POINTS = 30_000  # the 3D panel subsamples beyond this (speed, not looks)
NYU40_WALL = 1

_GT_COLOR = "#1a9850"
_PRED_COLOR = "#2166ac"
_WALL_POINT_COLOR = np.array([0.84, 0.19, 0.15])
_OTHER_POINT_COLOR = np.array([0.55, 0.55, 0.55])


def distance_to_quads(points: np.ndarray, quads: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """(N, 3) points, (G, 8) quads -> (N,) distance to the nearest quad rectangle."""
    if len(quads) == 0:
        return np.full(len(points), np.inf)
    q = quads.astype(np.float64)
    center, normal = q[:, 0:3], q[:, 3:6]
    tangent = quad_tangent(normal)
    half = q[:, 6:8] / 2
    out = np.empty(len(points))
    for start in range(0, len(points), chunk):
        rel = points[start : start + chunk, None, :].astype(np.float64) - center[None]  # (n, G, 3)
        off_plane = np.abs((rel * normal).sum(-1))
        along = np.maximum(np.abs((rel * tangent).sum(-1)) - half[:, 0], 0.0)
        up = np.maximum(np.abs(rel[..., 2]) - half[:, 1], 0.0)
        out[start : start + chunk] = np.sqrt(off_plane**2 + along**2 + up**2).min(axis=1)
    return out


def wall_point_mask_from_quads(
    points: np.ndarray, quads: np.ndarray, max_distance: float = WALL_DISTANCE
) -> np.ndarray:
    """(N, 3), (G, 8) -> (N,) bool: the point lies within ``max_distance`` of some quad."""
    return distance_to_quads(points, quads) <= max_distance


def _as_quads(predicted: np.ndarray | None) -> np.ndarray:
    if predicted is None:
        return np.zeros((0, 9))
    predicted = np.asarray(predicted, np.float64).reshape(
        -1, predicted.shape[-1] if np.ndim(predicted) else 9
    )
    if predicted.shape[-1] not in (8, 9):
        raise ValueError(f"predicted quads must be (P, 8) or (P, 9), got {predicted.shape}")
    return predicted


def _draw_quads_top(ax, quads: np.ndarray, color: str, style: str, arrow: float) -> None:
    for q in quads:
        c, n, w = q[0:3], q[3:6], q[6]
        t = quad_tangent(n)
        a, b = c - w / 2 * t, c + w / 2 * t
        ax.plot([a[0], b[0]], [a[1], b[1]], style, color=color, lw=2.0)
        ax.arrow(
            c[0],
            c[1],
            arrow * n[0],
            arrow * n[1],
            color=color,
            width=0.01,
            head_width=0.09,
            length_includes_head=True,
        )


def _draw_quads_3d(ax, quads: np.ndarray, color: str, style: str, arrow: float) -> None:
    for q in quads:
        corners = quad_corners(q[:8])  # (4, 3)
        loop = np.vstack([corners, corners[:1]])
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], style, color=color, lw=1.4)
        c, n = q[0:3], q[3:6]
        ax.quiver(c[0], c[1], c[2], n[0], n[1], n[2], length=arrow, color=color, linewidth=1.2)


def render_scan(
    scan: Scan,
    out_png: str | Path,
    predicted: np.ndarray | None = None,
    title: str = "",
    wall_point_mask: np.ndarray | None = None,
    seed: int = 0,
) -> Path:
    """Write a two-panel PNG (top view, oblique 3D view) of ``scan``.

    Args:
        predicted: (P, 9) ``[c, n, w, h, score]`` or (P, 8) quads to overlay, or None.
        wall_point_mask: (N,) bool wall points; default: points near the GT walls
            (none if unlabelled).
    Returns:
        the path written.
    """
    points = scan.points.astype(np.float64)
    gt = scan.walls if scan.walls is not None else np.zeros((0, 8), np.float32)
    pred = _as_quads(predicted)
    if wall_point_mask is None:
        wall_point_mask = wall_point_mask_from_quads(points, gt)
    wall_point_mask = np.asarray(wall_point_mask, bool)
    if wall_point_mask.shape != (len(points),):
        raise ValueError(
            f"wall_point_mask has shape {wall_point_mask.shape}, expected ({len(points)},)"
        )
    colors = np.where(wall_point_mask[:, None], _WALL_POINT_COLOR, _OTHER_POINT_COLOR)
    extent = float(np.ptp(points[:, :2], axis=0).max()) if len(points) else 1.0
    arrow = 0.06 * extent

    fig = plt.figure(figsize=(15, 7))
    top = fig.add_subplot(1, 2, 1)
    # Draw walls last so they stay visible over the clutter.
    order = np.argsort(wall_point_mask, kind="stable")
    top.scatter(
        points[order, 0], points[order, 1], s=0.6, c=colors[order], linewidths=0, rasterized=True
    )
    _draw_quads_top(top, gt, _GT_COLOR, "-", arrow)
    _draw_quads_top(top, pred, _PRED_COLOR, "--", arrow * 0.8)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("top view")

    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(points))[:MAX_DRAWN_POINTS]
    view = fig.add_subplot(1, 2, 2, projection="3d")
    shade = colors[pick] if scan.colors is None else scan.colors[pick] / 255.0
    shade = np.where(wall_point_mask[pick, None], 0.5 * shade + 0.5 * _WALL_POINT_COLOR, shade)
    view.scatter(
        points[pick, 0],
        points[pick, 1],
        points[pick, 2],
        s=0.8,
        c=shade,
        linewidths=0,
        depthshade=False,
    )
    _draw_quads_3d(view, gt, _GT_COLOR, "-", arrow)
    _draw_quads_3d(view, pred, _PRED_COLOR, "--", arrow * 0.8)
    lo, hi = np.percentile(points, 0.5, axis=0), np.percentile(points, 99.5, axis=0)
    view.set_xlim(lo[0], hi[0])
    view.set_ylim(lo[1], hi[1])
    view.set_zlim(lo[2], hi[2])
    view.set_box_aspect(np.maximum(hi - lo, 1e-3))  # metric: walls keep their true height
    view.view_init(elev=35, azim=-60)
    view.set_title("oblique view")

    num_wall = int(wall_point_mask.sum())
    caption = (
        f"{scan.scan_id} [{scan.domain}]  {len(points):,} points, "
        f"{100 * num_wall / max(len(points), 1):.0f}% wall"
        f"  |  GT walls {len(gt)} (green)  predicted {len(pred)} (blue)"
    )
    fig.suptitle(f"{title}\n{caption}" if title else caption)
    fig.tight_layout()
    out_png = Path(out_png)
    if not out_png.suffix:  # matplotlib would add .png itself, and the path returned be wrong
        out_png = out_png.with_suffix(".png")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


def load_scannet_sample(vert_npy: str | Path) -> tuple[Scan, np.ndarray]:
    """A preprocessed ScanNet scan (`<scan>_vert.npy` + `_sem_label.npy`) and its (N,) wall mask."""
    vert_npy = Path(vert_npy)
    vert = np.load(vert_npy)
    labels = np.load(vert_npy.with_name(vert_npy.name.replace("_vert.npy", "_sem_label.npy")))
    scan = Scan(
        scan_id=vert_npy.name.replace("_vert.npy", ""),
        points=vert[:, :3].astype(np.float32),
        colors=np.clip(vert[:, 3:6], 0, 255).astype(np.uint8),
        domain="scannet",
        source=str(vert_npy),
    )
    return scan, labels == NYU40_WALL


def _read_predictions(path: str, scan_id: str) -> np.ndarray:
    """The scan's walls from a predictions file as ``omnipq predict`` writes it
    (``{"scans": [{"scan_id", "walls"}]}``), or from bare JSON quads: a list of rows,
    ``{"quads": rows}`` or ``{scan_id: rows}``. A file keyed by scan that lacks this scan is
    refused: drawing another scan's walls over this one would look like a bad prediction."""
    with open(path) as f:
        data = json.load(f)
    if isinstance(data, dict) and "scans" in data:
        from omnipq.evaluation.predictions import predictions_from_json

        by_scan = predictions_from_json(data, path)
        if scan_id not in by_scan:
            raise SystemExit(f"{path}: no predictions for scan {scan_id!r}")
        return by_scan[scan_id]
    if isinstance(data, dict) and "quads" not in data:
        if scan_id not in data:
            known = ", ".join(repr(key) for key in list(data)[:3])
            raise SystemExit(f"{path}: no predictions for scan {scan_id!r} (it has {known})")
        data = data[scan_id]
    if isinstance(data, dict):  # {"quads": rows}, or {scan_id: {"quads": rows}}
        data = data["quads"]
    return np.asarray(data, np.float64).reshape(-1, np.shape(data)[-1] if len(data) else 9)


def _predict_with_checkpoint(checkpoint: str, scan: Scan) -> np.ndarray:
    try:
        from omnipq.training.predict import inference_model, predict_walls
    except ImportError as error:  # the model stack is optional for rendering
        raise SystemExit(
            f"--checkpoint needs the model code, which failed to import: {error}"
        ) from None
    model, config, _ = inference_model(checkpoint)  # the walls omnipq eval scores
    return predict_walls(model, config, scan, config.eval)


def run_viz(args: argparse.Namespace) -> int:
    """``omnipq viz --input SCAN.npz --out PNG [--predictions P.json] [--checkpoint CK]``."""
    from omnipq.data.store import read_scan

    if str(args.input).endswith("_vert.npy"):
        scan, mask = load_scannet_sample(args.input)
    else:
        scan, mask = read_scan(args.input), None
    predicted = None
    if getattr(args, "predictions", None):
        predicted = _read_predictions(args.predictions, scan.scan_id)
    if getattr(args, "checkpoint", None):
        predicted = _predict_with_checkpoint(args.checkpoint, scan)
    path = render_scan(scan, args.out, predicted=predicted, wall_point_mask=mask)
    print(f"wrote {path}")
    return 0
