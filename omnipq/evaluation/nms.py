"""3D non-maximum suppression of wall quads, as in the layout evaluation protocol.

Each quad ``[cx, cy, cz, nx, ny, nz, w, h, (score)]`` becomes a thin z-aligned box:
``w`` along the tangent ``t = (n_y, -n_x)``, ``thickness`` (0.1 m) along the normal,
``h`` along z. The IoU of two such boxes is exact: the area of the intersection
of their rotated footprints (convex polygon clipping) times the z overlap.

Pure numpy in float64; no I/O.
"""

from __future__ import annotations

import numpy as np

from omnipq.geometry.quads import normalize_horizontal, quad_tangent

SCORE = 8  # column of the score in a (Q, 9) prediction


def wall_footprints(quads: np.ndarray, thickness: float) -> np.ndarray:
    """(Q, >=8) quads -> (Q, 4, 2) counter-clockwise footprint rectangles of their thin boxes.

    The frame (t, n) is right-handed (t x n = +z), so -t-n, +t-n, +t+n, -t+n runs CCW.
    """
    quads = np.asarray(quads, dtype=np.float64)
    normal = normalize_horizontal(quads[:, 3:6])
    tangent = quad_tangent(normal)
    half_w = quads[:, 6:7] / 2  # (Q, 1)
    half_t = thickness / 2
    signs = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # (4, 2) along t, n
    corners = (
        quads[:, None, 0:2]
        + signs[None, :, 0:1] * (half_w * tangent[:, :2])[:, None, :]
        + signs[None, :, 1:2] * (half_t * normal[:, :2])[:, None, :]
    )  # (Q, 4, 2)
    return corners


def polygon_area(polygon: np.ndarray) -> float:
    """(K, 2) simple polygon -> signed area (positive when counter-clockwise), shoelace."""
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clip_convex_polygon(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: (K, 2) polygon clipped by the (M, 2) CCW convex polygon -> (K', 2)."""
    output = list(map(tuple, subject))
    num_clip = len(clip)
    for i in range(num_clip):
        if not output:
            break
        a, b = clip[i], clip[(i + 1) % num_clip]
        edge = b - a

        # >= 0: on or left of the directed edge a->b, i.e. inside a CCW polygon.
        def side(p, a=a, edge=edge):
            return edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0])

        candidates, output = output, []
        prev = candidates[-1]
        prev_side = side(prev)
        for cur in candidates:
            cur_side = side(cur)
            if cur_side >= 0:
                if prev_side < 0:
                    output.append(_cross_point(prev, cur, prev_side, cur_side))
                output.append(cur)
            elif prev_side >= 0:
                output.append(_cross_point(prev, cur, prev_side, cur_side))
            prev, prev_side = cur, cur_side
    return np.array(output, dtype=np.float64).reshape(-1, 2)


def _cross_point(p, q, side_p: float, side_q: float) -> tuple[float, float]:
    # The sides have opposite signs here, so the denominator is never zero.
    t = side_p / (side_p - side_q)
    return (p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1]))


def convex_intersection_area(poly_a: np.ndarray, poly_b: np.ndarray) -> float:
    """Area of the intersection of two CCW convex polygons (K, 2), (M, 2)."""
    return max(polygon_area(clip_convex_polygon(poly_a, poly_b)), 0.0)


def convex_intersection_areas(poly_a: np.ndarray, poly_b: np.ndarray) -> np.ndarray:
    """Batched intersection areas of CCW convex quadrilaterals: (K, 4, 2), (K, 4, 2) -> (K,).

    The intersection polygon's vertices are among: the vertices of each polygon inside the
    other, and the crossings of their edges (4 + 4 + 16 candidates). Sorted by angle around
    their mean (an interior point), they trace the convex boundary; the shoelace formula
    gives the area. Agrees with :func:`convex_intersection_area` (the scalar reference).
    """
    eps = 1e-9
    num = poly_a.shape[0]
    if num == 0:
        return np.zeros(0)
    edges_a = np.roll(poly_a, -1, axis=1) - poly_a  # (K, 4, 2)
    edges_b = np.roll(poly_b, -1, axis=1) - poly_b

    def inside(points, poly, edges):  # (K, M, 2) points in the CCW polygon -> (K, M) bool
        rel = points[:, :, None, :] - poly[:, None, :, :]  # (K, M, 4, 2)
        cross = edges[:, None, :, 0] * rel[..., 1] - edges[:, None, :, 1] * rel[..., 0]
        return (cross >= -eps).all(axis=-1)

    a_in_b = inside(poly_a, poly_b, edges_b)  # (K, 4)
    b_in_a = inside(poly_b, poly_a, edges_a)
    # Edge crossings: a_i + s * ea_i == b_j + u * eb_j with s, u in [0, 1].
    ea, eb = edges_a[:, :, None, :], edges_b[:, None, :, :]  # (K, 4, 1, 2), (K, 1, 4, 2)
    diff = poly_b[:, None, :, :] - poly_a[:, :, None, :]  # (K, 4, 4, 2)
    denom = ea[..., 0] * eb[..., 1] - ea[..., 1] * eb[..., 0]  # (K, 4, 4)
    parallel = np.abs(denom) < eps
    safe = np.where(parallel, 1.0, denom)
    s = (diff[..., 0] * eb[..., 1] - diff[..., 1] * eb[..., 0]) / safe
    u = (diff[..., 0] * ea[..., 1] - diff[..., 1] * ea[..., 0]) / safe
    crosses = ~parallel & (s >= -eps) & (s <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    crossing_points = poly_a[:, :, None, :] + s[..., None] * ea  # (K, 4, 4, 2)

    points = np.concatenate(
        [poly_a, poly_b, crossing_points.reshape(num, 16, 2)], axis=1
    )  # (K, 24, 2)
    valid = np.concatenate([a_in_b, b_in_a, crosses.reshape(num, 16)], axis=1)  # (K, 24)
    count = valid.sum(axis=1)
    center = (points * valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - center[:, None, :]
    angle = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1)
    ordered = np.take_along_axis(points, order[..., None], axis=1)  # (K, 24, 2)
    ordered_valid = np.take_along_axis(valid, order, axis=1)
    # Invalid slots (sorted last) repeat the first vertex: they add zero-length edges only.
    ordered = np.where(ordered_valid[..., None], ordered, ordered[:, :1, :])
    x, y = ordered[..., 0], ordered[..., 1]
    area = 0.5 * (x * np.roll(y, -1, axis=1) - y * np.roll(x, -1, axis=1)).sum(axis=1)
    return np.where(count >= 3, np.maximum(area, 0.0), 0.0)


def wall_box_iou(quads_a: np.ndarray, quads_b: np.ndarray, thickness: float = 0.1) -> np.ndarray:
    """Exact 3D IoU of the thin wall boxes: (A, >=8), (B, >=8) -> (A, B) float64.

    Pairs whose bounding circles or z ranges do not overlap are skipped (IoU 0) before
    the polygon intersection, which is batched over the remaining pairs.
    """
    quads_a = np.atleast_2d(np.asarray(quads_a, dtype=np.float64))
    quads_b = np.atleast_2d(np.asarray(quads_b, dtype=np.float64))
    iou = np.zeros((len(quads_a), len(quads_b)))
    if iou.size == 0:
        return iou
    foot_a, foot_b = wall_footprints(quads_a, thickness), wall_footprints(quads_b, thickness)
    z_lo_a, z_hi_a = quads_a[:, 2] - quads_a[:, 7] / 2, quads_a[:, 2] + quads_a[:, 7] / 2
    z_lo_b, z_hi_b = quads_b[:, 2] - quads_b[:, 7] / 2, quads_b[:, 2] + quads_b[:, 7] / 2
    z_overlap = np.clip(
        np.minimum(z_hi_a[:, None], z_hi_b[None]) - np.maximum(z_lo_a[:, None], z_lo_b[None]),
        0.0,
        None,
    )  # (A, B)
    radius_a = np.hypot(quads_a[:, 6] / 2, thickness / 2)
    radius_b = np.hypot(quads_b[:, 6] / 2, thickness / 2)
    center_dist = np.linalg.norm(quads_a[:, None, :2] - quads_b[None, :, :2], axis=-1)  # (A, B)
    volume_a = quads_a[:, 6] * thickness * quads_a[:, 7]
    volume_b = quads_b[:, 6] * thickness * quads_b[:, 7]
    rows, cols = np.nonzero((z_overlap > 0) & (center_dist < radius_a[:, None] + radius_b[None]))
    intersection = convex_intersection_areas(foot_a[rows], foot_b[cols]) * z_overlap[rows, cols]
    union = volume_a[rows] + volume_b[cols] - intersection
    iou[rows, cols] = np.where(union > 0, intersection / np.where(union > 0, union, 1.0), 0.0)
    return iou


def nms_walls(quads: np.ndarray, iou_threshold: float = 0.25, thickness: float = 0.1) -> np.ndarray:
    """Greedy 3D NMS ranked by score.

    Args:
        quads: (Q, 9) ``[cx, cy, cz, nx, ny, nz, w, h, score]``.
    Returns:
        (K,) int64 indices of the kept quads, highest score first. A quad is dropped when
        its IoU with an already kept, higher-ranked quad exceeds ``iou_threshold``.
    """
    quads = np.asarray(quads, dtype=np.float64)
    if len(quads) == 0:
        return np.zeros(0, dtype=np.int64)
    # Stable sort: equal scores keep their input order, so the result is deterministic.
    order = np.argsort(-quads[:, SCORE], kind="stable")
    ranked = quads[order]
    alive = np.ones(len(order), dtype=bool)
    kept = []
    for rank in range(len(order)):
        if not alive[rank]:
            continue
        kept.append(order[rank])
        # Only the still-alive lower-ranked quads can be suppressed: IoU rows for kept quads only.
        later = np.flatnonzero(alive[rank + 1 :]) + rank + 1
        if len(later):
            iou = wall_box_iou(ranked[rank : rank + 1], ranked[later], thickness)[0]
            alive[later[iou > iou_threshold]] = False
    return np.asarray(kept, dtype=np.int64)
