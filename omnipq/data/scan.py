"""The scan record: one point cloud, optionally with per-point colours and
normals and with wall quads when it is labelled.

The invariants (finite float32 coordinates, unit horizontal wall normals,
matching lengths) are enforced here and only here, by :func:`validate_scan`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

log = logging.getLogger(__name__)

WALL_DIM = 8  # [cx, cy, cz, nx, ny, nz, w, h]
MAX_WALLS = 32  # SceneCAD convention: at most 32 walls per scene
# Points are metres in the room's frame. Past 10 km float32 no longer resolves a millimetre,
# and coordinates like 1e30 overflow the model's squared distances into NaN: such a scan is
# in other units, or georeferenced and not moved to a local origin.
MAX_COORDINATE = 1e4
UNIT_TOLERANCE = 1e-3  # |n| must be 1 within this
HORIZONTAL_TOLERANCE = 1e-3  # |n_z| must be below this


def cap_walls(walls: np.ndarray, source: str) -> np.ndarray:
    """(G, 8) walls -> the first MAX_WALLS of them, with a warning naming ``source`` when some
    are dropped: the metric's recall counts only the walls a scan keeps."""
    if len(walls) > MAX_WALLS:
        log.warning("%s: %d walls, keeping the first %d (MAX_WALLS)", source, len(walls), MAX_WALLS)
    return walls[:MAX_WALLS]


class ScanError(ValueError):
    """A scan that breaks the data model; the message names the source and the problem."""

    def __init__(self, source: str, problem: str):
        super().__init__(f"{source}: {problem}")
        self.source = source
        self.problem = problem


@dataclass(frozen=True)
class Scan:
    """One indoor scan.

    Fields:
        scan_id: unique name, also the file stem on disk.
        points: (N, 3) float32, metres, z up.
        colors: (N, 3) uint8 or None.
        normals: (N, 3) float32 unit vectors or None (oriented towards the room interior).
        walls: (G, 8) float32 ``[cx, cy, cz, nx, ny, nz, w, h]`` or None when unlabelled.
        domain: where the scan comes from (``scannet``, ``arkit``, ``synthetic-scannet`` ...).
        source: a path or URL for error messages; not stored on disk.
    """

    scan_id: str
    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    walls: np.ndarray | None = None
    domain: str = "unknown"
    source: str = field(default="", compare=False)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def is_labelled(self) -> bool:
        return self.walls is not None

    def with_(self, **changes) -> Scan:
        """A copy with some fields replaced (the record is immutable)."""
        return replace(self, **changes)


def _check_array(source: str, name: str, value, num_cols: int, dtypes: tuple) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ScanError(source, f"'{name}' is {type(value).__name__}, expected a numpy array")
    if value.ndim != 2 or value.shape[1] != num_cols:
        raise ScanError(source, f"'{name}' has shape {value.shape}, expected (N, {num_cols})")
    if value.dtype.kind not in dtypes:
        raise ScanError(source, f"'{name}' has dtype {value.dtype}, expected {'/'.join(dtypes)}")
    return value


def validate_scan(scan: Scan) -> Scan:
    """Check every invariant of the data model and return the scan with canonical dtypes.

    Raises:
        ScanError naming ``scan.source`` (or the id) and the first problem found.
    """
    source = scan.source or scan.scan_id
    points = _check_array(source, "points", scan.points, 3, ("f",))
    if points.shape[0] == 0:
        raise ScanError(source, "scan is empty (0 points)")
    points = points.astype(np.float32, copy=False)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ScanError(
            source,
            f"'points' has {int(bad.sum())} rows with NaN/inf (first at row {int(np.argmax(bad))})",
        )
    far = np.abs(points).max(axis=1) > MAX_COORDINATE
    if far.any():
        i = int(np.argmax(far))
        raise ScanError(
            source,
            f"'points' has {int(far.sum())} rows beyond {MAX_COORDINATE:g} m of the origin "
            f"(first at row {i}: {points[i].tolist()}); points must be metres in a local frame",
        )
    n = points.shape[0]
    colors = scan.colors
    if colors is not None:
        colors = _check_array(source, "colors", colors, 3, ("u", "i", "f"))
        if colors.shape[0] != n:
            raise ScanError(source, f"'colors' has {colors.shape[0]} rows, 'points' has {n}")
        if colors.dtype != np.uint8:
            if colors.dtype.kind == "f" and colors.size and colors.max() <= 1.0:
                colors = colors * 255.0
            colors = np.clip(np.nan_to_num(colors), 0, 255).astype(np.uint8)
    normals = scan.normals
    if normals is not None:
        normals = _check_array(source, "normals", normals, 3, ("f",)).astype(np.float32, copy=False)
        if normals.shape[0] != n:
            raise ScanError(source, f"'normals' has {normals.shape[0]} rows, 'points' has {n}")
        norm = np.linalg.norm(normals, axis=1)
        if not np.isfinite(norm).all() or np.abs(norm - 1.0).max() > 1e-2:
            raise ScanError(source, "'normals' are not finite unit vectors")
    walls = scan.walls
    if walls is not None:
        walls = _check_array(source, "walls", walls, WALL_DIM, ("f",))
        walls = walls.astype(np.float32, copy=False)
        if not np.isfinite(walls).all():
            raise ScanError(source, "'walls' has NaN/inf values")
        if walls.shape[0] > MAX_WALLS:
            raise ScanError(
                source, f"'walls' has {walls.shape[0]} rows, at most {MAX_WALLS} allowed"
            )
        normal = walls[:, 3:6].astype(np.float64)
        norm = np.linalg.norm(normal, axis=1)
        off = np.abs(norm - 1.0) > UNIT_TOLERANCE
        if off.any():
            i = int(np.argmax(off))
            raise ScanError(source, f"wall {i} has a normal of length {norm[i]:.4f}, expected 1")
        tilted = np.abs(normal[:, 2]) > HORIZONTAL_TOLERANCE
        if tilted.any():
            i = int(np.argmax(tilted))
            raise ScanError(
                source, f"wall {i} has a non-horizontal normal (n_z = {normal[i, 2]:.4f})"
            )
        if (walls[:, 6:8] <= 0).any():
            raise ScanError(source, "'walls' has a non-positive width or height")
    return replace(scan, points=points, colors=colors, normals=normals, walls=walls)
