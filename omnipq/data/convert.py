"""``omnipq data convert``: real scans -> the project's ``.npz`` dataset folder.

Formats:
    scannet     ``--input`` a VoteNet folder (or one ``<id>_vert.npy``); with
                ``--annotations`` a SceneCAD ``scannet_planes`` folder, scans that have a
                ``<id>.json`` there get its walls (aligned by their ``_meta.txt``), the rest
                are written unlabelled.
    arkit       ``--input`` a point cloud file or folder whose file names start with the
                ARKit video id (``41069021_3dod_mesh.ply``); ``--annotations`` the release
                folder holding ``annotations/`` and ``video_to_annotation.csv`` (required).
    pointcloud  ``--input`` a point cloud file or folder, written unlabelled.

A file that cannot be converted is reported (one warning naming it and why) and skipped;
the summary counts written, unlabelled and skipped scans.
"""

from __future__ import annotations

import argparse
import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from omnipq.data.arkit import annotation_path_for_video, is_stub, load_arkit_scan
from omnipq.data.pointcloud import POINT_CLOUD_SUFFIXES, load_point_cloud
from omnipq.data.preprocess import ensure_normals
from omnipq.data.scan import Scan, ScanError, validate_scan
from omnipq.data.scannet import load_labelled_votenet_scan, load_votenet_scan, scan_ids_in_folder
from omnipq.data.store import ScanExistsError, write_scan

log = logging.getLogger(__name__)

FORMATS = ("scannet", "arkit", "pointcloud")


@dataclass
class ConvertReport:
    """What a conversion did.

    Fields:
        written: paths of the written ``.npz`` files.
        num_unlabelled: how many of them carry no walls.
        skipped: ``(source, reason)`` of every input that was not converted.
        kept: paths of the scans already in the output, left as they were (no
            ``overwrite``): a conversion run again over its own output keeps them.
    """

    written: list[str] = field(default_factory=list)
    num_unlabelled: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (
            f"converted {len(self.written)} scans ({self.num_unlabelled} unlabelled), "
            f"kept {len(self.kept)} already there, skipped {len(self.skipped)}"
        )


def _point_cloud_files(input_path: Path) -> list[Path]:
    if input_path.is_file():
        return [input_path]
    return sorted(p for p in input_path.iterdir() if p.suffix.lower() in POINT_CLOUD_SUFFIXES)


def _scannet_scans(
    input_path: Path, annotations: Path | None
) -> Iterator[tuple[str, Callable[[], Scan]]]:
    if input_path.is_file():
        folder, ids = input_path.parent, [input_path.name.removesuffix("_vert.npy")]
    else:
        folder, ids = input_path, scan_ids_in_folder(input_path)
    for scan_id in ids:
        if annotations is not None and (annotations / f"{scan_id}.json").is_file():
            yield scan_id, lambda i=scan_id: load_labelled_votenet_scan(folder, i, annotations)
        else:
            yield scan_id, lambda i=scan_id: load_votenet_scan(folder, i)


def _arkit_scans(input_path: Path, layouts_dir: Path) -> Iterator[tuple[str, Callable[[], Scan]]]:
    for path in _point_cloud_files(input_path):
        match = re.match(r"\d+", path.name)
        if match is None:
            yield str(path), _fail(str(path), "file name does not start with an ARKit video id")
            continue
        video_id = match.group(0)

        def load(path: Path = path, video_id: str = video_id) -> Scan:
            try:
                annotation = annotation_path_for_video(layouts_dir, video_id)
            except KeyError:
                raise ScanError(
                    str(path), f"video {video_id} is not in video_to_annotation.csv"
                ) from None
            if not annotation.is_file():
                raise ScanError(str(annotation), "annotation file missing")
            if is_stub(annotation):
                raise ScanError(str(annotation), "empty stub annotation (< 60 bytes)")
            return load_arkit_scan(path, annotation, scan_id=video_id)

        yield str(path), load


def _fail(source: str, problem: str):
    def load() -> Scan:
        raise ScanError(source, problem)

    return load


def convert_scans(
    format: str,
    input_path: str | Path,
    out: str,
    annotations: str | Path | None = None,
    normals: bool = False,
    overwrite: bool = False,
) -> ConvertReport:
    """Convert every scan of ``input_path`` into ``out`` (a folder or URL; see module doc).

    A scan whose file is already in ``out`` is skipped (and reported) unless ``overwrite``."""
    if format not in FORMATS:
        raise ValueError(f"--format {format!r} is not one of {FORMATS}")
    input_path = Path(input_path)
    if not input_path.exists():
        raise FileNotFoundError(f"{input_path}: no such file or folder")
    annotations = None if annotations is None else Path(annotations)
    match format:
        case "scannet":
            scans = _scannet_scans(input_path, annotations)
        case "arkit":
            if annotations is None:
                raise ValueError("--format arkit needs --annotations (the ARKit layouts folder)")
            scans = _arkit_scans(input_path, annotations)
        case _:
            scans = (
                (str(p), lambda p=p: load_point_cloud(p)) for p in _point_cloud_files(input_path)
            )
    report = ConvertReport()
    # casefold(scan id) -> (scan id, the source it was written from): ids that differ only in
    # case name one file on a case-insensitive file system (macOS, Windows).
    written_from: dict[str, tuple[str, str]] = {}
    for source, load in scans:
        try:
            scan = load()
            if (earlier := written_from.get(scan.scan_id.casefold())) is not None:
                # Two inputs with one id (room.ply beside room.npy, two clouds of one ARKit
                # video) would land on one .npz: the second would silently replace the first.
                raise ScanError(
                    source,
                    f"scan id {scan.scan_id!r} was already written from {earlier[1]}"
                    + ("" if earlier[0] == scan.scan_id else f" (as {earlier[0]!r})"),
                )
            if normals:
                scan = validate_scan(ensure_normals(scan))
            report.written.append(write_scan(scan, out, overwrite=overwrite))
        except ScanExistsError as error:
            log.info("keeping %s (it is already there; --overwrite replaces it)", error.source)
            report.kept.append(error.source)
            written_from[scan.scan_id.casefold()] = (scan.scan_id, source)
            continue
        except ImportError:  # open3d unusable: no input is to blame, and none would convert
            raise
        except Exception as error:  # noqa: BLE001 - one bad input never ends a conversion
            log.warning("skipping %s: %s", source, error)
            report.skipped.append((source, str(error)))
            continue
        written_from[scan.scan_id.casefold()] = (scan.scan_id, source)
        report.num_unlabelled += int(not scan.is_labelled)
    return report


def run_convert(args: argparse.Namespace) -> int:
    """``omnipq data convert --format F --input PATH --out DIR [--annotations DIR] [--normals]
    [--overwrite]``.

    Returns 0 when at least one scan was written or was already there, 1 otherwise.
    """
    report = convert_scans(
        args.format,
        args.input,
        args.out,
        args.annotations,
        args.normals,
        overwrite=bool(getattr(args, "overwrite", False)),
    )
    print(f"{report.summary()} -> {args.out}")
    for source, reason in report.skipped:
        print(f"  skipped {source}: {reason}")
    return 0 if report.written or report.kept else 1
