"""Quad (wall) geometry shared by the metric, the losses, GMF and the renderer.

A quad is ``[cx, cy, cz, nx, ny, nz, w, h]``: centre, horizontal unit normal,
width along the tangent ``t = (n_y, -n_x, 0)`` and height along z. Corner order
is fixed: ``c - w/2 t - h/2 z``, ``c + w/2 t - h/2 z``, ``c + w/2 t + h/2 z``,
``c - w/2 t + h/2 z``. Flipping the normal reverses ``t``, which maps that order
to :data:`MIRRORED_CORNER_ORDER`.
"""

from __future__ import annotations

import numpy as np

CENTER = slice(0, 3)
NORMAL = slice(3, 6)
SIZE = slice(6, 8)

# Corner signs (along t, along z) in the fixed order.
_CORNER_SIGNS = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
# Corner i of a quad with normal -n is corner MIRRORED_CORNER_ORDER[i] of the same quad
# with normal n.
MIRRORED_CORNER_ORDER = (1, 0, 3, 2)


def quad_tangent(normal: np.ndarray) -> np.ndarray:
    """(..., 3) horizontal normals -> (..., 3) horizontal tangents ``(n_y, -n_x, 0)``."""
    tangent = np.zeros_like(normal)
    tangent[..., 0] = normal[..., 1]
    tangent[..., 1] = -normal[..., 0]
    return tangent


def quad_corners(quads: np.ndarray) -> np.ndarray:
    """(..., 8) quads -> (..., 4, 3) corners in the fixed order (see module doc)."""
    center = quads[..., CENTER]
    tangent = quad_tangent(quads[..., NORMAL])
    half_w = quads[..., 6:7] / 2
    half_h = quads[..., 7:8] / 2
    up = np.zeros_like(center)
    up[..., 2] = 1.0
    offsets = (
        _CORNER_SIGNS[:, 0, None] * (half_w * tangent)[..., None, :]
        + _CORNER_SIGNS[:, 1, None] * (half_h * up)[..., None, :]
    )  # (..., 4, 3)
    return center[..., None, :] + offsets


def normalize_horizontal(normal: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    """(..., 3) -> (..., 3): drop the z component and rescale to unit length."""
    flat = normal.copy()
    flat[..., 2] = 0.0
    return flat / np.maximum(np.linalg.norm(flat, axis=-1, keepdims=True), eps)


def quads_from_segment(
    start_xy: np.ndarray, end_xy: np.ndarray, z_min: float, z_max: float, interior_side: float = 1.0
) -> np.ndarray:
    """A vertical wall spanning the 2D segment start->end between two heights.

    Args:
        start_xy, end_xy: (2,) segment end points.
        interior_side: +1 if the normal should point to the left of start->end, -1 for the right.
    Returns:
        (8,) quad.
    """
    direction = np.asarray(end_xy, np.float64) - np.asarray(start_xy, np.float64)
    length = float(np.linalg.norm(direction))
    left = np.array([-direction[1], direction[0]]) / max(length, 1e-12)
    normal = interior_side * left
    mid = (np.asarray(start_xy) + np.asarray(end_xy)) / 2
    return np.array(
        [mid[0], mid[1], (z_min + z_max) / 2, normal[0], normal[1], 0.0, length, z_max - z_min],
        dtype=np.float32,
    )
