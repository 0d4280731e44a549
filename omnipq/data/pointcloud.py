"""Any point cloud file as an unlabelled :class:`Scan`, and normal estimation.

Formats: whatever open3d reads (``.ply``, ``.pcd``, ``.xyz``, ``.xyzn``, ``.xyzrgb``,
``.pts``), plus ``.npy`` / ``.txt`` / ``.csv`` arrays whose columns are x y z [r g b
[nx ny nz]]. The scan must already be z-up and in metres; nothing here can check that
(unaligned scans give garbage layouts, see the reference notes on axisAlignment).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from omnipq.data.scan import Scan, ScanError, validate_scan

OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
ARRAY_SUFFIXES = (".npy", ".txt", ".csv")
POINT_CLOUD_SUFFIXES = OPEN3D_SUFFIXES + ARRAY_SUFFIXES


def open3d():
    """The open3d module, imported on first use.

    Reading point cloud files, normals and the data-side farthest-point sampling need it;
    the model, the losses and the train step do not, so a GPU machine with torch alone can
    run them on scans already at the model's size.
    """
    try:
        import open3d as o3d
    except ImportError as error:
        if importlib.util.find_spec("open3d") is None:
            raise ImportError(
                "omnipq needs open3d to read point cloud files, estimate normals and subsample "
                "scans: pip install 'open3d>=0.18' (it needs the system library libusb-1.0-0)"
            ) from error
        # Installed, yet it fails: typically its native module's first import in this
        # process was interrupted (a worker torn down mid-import), and a native module
        # cannot initialise twice, so no later import here can succeed.
        raise ImportError(
            f"open3d is installed but this process cannot import it ({error}); if an earlier "
            "import of it here was interrupted, only a new process can import it"
        ) from error
    return o3d


def _read_array(path: Path) -> np.ndarray:
    """(N, C) float array from ``.npy`` / whitespace- or comma-separated text."""
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    delimiter = "," if path.suffix == ".csv" else None
    return np.loadtxt(path, delimiter=delimiter, ndmin=2)


def _unit_rows(normals: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3) float32 unit rows; a degenerate (zero) row becomes +z."""
    normals = np.array(normals, dtype=np.float64)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    degenerate = norm[:, 0] < 1e-9
    normals[degenerate] = (0.0, 0.0, 1.0)
    norm[degenerate] = 1.0
    return (normals / norm).astype(np.float32)


# Bytes of each PLY scalar type (both spellings of the format's names).
PLY_TYPE_SIZES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "float", "int32", "uint32", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


# The open3d formats that are text, one point a line (.pts after a count line). open3d skips
# a line it cannot parse without a word, so a damaged file would become a smaller scan.
TEXT_SUFFIXES = (".xyz", ".xyzn", ".xyzrgb", ".pts")


def _check_text_rows(path: Path, num_points: int) -> None:
    """Refuse a text point cloud of which open3d read fewer points than it has data lines
    (blank lines and ``#`` comments are not data)."""
    try:
        with open(path, "rb") as f:
            rows = sum(1 for line in f if line.strip() and not line.lstrip().startswith(b"#"))
    except OSError as error:
        raise ScanError(str(path), f"cannot read ({error.strerror or error})") from None
    rows -= path.suffix.lower() == ".pts"  # its first line is the point count
    if num_points < rows:
        raise ScanError(
            str(path), f"{rows - num_points} of its {rows} lines are not points open3d can read"
        )


def _check_ply_complete(path: Path) -> None:
    """Refuse a PLY whose body holds fewer vertices than its header declares.

    open3d reads such a file with a warning and no error, and keeps the declared number of
    points: the missing ones come back as zeros or as whatever its buffer held, which would
    enter a dataset as real geometry. Only the common layout is checked (the vertex element
    first, scalar properties); any other passes to open3d as it is.
    """
    source = str(path)
    try:
        held, declared = _ply_vertices(path)
    except OSError as error:
        raise ScanError(source, f"cannot read ({error.strerror or error})") from None
    if held < declared:
        raise ScanError(
            source, f"truncated PLY: its header declares {declared} vertices, the file holds {held}"
        )


def _ply_vertices(path: Path) -> tuple[int, int]:
    """(vertices the body holds, vertices the header declares) of a PLY, counted as far as
    needed; (0, 0) for a layout :func:`_check_ply_complete` leaves to open3d."""
    source = str(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ScanError(source, "not a PLY file (no 'ply' magic line)")
        fmt, elements = None, []  # [(name, count, [property sizes or None for a list])]
        for raw in f:
            words = raw.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format" and len(words) > 1:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements:
                kind = words[1] if len(words) > 1 else "?"
                size = None if kind == "list" else PLY_TYPE_SIZES.get(kind)
                elements[-1][2].append(size)
        else:
            raise ScanError(source, "PLY header has no end_header line")
        if not elements or elements[0][0] != "vertex" or None in elements[0][2]:
            return 0, 0
        _, declared, sizes = elements[0]
        if fmt == "ascii":
            held = 0
            for line in f:
                if line.strip():
                    held += 1
                    if held >= declared:
                        break
            return held, declared
        return (path.stat().st_size - f.tell()) // max(1, sum(sizes)), declared


def load_point_cloud(
    path: str | Path, domain: str = "pointcloud", scan_id: str | None = None
) -> Scan:
    """Read one file as an unlabelled, validated scan (colours / normals when present).

    Raises:
        ScanError naming the file when it cannot be read or breaks the data model.
    """
    path = Path(path)
    source = str(path)
    scan_id = scan_id or path.stem
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ScanError(source, "no such file")
    colors = normals = None
    if suffix in OPEN3D_SUFFIXES:
        if suffix == ".ply":
            _check_ply_complete(path)
        cloud = open3d().io.read_point_cloud(source)
        if not cloud.has_points():
            raise ScanError(source, "open3d read no points (empty or unreadable file)")
        points = np.asarray(cloud.points, dtype=np.float32)
        if suffix in TEXT_SUFFIXES:
            _check_text_rows(path, len(points))
        if cloud.has_colors():
            # open3d stores colours as float in [0, 1].
            colors = np.round(np.asarray(cloud.colors) * 255.0).clip(0, 255).astype(np.uint8)
        if cloud.has_normals():
            normals = _unit_rows(np.asarray(cloud.normals))
    elif suffix in ARRAY_SUFFIXES:
        try:
            array = _read_array(path)
        except (ValueError, OSError) as error:
            raise ScanError(source, f"cannot read array ({error})") from None
        if array.ndim != 2 or array.shape[1] < 3:
            raise ScanError(source, f"array has shape {array.shape}, expected (N, >=3) x y z ...")
        points = array[:, 0:3].astype(np.float32)
        if array.shape[1] >= 6:
            colors = array[:, 3:6]
        if array.shape[1] >= 9:
            normals = _unit_rows(array[:, 6:9])
    else:
        raise ScanError(source, f"unsupported suffix {suffix!r} (known: {POINT_CLOUD_SUFFIXES})")
    scan = Scan(scan_id, points, colors=colors, normals=normals, domain=domain, source=source)
    return validate_scan(scan)


def write_point_cloud(scan: Scan, path: str | Path) -> None:
    """Write a scan's points (and colours / normals) with open3d, e.g. as ``.ply``."""
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points.astype(np.float64)))
    if scan.colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(scan.colors.astype(np.float64) / 255.0)
    if scan.normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(scan.normals.astype(np.float64))
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise OSError(f"{path}: open3d could not write the point cloud")


def interior_viewpoint(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (3,) the centre of the bounding box (x, y and mid height)."""
    return (points.min(axis=0).astype(np.float64) + points.max(axis=0)) / 2


def estimate_normals(
    points: np.ndarray,
    k: int = 30,
    radius: float | None = None,
    viewpoint: np.ndarray | None = None,
) -> np.ndarray:
    """Unit normals oriented towards the room interior.

    Args:
        points: (N, 3).
        k: neighbours of the PCA fit (with ``radius``: the most neighbours within it).
        radius: optional search radius in metres (hybrid k / radius search).
        viewpoint: (3,) a point inside the room; default the bounding-box centre at mid
            height, which is inside a room-sized scan, so every wall, floor and ceiling
            normal faces it.
    Returns:
        (N, 3) float32; a normal whose dot with ``viewpoint - p`` is negative is flipped.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"estimate_normals: points have shape {points.shape}, expected (N, 3)")
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    search = (
        o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=k)
        if radius is not None
        else o3d.geometry.KDTreeSearchParamKNN(knn=k)
    )
    cloud.estimate_normals(search)
    normals = np.asarray(cloud.normals, dtype=np.float64)
    view = interior_viewpoint(points) if viewpoint is None else np.asarray(viewpoint, np.float64)
    # Orient explicitly (rather than open3d's camera orientation) so the rule is visible here.
    flip = np.einsum("nc,nc->n", normals, view[None, :] - points) < 0
    normals[flip] *= -1.0
    return _unit_rows(normals)
