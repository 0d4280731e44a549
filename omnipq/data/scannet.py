"""ScanNet in the VoteNet / PQ-Transformer layout, and SceneCAD wall labels.

Files of one scan ``<id>`` in a folder:
    ``<id>_vert.npy``       (N, 6) float32 x y z r g b, already axis-aligned (required)
    ``<id>_sem_label.npy``  (N,) NYU40 ids, wall = 1 (optional)
    ``<id>_ins_label.npy``  (N,) instance ids (optional)
    ``<id>_meta.txt``       ScanNet metadata; its ``axisAlignment`` was already applied to
                            the points, and must be applied to SceneCAD polygons.

SceneCAD ``scannet_planes/<id>.json``: ``{"verts": [[x, y, z], ...], "quads": [[i, j, ...],
...]}`` in the raw (unaligned) scan frame, y up. Conversion follows the reference
preprocessing exactly (see :func:`walls_from_scenecad`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from omnipq.data.scan import Scan, ScanError, cap_walls, validate_scan

NYU40_WALL = 1
WALL_MAX_ABS_NZ = 0.2  # |n_z| below: a wall
HORIZONTAL_MIN_ABS_NZ = 0.8  # |n_z| above: floor / ceiling (dropped)


def scan_ids_in_folder(folder: str | Path) -> list[str]:
    """Sorted ids of the scans in a VoteNet folder (one per ``*_vert.npy``)."""
    return sorted(p.name[: -len("_vert.npy")] for p in Path(folder).glob("*_vert.npy"))


def parse_axis_alignment(meta_path: str | Path) -> np.ndarray:
    """(4, 4) float64 ``axisAlignment`` of a ScanNet ``_meta.txt`` (identity if absent)."""
    for line in Path(meta_path).read_text().splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "axisAlignment":
            numbers = [float(v) for v in value.split()]
            if len(numbers) != 16:
                raise ScanError(
                    str(meta_path), f"axisAlignment has {len(numbers)} numbers, expected 16"
                )
            return np.array(numbers, dtype=np.float64).reshape(4, 4)
    return np.eye(4)


def load_votenet_scan(folder: str | Path, scan_id: str) -> Scan:
    """One unlabelled ScanNet scan (walls None, domain ``scannet``).

    Raises:
        ScanError naming the file when it is missing or malformed.
    """
    path = Path(folder) / f"{scan_id}_vert.npy"
    if not path.is_file():
        raise ScanError(str(path), "no such file")
    try:
        vert = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as error:
        raise ScanError(str(path), f"cannot read ({error})") from None
    if vert.ndim != 2 or vert.shape[1] < 3:
        raise ScanError(str(path), f"has shape {vert.shape}, expected (N, 6) x y z r g b")
    colors = vert[:, 3:6] if vert.shape[1] >= 6 else None
    scan = Scan(
        scan_id,
        vert[:, 0:3].astype(np.float32),
        colors=colors,
        domain="scannet",
        source=str(path),
    )
    return validate_scan(scan)


def wall_point_mask(folder: str | Path, scan_id: str) -> np.ndarray:
    """(N,) bool, True on points the ScanNet annotators labelled wall (NYU40 id 1)."""
    path = Path(folder) / f"{scan_id}_sem_label.npy"
    if not path.is_file():
        raise ScanError(str(path), "no semantic labels for this scan")
    return np.load(path, allow_pickle=False).astype(np.int64) == NYU40_WALL


def _y_up_to_z_up(verts: np.ndarray) -> np.ndarray:
    """(V, 3) -> (V, 3): (x, y, z) -> (x, -z, y), the reference SceneCAD convention."""
    return np.stack([verts[:, 0], -verts[:, 2], verts[:, 1]], axis=1)


def _apply_homogeneous(matrix: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """(4, 4), (V, 3) -> (V, 3)."""
    return verts @ matrix[:3, :3].T + matrix[:3, 3]


def plane_normal(verts: np.ndarray) -> np.ndarray:
    """(V, 3) -> (3,) unit least-squares plane normal (smallest principal direction)."""
    # Thin SVD: a full one builds a (V, V) matrix, which a wall's thousands of points forbid.
    _, _, vt = np.linalg.svd(verts - verts.mean(axis=0), full_matrices=False)
    return vt[-1]


def _wall_size(verts: np.ndarray) -> tuple[float, float]:
    """(4, 3) wall vertices in any order -> (w, h).

    The two lowest vertices form the bottom edge, the two highest the top edge; each bottom
    vertex is paired with the top vertex nearest to it in xy to form the vertical edges.
    w = mean length of the horizontal pair, h = mean length of the vertical pair.
    """
    order = np.argsort(verts[:, 2], kind="stable")
    bottom, top = verts[order[:2]], verts[order[2:]]
    d_straight = np.linalg.norm(bottom[:, :2] - top[:, :2], axis=1).sum()
    d_crossed = np.linalg.norm(bottom[:, :2] - top[::-1, :2], axis=1).sum()
    if d_crossed < d_straight:
        top = top[::-1]
    width = (np.linalg.norm(bottom[0] - bottom[1]) + np.linalg.norm(top[0] - top[1])) / 2
    height = (np.linalg.norm(bottom[0] - top[0]) + np.linalg.norm(bottom[1] - top[1])) / 2
    return float(width), float(height)


def walls_from_scenecad(polygons: list[np.ndarray], axis_alignment: np.ndarray) -> np.ndarray:
    """SceneCAD polygons -> (G, 8) float32 walls in the axis-aligned z-up scan frame.

    Args:
        polygons: (V, 3) vertex arrays in SceneCAD's y-up frame.
        axis_alignment: (4, 4) the scan's ScanNet axisAlignment.
    Returns:
        (G, 8) ``[cx, cy, cz, nx, ny, nz=0, w, h]``, G <= 32, in polygon order.

    Only 4-vertex polygons are kept; a polygon is a wall if its least-squares normal has
    |n_z| < 0.2 (|n_z| > 0.8 is floor/ceiling, dropped; the rest is dropped too). The
    normal is (n_x, n_y, 0) renormalised and its sign (arbitrary from the fit) is chosen to
    face the room centre, the mean of all polygon vertices, matching :class:`Scan`'s
    "oriented towards the interior" convention.
    """
    aligned = [
        _apply_homogeneous(
            np.asarray(axis_alignment, np.float64), _y_up_to_z_up(np.asarray(p, np.float64))
        )
        for p in polygons
        if len(p)
    ]
    if not aligned:
        return np.zeros((0, 8), np.float32)
    room_center = np.concatenate(aligned).mean(axis=0)
    walls = []
    for verts in aligned:
        if len(verts) != 4:
            continue
        normal = plane_normal(verts)
        if abs(normal[2]) >= WALL_MAX_ABS_NZ:
            continue
        center = verts.mean(axis=0)
        horizontal = np.array([normal[0], normal[1], 0.0])
        width, height = _wall_size(verts)
        if width <= 1e-6 or height <= 1e-6:
            continue  # a degenerate (collinear) polygon
        horizontal /= np.linalg.norm(horizontal)
        if np.dot(horizontal[:2], room_center[:2] - center[:2]) < 0:
            horizontal = -horizontal
        walls.append([*center, *horizontal, width, height])
    return np.asarray(walls, np.float32).reshape(-1, 8)


def read_scenecad_polygons(path: str | Path) -> list[np.ndarray]:
    """The (V, 3) y-up polygons of a SceneCAD ``scannet_planes`` JSON."""
    source = str(path)
    try:
        planes = json.loads(Path(path).read_text())
        verts = np.asarray(planes["verts"], np.float64).reshape(-1, 3)
        return [verts[np.asarray(index, np.int64)] for index in planes["quads"]]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as error:
        raise ScanError(
            source, f"not a SceneCAD scannet_planes file ({type(error).__name__}: {error})"
        ) from None


def load_scenecad_json(path: str | Path, axis_alignment: np.ndarray | None = None) -> np.ndarray:
    """(G, 8) walls of a SceneCAD JSON (``axis_alignment`` default: identity), at most
    MAX_WALLS (the SceneCAD convention; a warning names the file when walls are dropped)."""
    alignment = np.eye(4) if axis_alignment is None else axis_alignment
    return cap_walls(walls_from_scenecad(read_scenecad_polygons(path), alignment), str(path))


def load_labelled_votenet_scan(folder: str | Path, scan_id: str, scenecad_dir: str | Path) -> Scan:
    """A ScanNet scan with SceneCAD walls (``<scenecad_dir>/<scan_id>.json``), aligned with
    the scan's own ``_meta.txt`` axisAlignment."""
    scan = load_votenet_scan(folder, scan_id)
    meta = Path(folder) / f"{scan_id}_meta.txt"
    if not meta.is_file():
        # Without it the polygons would sit in the raw frame while the points are aligned.
        raise ScanError(str(meta), "no _meta.txt: cannot align the SceneCAD polygons to the points")
    walls = load_scenecad_json(Path(scenecad_dir) / f"{scan_id}.json", parse_axis_alignment(meta))
    return validate_scan(scan.with_(walls=walls))
