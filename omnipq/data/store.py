"""The scan store: one ``<scan_id>.npz`` per scan in a folder, locally or on S3.

On disk a scan is an uncompressed ``.npz`` with arrays named exactly ``points``
(N, 3) float32, and optionally ``colors`` (N, 3) uint8, ``normals`` (N, 3)
float32, ``walls`` (G, 8) float32 and ``domain`` (a 0-d string array). A folder
is a dataset. A location is a local path or a URL such as ``s3://bucket/prefix``
(anything fsspec understands); an explicit ``fsspec`` filesystem may be passed
instead. For S3 the endpoint may come from ``OMNIPQ_S3_ENDPOINT`` or
``AWS_ENDPOINT_URL`` (MinIO, moto, Ceph ...).

Bad input always raises :class:`~omnipq.data.scan.ScanError` naming the file.
Arrays with any other name are ignored with a log warning (a newer writer may
add fields; refusing the whole scan would be harsher than useful). Object
arrays are never unpickled.
"""

from __future__ import annotations

import io
import logging
import os
import posixpath
import zipfile
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import fsspec
import numpy as np
from fsspec.implementations.local import LocalFileSystem

from omnipq.atomic import write_atomically
from omnipq.data.scan import Scan, ScanError, validate_scan

log = logging.getLogger(__name__)

SCAN_SUFFIX = ".npz"
KNOWN_ARRAYS = ("points", "colors", "normals", "walls", "domain")
ENDPOINT_ENV_VARS = ("OMNIPQ_S3_ENDPOINT", "AWS_ENDPOINT_URL")


# ---------------------------------------------------------------- locations


def storage_options_for(location: str, storage_options: dict | None = None) -> dict:
    """fsspec options for ``location``, with the S3 endpoint taken from the environment
    when the caller did not give one."""
    options = dict(storage_options or {})
    protocol = location.split("://", 1)[0] if "://" in location else "file"
    if protocol in ("s3", "s3a"):
        client_kwargs = dict(options.get("client_kwargs") or {})
        if "endpoint_url" not in options and "endpoint_url" not in client_kwargs:
            endpoint = next((os.environ[v] for v in ENDPOINT_ENV_VARS if os.environ.get(v)), None)
            if endpoint:
                client_kwargs["endpoint_url"] = endpoint
                options["client_kwargs"] = client_kwargs
    return options


def resolve_location(
    location: str, fs: fsspec.AbstractFileSystem | None = None, storage_options: dict | None = None
) -> tuple[fsspec.AbstractFileSystem, str]:
    """(filesystem, path inside it) for a local path or URL.

    With an explicit ``fs`` the URL's protocol is stripped and ``fs`` is used as is.
    """
    location = os.fspath(location)
    if fs is not None:
        return fs, fs._strip_protocol(location)
    return fsspec.core.url_to_fs(location, **storage_options_for(location, storage_options))


def _display_path(fs: fsspec.AbstractFileSystem, path: str) -> str:
    """A path the user can paste back: plain for local files, a URL otherwise."""
    if isinstance(fs, LocalFileSystem):
        return path
    return fs.unstrip_protocol(path)


def _is_local(fs: fsspec.AbstractFileSystem) -> bool:
    return isinstance(fs, LocalFileSystem)


# ---------------------------------------------------------------- encode / decode


def scan_id_from_source(source: str) -> str:
    """``s3://b/p/scene0000_00.npz`` -> ``scene0000_00``."""
    name = posixpath.basename(source.replace("\\", "/").rstrip("/"))
    return name[: -len(SCAN_SUFFIX)] if name.endswith(SCAN_SUFFIX) else name


def _check_scan_id(scan_id: str, source: str) -> None:
    if not scan_id or "/" in scan_id or "\\" in scan_id or scan_id in (".", ".."):
        raise ScanError(source, f"scan_id {scan_id!r} cannot be a file name")


def encode_scan(scan: Scan) -> bytes:
    """The ``.npz`` bytes of a validated scan (uncompressed: decoding is the hot path)."""
    scan = validate_scan(scan)
    arrays: dict[str, np.ndarray] = {"points": scan.points}
    for name in ("colors", "normals", "walls"):
        value = getattr(scan, name)
        if value is not None:
            arrays[name] = value
    arrays["domain"] = np.array(scan.domain)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _load_member(archive: np.lib.npyio.NpzFile, name: str, source: str) -> np.ndarray:
    try:
        return archive[name]
    except ValueError as err:
        if "allow_pickle" in str(err) or "Object arrays" in str(err):
            raise ScanError(
                source, f"array '{name}' holds pickled Python objects, which are not loaded"
            ) from err
        raise ScanError(source, f"array '{name}' is unreadable ({err})") from err
    except (zipfile.BadZipFile, EOFError, OSError, KeyError) as err:
        raise ScanError(source, f"array '{name}' is truncated or corrupt ({err})") from err
    except Exception as err:  # zlib.error and friends from a damaged archive
        raise ScanError(source, f"array '{name}' is truncated or corrupt ({err})") from err


def _decode_domain(value: np.ndarray, source: str) -> str:
    if value.ndim != 0 or value.dtype.kind not in ("U", "S"):
        raise ScanError(
            source, f"'domain' has shape {value.shape} dtype {value.dtype}, expected a 0-d string"
        )
    item = value.item()
    if not isinstance(item, bytes):
        return str(item)
    try:
        return item.decode()
    except UnicodeDecodeError as err:
        raise ScanError(source, f"'domain' is not UTF-8 text ({err})") from err


def decode_scan(data: bytes, source: str, scan_id: str | None = None) -> Scan:
    """Parse ``.npz`` bytes into a validated :class:`Scan`.

    Args:
        data: the file's bytes.
        source: the file's path or URL, for error messages; its stem is the scan id
            unless ``scan_id`` is given.
    Raises:
        ScanError naming ``source`` for any bad input.
    """
    scan_id = scan_id if scan_id is not None else scan_id_from_source(source)
    _check_scan_id(scan_id, source)
    if not data:
        raise ScanError(source, "file is empty (0 bytes)")
    if not data.startswith(b"PK"):
        kind = "a single .npy array" if data.startswith(b"\x93NUMPY") else "not a zip archive"
        raise ScanError(source, f"not an .npz archive ({kind})")
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as err:  # BadZipFile, EOFError, ValueError: all mean a damaged archive
        raise ScanError(source, f"truncated or corrupt .npz archive ({err})") from err
    with archive:
        names = set(archive.files)
        if "points" not in names:
            raise ScanError(
                source, f"missing required array 'points' (has {sorted(names) or 'nothing'})"
            )
        unknown = sorted(names - set(KNOWN_ARRAYS))
        if unknown:
            log.warning("%s: ignoring unknown arrays %s", source, unknown)
        values = {n: _load_member(archive, n, source) for n in KNOWN_ARRAYS if n in names}
    domain = _decode_domain(values["domain"], source) if "domain" in values else "unknown"
    scan = Scan(
        scan_id=scan_id,
        points=values["points"],
        colors=values.get("colors"),
        normals=values.get("normals"),
        walls=values.get("walls"),
        domain=domain,
        source=source,
    )
    return validate_scan(scan)


# ---------------------------------------------------------------- files


def read_scan(
    path: str, fs: fsspec.AbstractFileSystem | None = None, storage_options: dict | None = None
) -> Scan:
    """Read and validate one ``.npz`` scan from a local path or URL.

    Raises:
        ScanError naming the file (also when it cannot be read at all).
    """
    fs, inner = resolve_location(path, fs, storage_options)
    source = _display_path(fs, inner)
    try:
        data = fs.cat_file(inner)
    except FileNotFoundError as err:
        raise ScanError(source, "file not found") from err
    except OSError as err:
        raise ScanError(source, f"cannot read file ({err})") from err
    except Exception as err:  # a remote store's own errors (botocore's are not OSErrors)
        raise ScanError(source, f"cannot read file ({type(err).__name__}: {err})") from err
    return decode_scan(data, source)


class ScanExistsError(ScanError):
    """``write_scan(overwrite=False)`` found the scan's file already there."""


def write_scan(
    scan: Scan,
    folder: str,
    fs: fsspec.AbstractFileSystem | None = None,
    storage_options: dict | None = None,
    overwrite: bool = True,
) -> str:
    """Write ``<folder>/<scan_id>.npz`` and return its path (URL for remote stores).

    Locally the file appears atomically (temporary file in the same folder, then
    rename), so a reader never sees half a scan; an S3 PUT is atomic already.
    ``overwrite=False``: a scan already there is kept and ScanError names it (a conversion
    into a folder of labelled scans must not replace one with an unlabelled one).
    """
    fs, inner_folder = resolve_location(folder, fs, storage_options)
    path = posixpath.join(inner_folder, scan.scan_id + SCAN_SUFFIX)
    _check_scan_id(scan.scan_id, _display_path(fs, path))
    if not overwrite and fs.exists(path):
        raise ScanExistsError(_display_path(fs, path), "already exists (--overwrite replaces it)")
    data = encode_scan(scan)
    if _is_local(fs):
        write_atomically(path, lambda out: out.write(data))
    else:
        fs.pipe_file(path, data)
    return _display_path(fs, path)


def list_scan_paths(
    folder: str, fs: fsspec.AbstractFileSystem | None = None, storage_options: dict | None = None
) -> list[str]:
    """Sorted paths (URLs for remote stores) of the ``*.npz`` files directly in ``folder``.

    Raises:
        ScanError if the folder does not exist.
    """
    fs, inner = resolve_location(folder, fs, storage_options)
    inner = inner.rstrip("/")
    # Another process may have written since this filesystem listed the folder.
    fs.invalidate_cache(inner)
    if not fs.isdir(inner):
        problem = (
            "is a file, not a folder of scans" if fs.isfile(inner) else "folder does not exist"
        )
        raise ScanError(_display_path(fs, inner), problem)
    entries = fs.ls(inner, detail=True)
    paths = [
        e["name"]
        for e in entries
        if e.get("type") == "file" and posixpath.basename(e["name"]).endswith(SCAN_SUFFIX)
    ]
    return sorted(_display_path(fs, p) for p in paths)


@dataclass(frozen=True)
class FolderReport:
    """The outcome of reading a folder.

    Fields:
        folder: what was read.
        scans: every scan that was read and validated, in file-name order.
        errors: ``(path, message)`` for each file that was not.
    """

    folder: str
    scans: list[Scan] = field(default_factory=list, repr=False)
    errors: list[tuple[str, str]] = field(default_factory=list)

    @property
    def num_ok(self) -> int:
        return len(self.scans)

    @property
    def num_bad(self) -> int:
        return len(self.errors)


def iter_folder(
    folder: str,
    fs: fsspec.AbstractFileSystem | None = None,
    storage_options: dict | None = None,
    num_threads: int = 1,
) -> Iterator[tuple[str, Scan | ScanError]]:
    """Yield ``(path, scan or the ScanError it raised)`` for each file, in name order.

    ``num_threads > 1`` overlaps reads (worth it on S3, where each GET waits on the network).
    """
    fs, inner = resolve_location(folder, fs, storage_options)
    paths = list_scan_paths(inner, fs)

    def read_one(path: str) -> Scan | ScanError:
        try:
            return read_scan(path, fs)
        except ScanError as err:
            return err

    if num_threads <= 1:
        for path in paths:
            yield path, read_one(path)
        return
    with ThreadPoolExecutor(max_workers=num_threads) as pool:
        yield from zip(paths, pool.map(read_one, paths), strict=True)


def read_folder(
    folder: str,
    fs: fsspec.AbstractFileSystem | None = None,
    progress: bool = False,
    storage_options: dict | None = None,
    num_threads: int = 1,
) -> FolderReport:
    """Read every scan in a folder, keeping the good ones and reporting the bad ones.

    Logs a warning per bad file and one summary line; never raises for a bad file.
    """
    items = iter_folder(folder, fs, storage_options, num_threads)
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc=f"reading {folder}", unit="scan")
    scans: list[Scan] = []
    errors: list[tuple[str, str]] = []
    for path, result in items:
        if isinstance(result, ScanError):
            log.warning("skipping %s", result)
            errors.append((path, result.problem))
        else:
            scans.append(result)
    level = logging.WARNING if errors else logging.INFO
    log.log(level, "%s: read %d scans, %d bad files skipped", folder, len(scans), len(errors))
    return FolderReport(folder=os.fspath(folder), scans=scans, errors=errors)


# ---------------------------------------------------------------- statistics


@dataclass(frozen=True)
class DatasetStats:
    """Summary of a folder for ``omnipq data stats`` (point/wall figures over good scans;
    wall figures over labelled scans only)."""

    num_scans: int
    num_labelled: int
    num_bad: int
    points_min: int
    points_mean: float
    points_max: int
    walls_min: int
    walls_mean: float
    walls_max: int
    num_walls: int
    domains: dict[str, int]

    def as_dict(self) -> dict:
        return {
            "num_scans": self.num_scans,
            "num_labelled": self.num_labelled,
            "num_bad": self.num_bad,
            "points_per_scan": {
                "min": self.points_min,
                "mean": self.points_mean,
                "max": self.points_max,
            },
            "walls_per_labelled_scan": {
                "min": self.walls_min,
                "mean": self.walls_mean,
                "max": self.walls_max,
            },
            "num_walls": self.num_walls,
            "domains": dict(self.domains),
        }


def stats_from_counts(
    num_points: list[int], num_walls: list[int | None], domains: list[str], num_bad: int = 0
) -> DatasetStats:
    """Pure summary: per-scan point counts, wall counts (None: unlabelled) and domains."""
    points = np.asarray(num_points, dtype=np.int64)
    walls = np.asarray([w for w in num_walls if w is not None], dtype=np.int64)
    return DatasetStats(
        num_scans=len(points),
        num_labelled=len(walls),
        num_bad=num_bad,
        points_min=int(points.min()) if len(points) else 0,
        points_mean=float(points.mean()) if len(points) else 0.0,
        points_max=int(points.max()) if len(points) else 0,
        walls_min=int(walls.min()) if len(walls) else 0,
        walls_mean=float(walls.mean()) if len(walls) else 0.0,
        walls_max=int(walls.max()) if len(walls) else 0,
        num_walls=int(walls.sum()),
        domains=dict(sorted(Counter(domains).items())),
    )


def dataset_stats(
    folder: str,
    fs: fsspec.AbstractFileSystem | None = None,
    storage_options: dict | None = None,
    num_threads: int = 1,
) -> DatasetStats:
    """Statistics of a folder, streaming one scan at a time (memory stays one scan)."""
    num_points: list[int] = []
    num_walls: list[int | None] = []
    domains: list[str] = []
    num_bad = 0
    for _, result in iter_folder(folder, fs, storage_options, num_threads):
        if isinstance(result, ScanError):
            log.warning("skipping %s", result)
            num_bad += 1
            continue
        num_points.append(result.num_points)
        num_walls.append(None if result.walls is None else int(result.walls.shape[0]))
        domains.append(result.domain)
    return stats_from_counts(num_points, num_walls, domains, num_bad)


def run_stats(args) -> int:
    """``omnipq data stats FOLDER``: print the folder's statistics as one JSON object.

    Returns 1 when the folder holds no readable scan (a wrong path, or every file bad)."""
    import json

    stats = dataset_stats(args.folder, num_threads=4)
    print(json.dumps({"folder": args.folder, **stats.as_dict()}, indent=2))
    return 0 if stats.num_scans > 0 else 1
