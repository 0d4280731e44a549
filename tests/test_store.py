"""The scan store: round trips (local, real S3 server), every bad-input case, folder reads."""

from __future__ import annotations

import io
import logging
import os
import socket
import zipfile

import numpy as np
import pytest

from omnipq.data.scan import Scan, ScanError
from omnipq.data.store import (
    dataset_stats,
    decode_scan,
    encode_scan,
    list_scan_paths,
    read_folder,
    read_scan,
    write_scan,
)


def make_scan(scan_id: str = "room_a", num_points: int = 500, seed: int = 0, **kw) -> Scan:
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(num_points, 3))
    angle = rng.uniform(0, 2 * np.pi, size=3)
    walls = np.stack(
        [
            np.array([rng.normal(), rng.normal(), 1.3, np.cos(a), np.sin(a), 0.0, 3.0, 2.6])
            for a in angle
        ]
    ).astype(np.float32)
    fields = dict(
        scan_id=scan_id,
        points=rng.uniform(-3, 3, size=(num_points, 3)).astype(np.float32),
        colors=rng.integers(0, 256, size=(num_points, 3), dtype=np.uint8),
        normals=(normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32),
        walls=walls,
        domain="synthetic-scannet",
    )
    fields.update(kw)
    return Scan(**fields)


def assert_same_scan(a: Scan, b: Scan) -> None:
    assert a.scan_id == b.scan_id
    assert a.domain == b.domain
    for name in ("points", "colors", "normals", "walls"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=name)


def npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


# ---------------------------------------------------------------- round trips


def test_round_trip_local_all_fields(tmp_path):
    scan = make_scan()
    path = write_scan(scan, str(tmp_path / "ds"))
    assert path == str(tmp_path / "ds" / "room_a.npz")
    back = read_scan(path)
    assert_same_scan(scan, back)
    assert back.source == path
    # The on-disk names are exactly the documented ones (a reader in another language relies on it).
    with np.load(path, allow_pickle=False) as archive:
        assert sorted(archive.files) == ["colors", "domain", "normals", "points", "walls"]
        assert archive["domain"].ndim == 0
    # Atomic write leaves no temporary file behind.
    assert os.listdir(tmp_path / "ds") == ["room_a.npz"]


def test_round_trip_optional_fields_absent(tmp_path):
    scan = Scan("bare", np.arange(12, dtype=np.float32).reshape(4, 3))
    back = read_scan(write_scan(scan, str(tmp_path)))
    assert_same_scan(scan, back)
    assert not back.is_labelled and back.domain == "unknown"


def test_decode_bytes_matches_encode():
    scan = make_scan("from_ray")
    back = decode_scan(encode_scan(scan), "s3://bucket/prefix/from_ray.npz")
    assert_same_scan(scan, back)


def test_overwrite_replaces(tmp_path):
    write_scan(make_scan(seed=1), str(tmp_path))
    second = make_scan(seed=2)
    assert_same_scan(second, read_scan(write_scan(second, str(tmp_path))))


def test_real_scannet_scan_round_trip(tmp_path, shared_data):
    vert = np.load(shared_data / "scannet_sample" / "scene0000_00_vert.npy", allow_pickle=False)
    scan = Scan(
        "scene0000_00",
        points=vert[:, :3].astype(np.float32),
        colors=vert[:, 3:6].astype(np.uint8),
        domain="scannet",
    )
    back = read_scan(write_scan(scan, str(tmp_path)))
    assert_same_scan(scan, back)
    assert back.num_points == vert.shape[0]


def test_list_scan_paths_sorted_only_npz(tmp_path):
    for name in ("c", "a", "b"):
        write_scan(make_scan(name), str(tmp_path))
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "sub").mkdir()
    write_scan(make_scan("nested"), str(tmp_path / "sub"))
    assert list_scan_paths(str(tmp_path)) == [str(tmp_path / f"{n}.npz") for n in "abc"]


def test_missing_folder_is_scan_error(tmp_path):
    with pytest.raises(ScanError, match="does not exist"):
        list_scan_paths(str(tmp_path / "nope"))
    (tmp_path / "scan.npz").write_bytes(b"x")
    with pytest.raises(ScanError, match="scan.npz: is a file, not a folder of scans"):
        list_scan_paths(str(tmp_path / "scan.npz"))


def test_invalid_scan_id_rejected(tmp_path):
    with pytest.raises(ScanError, match="file name"):
        write_scan(make_scan("../escape"), str(tmp_path))


# ---------------------------------------------------------------- bad input

GOOD = make_scan()


def _truncated() -> bytes:
    data = encode_scan(GOOD)
    return data[: len(data) // 2]


def _corrupt_member() -> bytes:
    # Flip bytes inside the stored 'points' payload: the zip CRC must catch it.
    data = bytearray(encode_scan(GOOD))
    with zipfile.ZipFile(io.BytesIO(bytes(data))) as archive:
        info = archive.getinfo("points.npy")
    start = info.header_offset + 30 + len(info.filename) + 200
    data[start : start + 16] = bytes(16)
    return bytes(data)


def _npy_not_npz() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, GOOD.points)
    return buffer.getvalue()


BAD_CASES = {
    "missing_points": (npz_bytes(colors=GOOD.colors), "missing required array 'points'"),
    "points_shape": (npz_bytes(points=np.zeros((5, 4), np.float32)), "shape"),
    "points_dtype": (npz_bytes(points=np.zeros((5, 3), np.int32)), "dtype"),
    "points_1d": (npz_bytes(points=np.zeros(15, np.float32)), "shape"),
    "points_nan": (
        npz_bytes(points=np.array([[0, 0, 0], [np.nan, 1, 2]], np.float32)),
        "NaN/inf",
    ),
    "points_inf": (
        npz_bytes(points=np.array([[0, 0, np.inf]], np.float32)),
        "NaN/inf",
    ),
    "empty_scan": (npz_bytes(points=np.zeros((0, 3), np.float32)), "empty"),
    "colors_rows": (
        npz_bytes(points=GOOD.points, colors=GOOD.colors[:-1]),
        "'colors' has",
    ),
    "wall_not_unit": (
        npz_bytes(points=GOOD.points, walls=np.array([[0, 0, 1, 2, 0, 0, 1, 1]], np.float32)),
        "length",
    ),
    "wall_tilted": (
        npz_bytes(points=GOOD.points, walls=np.array([[0, 0, 1, 0.6, 0, 0.8, 1, 1]], np.float32)),
        "non-horizontal",
    ),
    "walls_shape": (npz_bytes(points=GOOD.points, walls=np.zeros((2, 7), np.float32)), "shape"),
    "object_array": (
        npz_bytes(points=np.array([object(), object(), object()], dtype=object)),
        "pickled",
    ),
    "domain_not_string": (npz_bytes(points=GOOD.points, domain=np.arange(3)), "'domain'"),
    "domain_not_utf8": (npz_bytes(points=GOOD.points, domain=np.array(b"\xff")), "not UTF-8"),
    "truncated": (_truncated(), "truncated or corrupt"),
    "corrupt_member": (_corrupt_member(), "truncated or corrupt"),
    "random_bytes": (os.urandom(300), "not an .npz"),
    "zip_garbage": (b"PK\x03\x04" + os.urandom(100), "truncated or corrupt"),
    "npy_not_npz": (_npy_not_npz(), "single .npy"),
    "zero_bytes": (b"", "empty"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_raises_scan_error_naming_file(tmp_path, case):
    data, problem = BAD_CASES[case]
    path = tmp_path / f"bad_{case}.npz"
    path.write_bytes(data)
    with pytest.raises(ScanError) as info:
        read_scan(str(path))
    assert f"bad_{case}.npz" in str(info.value)
    assert info.value.source == str(path)
    assert problem in info.value.problem, info.value.problem


def test_missing_file_is_scan_error(tmp_path):
    with pytest.raises(ScanError, match="ghost.npz: file not found"):
        read_scan(str(tmp_path / "ghost.npz"))


def test_unknown_arrays_are_ignored_with_warning(tmp_path, caplog):
    path = tmp_path / "extra.npz"
    path.write_bytes(npz_bytes(points=GOOD.points, future_field=np.ones(3)))
    with caplog.at_level(logging.WARNING, logger="omnipq.data.store"):
        scan = read_scan(str(path))
    np.testing.assert_array_equal(scan.points, GOOD.points)
    assert any("future_field" in r.message and "extra.npz" in r.message for r in caplog.records)


def _write_mixed_folder(write_bytes, write_good) -> tuple[list[Scan], list[str]]:
    good = [make_scan(f"good_{i}", seed=i) for i in range(3)]
    for scan in good:
        write_good(scan)
    bad_names = []
    for case in ("truncated", "object_array", "points_nan", "wall_tilted"):
        name = f"bad_{case}.npz"
        write_bytes(name, BAD_CASES[case][0])
        bad_names.append(name)
    return good, bad_names


def test_read_folder_keeps_good_reports_bad(tmp_path, caplog):
    folder = tmp_path / "mixed"
    folder.mkdir()
    good, bad_names = _write_mixed_folder(
        lambda name, data: (folder / name).write_bytes(data),
        lambda scan: write_scan(scan, str(folder)),
    )
    with caplog.at_level(logging.WARNING, logger="omnipq.data.store"):
        report = read_folder(str(folder), progress=False)
    assert report.num_ok == 3 and report.num_bad == 4
    for expected, got in zip(good, report.scans, strict=True):
        assert_same_scan(expected, got)
    assert sorted(os.path.basename(p) for p, _ in report.errors) == sorted(bad_names)
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert all(name in warned for name in bad_names)
    assert "3 scans, 4 bad" in warned
    # The threaded reader gives the same result in the same order.
    threaded = read_folder(str(folder), num_threads=3)
    assert [s.scan_id for s in threaded.scans] == [s.scan_id for s in report.scans]
    assert threaded.errors == report.errors


def test_dataset_stats_matches_hand_count(tmp_path):
    write_scan(make_scan("a", num_points=100), str(tmp_path))
    write_scan(make_scan("b", num_points=300, walls=None, domain="arkit"), str(tmp_path))
    walls5 = np.tile(make_scan().walls[:1], (5, 1))
    write_scan(make_scan("c", num_points=200, walls=walls5), str(tmp_path))
    (tmp_path / "z_bad.npz").write_bytes(b"junk")
    stats = dataset_stats(str(tmp_path))
    assert (stats.num_scans, stats.num_labelled, stats.num_bad) == (3, 2, 1)
    assert (stats.points_min, stats.points_mean, stats.points_max) == (100, 200.0, 300)
    assert (stats.walls_min, stats.walls_mean, stats.walls_max) == (3, 4.0, 5)
    assert stats.num_walls == 8
    assert stats.domains == {"arkit": 1, "synthetic-scannet": 2}
    # omnipq data stats fails on a folder with no readable scan (a wrong path, all bad).
    from argparse import Namespace

    from omnipq.data.store import run_stats

    assert run_stats(Namespace(folder=str(tmp_path))) == 0
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "x.npz").write_bytes(b"junk")
    assert run_stats(Namespace(folder=str(only_bad))) == 1


# ---------------------------------------------------------------- real S3 (moto server)


@pytest.mark.s3
def test_round_trip_s3_explicit_fs(s3fs_factory, s3_bucket):
    fs = s3fs_factory()
    scan = make_scan("s3_room")
    path = write_scan(scan, f"s3://{s3_bucket}/ds", fs=fs)
    assert path == f"s3://{s3_bucket}/ds/s3_room.npz"
    assert_same_scan(scan, read_scan(path, fs=fs))
    # A second, independent client sees the same object.
    assert_same_scan(scan, read_scan(path, fs=s3fs_factory()))
    assert list_scan_paths(f"s3://{s3_bucket}/ds", fs=fs) == [path]


def test_an_unreachable_s3_endpoint_is_a_scan_error_naming_the_file(monkeypatch):
    # botocore's connection errors are not OSErrors; one refused GET must not end a folder read.
    for proxy in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy"):
        monkeypatch.delenv(proxy, raising=False)  # a proxy would answer instead
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # closed again: nothing listens there
    options = {
        "key": "k",
        "secret": "s",
        "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}"},
        "config_kwargs": {"retries": {"max_attempts": 1}},
    }
    with pytest.raises(ScanError, match=r"s3://scans/room\.npz: cannot read file") as info:
        read_scan("s3://scans/room.npz", storage_options=options)
    assert "EndpointConnectionError" in info.value.problem


@pytest.mark.s3
def test_round_trip_s3_url_and_storage_options(s3_storage_options, s3_bucket):
    scan = make_scan("by_url")
    path = write_scan(scan, f"s3://{s3_bucket}/x", storage_options=s3_storage_options)
    assert_same_scan(scan, read_scan(path, storage_options=s3_storage_options))


@pytest.mark.s3
def test_s3_endpoint_from_environment(s3_server, s3fs_factory, s3_bucket, monkeypatch):
    scan = make_scan("by_env")
    write_scan(scan, f"s3://{s3_bucket}/env", fs=s3fs_factory())
    monkeypatch.setenv("OMNIPQ_S3_ENDPOINT", s3_server)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    back = read_scan(
        f"s3://{s3_bucket}/env/by_env.npz", storage_options={"skip_instance_cache": True}
    )
    assert_same_scan(scan, back)


@pytest.mark.s3
def test_read_folder_s3_mixed(s3fs_factory, s3_bucket):
    fs = s3fs_factory()
    folder = f"s3://{s3_bucket}/mixed"
    good, bad_names = _write_mixed_folder(
        lambda name, data: fs.pipe_file(f"{s3_bucket}/mixed/{name}", data),
        lambda scan: write_scan(scan, folder, fs=fs),
    )
    report = read_folder(folder, fs=s3fs_factory(), num_threads=4)
    assert report.num_ok == 3 and report.num_bad == 4
    for expected, got in zip(good, report.scans, strict=True):
        assert_same_scan(expected, got)
    assert sorted(p.rsplit("/", 1)[1] for p, _ in report.errors) == sorted(bad_names)
    assert all(p.startswith(f"s3://{s3_bucket}/mixed/") for p, _ in report.errors)
