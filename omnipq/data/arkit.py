"""ARKitScenes crowd-sourced wall annotations (Omni-PQ's test set).

Layout of the release folder::

    annotations/NNNNNN.json    {"labels": [{"box3d": {"location": {x, y, z},
                                "dimension": {width, length, height}, ...}}, ...]}
    video_to_annotation.csv    "<video id>,<annotation name>" per line, no header

Each label is an axis-aligned thin box (yaw is always 0; the ``category`` string is
meaningless). ``width`` is the box's x extent and ``length`` its y extent. Files under
60 bytes are empty stubs (``"labels": []``, 45 of the 536 validation files): they are
skipped, leaving 491 scenes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from omnipq.data.pointcloud import load_point_cloud
from omnipq.data.scan import Scan, ScanError, cap_walls, validate_scan

STUB_MAX_BYTES = 60  # files smaller than this are the release's empty stubs
Z_LOW_PERCENTILE = 5.0
Z_HIGH_PERCENTILE = 98.0


def is_stub(path: str | Path) -> bool:
    """True for the release's empty-stub annotation files (< 60 bytes)."""
    return Path(path).stat().st_size < STUB_MAX_BYTES


def read_wall_boxes(path: str | Path) -> np.ndarray:
    """(G, 5) float64 ``[x, y, width, length, height]`` of every label of one annotation.

    Raises:
        ScanError naming the file when it is not a valid annotation.
    """
    try:
        labels = json.loads(Path(path).read_text())["labels"]
        boxes = [
            [
                float(label["box3d"]["location"]["x"]),
                float(label["box3d"]["location"]["y"]),
                float(label["box3d"]["dimension"]["width"]),
                float(label["box3d"]["dimension"]["length"]),
                float(label["box3d"]["dimension"]["height"]),
            ]
            for label in labels
        ]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ScanError(
            str(path), f"not an ARKit wall annotation ({type(error).__name__}: {error})"
        ) from None
    return np.asarray(boxes, np.float64).reshape(-1, 5)


def walls_from_boxes(boxes: np.ndarray, points_z: np.ndarray) -> np.ndarray:
    """(G, 5) ``[x, y, width, length, height]`` boxes, (N,) point heights -> (G, 8) walls.

    Centre (x, y) from the box; normal along x when width (x extent) is the smaller
    dimension, else along y; w = max(width, length). z centre and h span the 5th to 98th
    percentile of the scene's point heights (the annotators drew 2D footprints, the box
    heights are not wall heights). The normal's sign faces the mean of the box centres,
    the room interior for a closed room.
    """
    if len(boxes) == 0:
        return np.zeros((0, 8), np.float32)
    z_low, z_high = np.percentile(
        np.asarray(points_z, np.float64), [Z_LOW_PERCENTILE, Z_HIGH_PERCENTILE]
    )
    center_xy = boxes[:, 0:2]
    along_x = boxes[:, 2] < boxes[:, 3]
    normal = np.zeros((len(boxes), 3))
    normal[along_x, 0] = 1.0
    normal[~along_x, 1] = 1.0
    inward = (center_xy.mean(axis=0) - center_xy) * normal[:, 0:2]
    normal[inward.sum(axis=1) < 0] *= -1.0
    walls = np.zeros((len(boxes), 8))
    walls[:, 0:2] = center_xy
    walls[:, 2] = (z_low + z_high) / 2
    walls[:, 3:6] = normal
    walls[:, 6] = np.maximum(boxes[:, 2], boxes[:, 3])
    walls[:, 7] = z_high - z_low
    return walls.astype(np.float32)


def walls_from_arkit_annotation(path: str | Path, points_z: np.ndarray) -> np.ndarray:
    """(G, 8) walls of one annotation file given the scene's (N,) point heights, at most
    MAX_WALLS (a warning names the file when walls are dropped)."""
    return cap_walls(walls_from_boxes(read_wall_boxes(path), points_z), str(path))


def read_video_to_annotation(csv_path: str | Path) -> dict[str, str]:
    """``video id -> annotation name`` from ``video_to_annotation.csv``."""
    with open(csv_path, newline="") as handle:
        return {row[0].strip(): row[1].strip() for row in csv.reader(handle) if len(row) >= 2}


def annotation_path_for_video(layouts_dir: str | Path, video_id: str) -> Path:
    """``<layouts_dir>/annotations/<name>.json`` of an ARKit video id (KeyError if unknown)."""
    layouts_dir = Path(layouts_dir)
    mapping = read_video_to_annotation(layouts_dir / "video_to_annotation.csv")
    return layouts_dir / "annotations" / f"{mapping[str(video_id)]}.json"


def load_arkit_scan(
    point_cloud_path: str | Path, annotation_path: str | Path, scan_id: str | None = None
) -> Scan:
    """An ARKit scan (any point cloud format of :mod:`omnipq.data.pointcloud`) labelled with
    its crowd-sourced walls; domain ``arkit``.

    Raises:
        ScanError for a stub annotation (no walls), a bad annotation or a bad point cloud.
    """
    if is_stub(annotation_path):
        raise ScanError(str(annotation_path), "empty stub annotation (< 60 bytes), no walls")
    scan = load_point_cloud(point_cloud_path, domain="arkit", scan_id=scan_id)
    walls = walls_from_arkit_annotation(annotation_path, scan.points[:, 2])
    return validate_scan(scan.with_(walls=walls))
