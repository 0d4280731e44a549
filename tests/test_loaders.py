"""Real-data loaders (ScanNet VoteNet layout, ARKit annotations, point cloud files),
the SceneCAD converter against closed-form rooms, normal estimation and conversion."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from omnipq.data.arkit import (
    annotation_path_for_video,
    is_stub,
    load_arkit_scan,
    read_video_to_annotation,
    walls_from_arkit_annotation,
)
from omnipq.data.convert import convert_scans, run_convert
from omnipq.data.pointcloud import estimate_normals, load_point_cloud, write_point_cloud
from omnipq.data.scan import MAX_WALLS, Scan, ScanError, cap_walls, validate_scan
from omnipq.data.scannet import (
    load_labelled_votenet_scan,
    load_scenecad_json,
    load_votenet_scan,
    parse_axis_alignment,
    scan_ids_in_folder,
    wall_point_mask,
    walls_from_scenecad,
)
from omnipq.data.store import read_scan

# ---------------------------------------------------------------- synthetic rooms

ROOM = (6.0, 4.0, 2.8)  # x, y extents and height of the box room, axis-aligned frame


def box_room_walls() -> np.ndarray:
    """Closed form: the 4 walls of [0, 6] x [0, 4] x [0, 2.8], normals inward, float64."""
    lx, ly, h = ROOM
    return np.array(
        [
            [lx / 2, 0.0, h / 2, 0, 1, 0, lx, h],
            [lx, ly / 2, h / 2, -1, 0, 0, ly, h],
            [lx / 2, ly, h / 2, 0, -1, 0, lx, h],
            [0.0, ly / 2, h / 2, 1, 0, 0, ly, h],
        ]
    )


def box_room_points(rng: np.random.Generator, spacing: float = 0.05):
    """Points on the 4 walls, floor and ceiling of the box room with analytic inward
    normals: (N, 3) points, (N, 3) normals, (N,) bool wall mask."""
    lx, ly, h = ROOM
    pts, nrm, wall = [], [], []

    def face(origin, u, v, normal, is_wall):
        nu, nv = int(np.linalg.norm(u) / spacing), int(np.linalg.norm(v) / spacing)
        a, b = rng.uniform(size=(2, nu * nv))
        pts.append(np.asarray(origin) + a[:, None] * np.asarray(u) + b[:, None] * np.asarray(v))
        nrm.append(np.tile(normal, (nu * nv, 1)))
        wall.append(np.full(nu * nv, is_wall))

    face([0, 0, 0], [lx, 0, 0], [0, 0, h], [0, 1, 0], True)
    face([0, ly, 0], [lx, 0, 0], [0, 0, h], [0, -1, 0], True)
    face([0, 0, 0], [0, ly, 0], [0, 0, h], [1, 0, 0], True)
    face([lx, 0, 0], [0, ly, 0], [0, 0, h], [-1, 0, 0], True)
    face([0, 0, 0], [lx, 0, 0], [0, ly, 0], [0, 0, 1], False)
    face([0, 0, h], [lx, 0, 0], [0, ly, 0], [0, 0, -1], False)
    points = np.concatenate(pts) + rng.normal(scale=0.003, size=(sum(map(len, pts)), 3))
    return points.astype(np.float32), np.concatenate(nrm), np.concatenate(wall)


def axis_alignment(angle: float, shift) -> np.ndarray:
    """A ScanNet-like axisAlignment: rotation about z then a translation."""
    c, s = math.cos(angle), math.sin(angle)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = shift
    return m


def to_scenecad_frame(aligned: np.ndarray, alignment: np.ndarray) -> np.ndarray:
    """Aligned z-up (V, 3) -> raw SceneCAD y-up: undo axisAlignment, then invert
    (x, y, z) -> (x, -z, y), i.e. (x, y, z)_zup -> (x, z, -y)_yup."""
    raw = (np.linalg.inv(alignment) @ np.c_[aligned, np.ones(len(aligned))].T).T[:, :3]
    return np.stack([raw[:, 0], raw[:, 2], -raw[:, 1]], axis=1)


def room_polygons_aligned() -> list[np.ndarray]:
    """Wall, floor and ceiling rectangles of the box room (aligned frame), with varied
    vertex orders, plus a 5-vertex wall and a tilted quad that must both be dropped."""
    lx, ly, h = ROOM
    c = np.array([[0, 0], [lx, 0], [lx, ly], [0, ly]], float)
    walls = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        quad = np.array([[*a, 0], [*b, 0], [*b, h], [*a, h]])
        walls.append(quad[[(0, 1, 2, 3), (3, 2, 1, 0), (2, 0, 3, 1), (1, 3, 0, 2)][i], :])
    floor = np.c_[c, np.zeros(4)]
    ceiling = np.c_[c, np.full(4, h)]
    pentagon = np.array([[0, 0, 0], [lx, 0, 0], [lx, 0, h], [lx / 2, 0, h + 0.3], [0, 0, h]])
    tilted = np.array([[1, 1, 0], [2, 1, 0], [2, 2, 1], [1, 2, 1]], float)  # 45 degrees
    return walls[:2] + [floor, pentagon] + walls[2:] + [ceiling, tilted]


def assert_same_walls(got: np.ndarray, expected: np.ndarray, atol: float = 1e-5) -> None:
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=atol)


# ---------------------------------------------------------------- SceneCAD


@pytest.mark.parametrize("angle", [0.0, 0.33, -1.9])
def test_scenecad_walls_match_closed_form(angle):
    alignment = axis_alignment(angle, [-5.4, -2.9, -0.06])
    polygons = [to_scenecad_frame(p, alignment) for p in room_polygons_aligned()]
    walls = walls_from_scenecad(polygons, alignment)
    assert_same_walls(walls, box_room_walls())
    validate_scan(Scan("room", np.zeros((1, 3), np.float32), walls=walls))


def test_scenecad_json_and_labelled_scan(tmp_path):
    alignment = axis_alignment(0.7, [1.0, -2.0, 0.1])
    polygons = [to_scenecad_frame(p, alignment) for p in room_polygons_aligned()]
    # The scannet_planes format: shared vertex list, polygons as index lists.
    verts = np.concatenate(polygons)
    starts = np.cumsum([0] + [len(p) for p in polygons])
    quads = [list(range(starts[i], starts[i + 1])) for i in range(len(polygons))]
    (tmp_path / "planes").mkdir()
    (tmp_path / "planes" / "scene9999_00.json").write_text(
        json.dumps({"verts": verts.tolist(), "quads": quads})
    )
    assert_same_walls(
        load_scenecad_json(tmp_path / "planes" / "scene9999_00.json", alignment), box_room_walls()
    )

    rng = np.random.default_rng(0)
    points, _, _ = box_room_points(rng, spacing=0.2)
    vert = np.c_[points, rng.integers(0, 256, size=(len(points), 3))].astype(np.float32)
    np.save(tmp_path / "scene9999_00_vert.npy", vert)
    numbers = " ".join(f"{v:.9f}" for v in alignment.ravel())
    (tmp_path / "scene9999_00_meta.txt").write_text(
        f"axisAlignment = {numbers}\nsceneType = Test\n"
    )
    np.testing.assert_allclose(
        parse_axis_alignment(tmp_path / "scene9999_00_meta.txt"), alignment, atol=1e-8
    )
    scan = load_labelled_votenet_scan(tmp_path, "scene9999_00", tmp_path / "planes")
    assert scan.is_labelled and scan.domain == "scannet"
    assert_same_walls(scan.walls, box_room_walls())
    with pytest.raises(ScanError, match="not a SceneCAD"):
        (tmp_path / "bad.json").write_text('{"verts": [[0, 0, 0]]}')
        load_scenecad_json(tmp_path / "bad.json")


def test_scenecad_keeps_at_most_32_walls_and_says_so(caplog):
    rng = np.random.default_rng(1)
    polygons = []
    for _ in range(40):
        x, y = rng.uniform(0, 10, size=2)
        # y-up frame, identity alignment: a vertical quad in the x / y-up plane at depth z.
        polygons.append(np.array([[x, 0, -y], [x + 1, 0, -y], [x + 1, 2, -y], [x, 2, -y]]))
    every = walls_from_scenecad(polygons, np.eye(4))
    assert every.shape == (40, 8)
    np.testing.assert_allclose(every[:, 6:8], np.tile([1.0, 2.0], (40, 1)), atol=1e-9)
    # The loaders keep the SceneCAD convention's first 32, with a warning naming the file.
    with caplog.at_level(logging.WARNING, logger="omnipq.data.scan"):
        walls = cap_walls(every, "scene0000_00.json")
    np.testing.assert_array_equal(walls, every[:MAX_WALLS])
    assert "scene0000_00.json: 40 walls, keeping the first 32" in caplog.text
    caplog.clear()
    np.testing.assert_array_equal(cap_walls(every[:5], "x.json"), every[:5])
    assert not caplog.text


# ---------------------------------------------------------------- ScanNet (real)


def test_votenet_scans_load(shared_data):
    folder = shared_data / "scannet_sample"
    ids = scan_ids_in_folder(folder)
    assert len(ids) == 11
    for scan_id in ids:
        raw = np.load(folder / f"{scan_id}_vert.npy")
        scan = load_votenet_scan(folder, scan_id)
        assert scan.domain == "scannet" and scan.walls is None and scan.scan_id == scan_id
        np.testing.assert_array_equal(scan.points, raw[:, :3])
        np.testing.assert_array_equal(scan.colors, raw[:, 3:6].astype(np.uint8))
        alignment = parse_axis_alignment(folder / f"{scan_id}_meta.txt")
        rotation = alignment[:3, :3]
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
        assert np.isclose(np.linalg.det(rotation), 1.0, atol=1e-5)
        np.testing.assert_allclose(rotation[2], [0, 0, 1], atol=1e-6)  # a z rotation
    with pytest.raises(ScanError, match="no such file"):
        load_votenet_scan(folder, "scene9999_99")


def test_real_wall_points_have_horizontal_normals(shared_data):
    """Human wall labels vs estimated normals: wall points face sideways, floor points up."""
    folder = shared_data / "scannet_sample"
    scan = load_votenet_scan(folder, "scene0000_00")
    normals = estimate_normals(scan.points, k=30)
    wall = wall_point_mask(folder, "scene0000_00")
    floor = np.load(folder / "scene0000_00_sem_label.npy") == 2
    assert wall.sum() > 1000 and floor.sum() > 1000
    assert np.mean(np.abs(normals[wall, 2]) < 0.3) > 0.8
    assert np.mean(normals[floor, 2] > 0.8) > 0.8  # up, towards the room interior


def test_ply_round_trip_real_scan(shared_data, tmp_path):
    scan = load_votenet_scan(shared_data / "scannet_sample", "scene0001_00")
    path = tmp_path / "scene0001_00.ply"
    write_point_cloud(scan, path)
    # An independent reader: open3d's own PLY parser, then ours.
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), scan.points, atol=1e-6)
    back = load_point_cloud(path)
    np.testing.assert_allclose(back.points, scan.points, atol=1e-6)
    np.testing.assert_array_equal(back.colors, scan.colors)
    assert back.walls is None and back.scan_id == "scene0001_00"


# ---------------------------------------------------------------- point cloud files, normals


def test_estimated_normals_match_box_room():
    rng = np.random.default_rng(0)
    points, analytic, wall = box_room_points(rng)
    normals = estimate_normals(points, k=30)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    dots = np.einsum("nc,nc->n", normals, analytic)
    # |dot| > 0.9 and the right sign (inward) on > 95 % of wall points.
    assert np.mean(dots[wall] > 0.9) > 0.95
    assert np.mean(dots[~wall] > 0.9) > 0.95
    # A 0.1 m ball only mixes faces within 0.1 m of an edge.
    radius = estimate_normals(points, k=60, radius=0.1)
    assert np.mean(np.einsum("nc,nc->n", radius, analytic)[wall] > 0.9) > 0.95


def test_point_cloud_formats(tmp_path):
    rng = np.random.default_rng(2)
    points = rng.uniform(-2, 2, size=(300, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(300, 3))
    normals = rng.normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    np.save(tmp_path / "a.npy", points)
    np.savetxt(tmp_path / "b.txt", np.c_[points, colors])
    np.savetxt(tmp_path / "c.csv", np.c_[points, colors, normals], delimiter=",")
    np.savetxt(tmp_path / "d.xyz", points)
    for name in ("a.npy", "b.txt", "c.csv", "d.xyz"):
        scan = load_point_cloud(tmp_path / name)
        np.testing.assert_allclose(scan.points, points, atol=1e-5)
        assert scan.walls is None and scan.scan_id == name.split(".")[0]
    np.testing.assert_array_equal(
        load_point_cloud(tmp_path / "b.txt").colors, colors.astype(np.uint8)
    )
    np.testing.assert_allclose(load_point_cloud(tmp_path / "c.csv").normals, normals, atol=1e-5)
    (tmp_path / "empty.ply").write_text("not a ply")
    with pytest.raises(ScanError):
        load_point_cloud(tmp_path / "empty.ply")
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    with pytest.raises(ScanError, match="unsupported"):
        load_point_cloud(tmp_path / "a.obj")


# ---------------------------------------------------------------- ARKit (real annotations)


def test_all_arkit_annotations_parse(shared_data):
    folder = shared_data / "arkitscenes_layouts" / "annotations"
    files = sorted(folder.glob("*.json"))
    assert len(files) == 536
    points_z = np.random.default_rng(0).uniform(-0.2, 2.6, size=5000)
    z_low, z_high = np.percentile(points_z, [5, 98])
    num_stubs = num_parsed = 0
    for path in files:
        if os.stat(path).st_size < 60:
            assert is_stub(path)
            num_stubs += 1
            continue
        assert not is_stub(path)
        labels = json.loads(path.read_text())["labels"]
        walls = walls_from_arkit_annotation(path, points_z)
        assert walls.shape == (min(len(labels), MAX_WALLS), 8)
        validate_scan(Scan(path.stem, np.zeros((1, 3), np.float32), walls=walls))
        for wall, label in zip(walls, labels, strict=True):
            loc, dim = label["box3d"]["location"], label["box3d"]["dimension"]
            np.testing.assert_allclose(wall[:2], [loc["x"], loc["y"]], atol=1e-5)
            axis = 0 if dim["width"] < dim["length"] else 1
            assert abs(wall[3 + axis]) == 1.0 and wall[3 + (1 - axis)] == 0.0
            assert wall[6] == pytest.approx(max(dim["width"], dim["length"]), abs=1e-5)
            assert wall[2] == pytest.approx((z_low + z_high) / 2, abs=1e-5)
            assert wall[7] == pytest.approx(z_high - z_low, abs=1e-5)
        num_parsed += 1
    assert (num_stubs, num_parsed) == (45, 491)


def arkit_room_points(annotation: Path, rng: np.random.Generator) -> np.ndarray:
    """A point cloud built around an annotation: points in every wall box from z = 0 to
    2.5 m, plus a floor over the boxes' footprint."""
    pts = []
    for label in json.loads(annotation.read_text())["labels"]:
        loc, dim = label["box3d"]["location"], label["box3d"]["dimension"]
        n = 400
        pts.append(
            np.c_[
                loc["x"] + rng.uniform(-0.5, 0.5, n) * dim["width"],
                loc["y"] + rng.uniform(-0.5, 0.5, n) * dim["length"],
                rng.uniform(0.0, 2.5, n),
            ]
        )
    walls = np.concatenate(pts)
    lo, hi = walls[:, :2].min(0), walls[:, :2].max(0)
    floor = np.c_[rng.uniform(lo, hi, size=(1000, 2)), np.zeros(1000)]
    return np.concatenate([walls, floor]).astype(np.float32)


def test_load_arkit_scan_via_video_mapping(shared_data, tmp_path):
    layouts = shared_data / "arkitscenes_layouts"
    mapping = read_video_to_annotation(layouts / "video_to_annotation.csv")
    assert len(mapping) == 536 and mapping["41069021"] == "000000"
    annotation = annotation_path_for_video(layouts, "41069021")
    assert annotation == layouts / "annotations" / "000000.json"
    points = arkit_room_points(annotation, np.random.default_rng(0))
    ply = tmp_path / "41069021_3dod_mesh.ply"
    write_point_cloud(Scan("x", points), ply)
    scan = load_arkit_scan(ply, annotation)
    assert scan.domain == "arkit" and scan.is_labelled
    labels = json.loads(annotation.read_text())["labels"]
    assert len(scan.walls) == len(labels)
    z_low, z_high = np.percentile(points[:, 2].astype(np.float64), [5, 98])
    np.testing.assert_allclose(scan.walls[:, 2], (z_low + z_high) / 2, atol=1e-4)
    np.testing.assert_allclose(scan.walls[:, 7], z_high - z_low, atol=1e-4)
    # The wall's own points lie within half its thickness of its plane.
    for wall, label in zip(scan.walls, labels, strict=True):
        thickness = min(label["box3d"]["dimension"]["width"], label["box3d"]["dimension"]["length"])
        inside = np.all(
            np.abs(points[:, :2] - wall[:2])
            <= 1e-6
            + np.array(
                [label["box3d"]["dimension"]["width"], label["box3d"]["dimension"]["length"]]
            )
            / 2,
            axis=1,
        )
        assert np.abs((points[inside, :2] - wall[:2]) @ wall[3:5]).max() <= thickness / 2 + 1e-5
    stub = layouts / "annotations" / f"{mapping['41125722']}.json"
    with pytest.raises(ScanError, match="stub"):
        load_arkit_scan(ply, stub)


# ---------------------------------------------------------------- convert


def _args(**kw) -> argparse.Namespace:
    return argparse.Namespace(**{"annotations": None, "normals": False, **kw})


def test_convert_scannet_skips_bad_files(shared_data, tmp_path):
    src = tmp_path / "votenet"
    src.mkdir()
    for scan_id in ("scene0002_00", "scene0003_00"):
        for suffix in ("_vert.npy", "_meta.txt"):
            shutil.copy(shared_data / "scannet_sample" / f"{scan_id}{suffix}", src)
    np.save(src / "scene9999_00_vert.npy", np.zeros((10, 2), np.float32))  # malformed
    out = tmp_path / "out"
    assert run_convert(_args(format="scannet", input=str(src), out=str(out))) == 0
    assert sorted(p.name for p in out.glob("*.npz")) == ["scene0002_00.npz", "scene0003_00.npz"]
    back = read_scan(str(out / "scene0002_00.npz"))
    raw = np.load(src / "scene0002_00_vert.npy")
    np.testing.assert_array_equal(back.points, raw[:, :3])
    assert back.domain == "scannet" and back.walls is None


def test_convert_arkit_and_pointcloud(shared_data, tmp_path):
    layouts = shared_data / "arkitscenes_layouts"
    src = tmp_path / "arkit"
    src.mkdir()
    rng = np.random.default_rng(1)
    points = arkit_room_points(layouts / "annotations" / "000001.json", rng)
    write_point_cloud(Scan("x", points), src / "41069025_3dod_mesh.ply")  # -> 000001
    write_point_cloud(Scan("x", points), src / "41125722_3dod_mesh.ply")  # -> stub 000010
    write_point_cloud(Scan("x", points), src / "mesh.ply")  # no video id
    out = tmp_path / "out"
    args = _args(
        format="arkit", input=str(src), out=str(out), annotations=str(layouts), normals=True
    )
    assert run_convert(args) == 0
    assert [p.name for p in out.glob("*.npz")] == ["41069025.npz"]
    back = read_scan(str(out / "41069025.npz"))
    expected = walls_from_arkit_annotation(layouts / "annotations" / "000001.json", points[:, 2])
    np.testing.assert_allclose(back.walls, expected, atol=1e-6)
    assert back.domain == "arkit"
    # The stored normals are unit vectors across the walls: the points within 2 cm of a wall's
    # plane and inside its rectangle have normals along that wall's.
    np.testing.assert_allclose(np.linalg.norm(back.normals, axis=1), 1.0, atol=1e-5)
    aligned = []
    for wall in back.walls:
        centre, normal, width = wall[:3], wall[3:6], wall[6]
        offset = back.points - centre
        along = np.cross([0.0, 0.0, 1.0], normal)
        near = (np.abs(offset @ normal) < 0.02) & (np.abs(offset @ along) < 0.4 * width)
        aligned.append(np.abs(back.normals[near] @ normal) > 0.9)
    aligned = np.concatenate(aligned)
    assert len(aligned) > 100 and aligned.mean() > 0.85, (len(aligned), aligned.mean())

    out2 = tmp_path / "out2"
    np.save(src / "extra.npy", points)
    (src / "broken.txt").write_text("1 2\n")
    assert run_convert(_args(format="pointcloud", input=str(src), out=str(out2))) == 0
    assert len(list(out2.glob("*.npz"))) == 4  # 3 ply + 1 npy; broken.txt skipped


def test_a_truncated_ply_is_refused_not_filled_in(tmp_path):
    # open3d reads a PLY cut short with a warning only, and hands back the header's number of
    # points, the missing ones zeros or stale memory.
    points = np.random.default_rng(5).uniform(0, 4, size=(2000, 3)).astype(np.float32)
    whole = tmp_path / "whole.ply"
    write_point_cloud(Scan("x", points), whole)
    np.testing.assert_allclose(load_point_cloud(whole).points, points, atol=1e-6)
    data = whole.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[: len(data) - 24 * 1900])  # 100 of 2000 float64 xyz rows remain
    with pytest.raises(
        ScanError, match="cut.ply: truncated PLY: .* 2000 vertices, the file holds 100"
    ):
        load_point_cloud(cut)
    header = "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
    header += "property float z\nend_header\n"
    rows = "".join(f"{i} {i} 1\n" for i in range(5))
    (tmp_path / "ascii.ply").write_text(header + rows)
    assert load_point_cloud(tmp_path / "ascii.ply").num_points == 5
    (tmp_path / "short.ply").write_text(header + rows[:12])
    with pytest.raises(
        ScanError, match="short.ply: truncated PLY: .* 5 vertices, the file holds 2"
    ):
        load_point_cloud(tmp_path / "short.ply")
    (tmp_path / "noheader.ply").write_text("ply\nformat ascii 1.0\nelement vertex 5\n")
    with pytest.raises(ScanError, match="no end_header"):
        load_point_cloud(tmp_path / "noheader.ply")
    # A malformed header line is a bad file, not a crash of the folder's run.
    (tmp_path / "odd.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty\nend_header\n"
    )
    with pytest.raises(ScanError, match="odd.ply"):
        load_point_cloud(tmp_path / "odd.ply")


def test_a_text_cloud_with_lines_open3d_cannot_read_is_refused(tmp_path):
    # open3d skips such lines without a word: the scan would silently lose them.
    (tmp_path / "damaged.xyz").write_text("1 2 3\n4 5\nfoo bar baz\n")
    with pytest.raises(ScanError, match="damaged.xyz: 2 of its 3 lines are not points"):
        load_point_cloud(tmp_path / "damaged.xyz")
    (tmp_path / "blank_lines.xyz").write_text("# scan 7\n1 2 3\n4 5 6\n\n7 8 9\n")
    assert load_point_cloud(tmp_path / "blank_lines.xyz").num_points == 3
    # The text formats as open3d writes them read back whole (.pts after its count line).
    points = np.random.default_rng(6).uniform(0, 3, size=(50, 3)).astype(np.float32)
    normals = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (50, 1))
    colors = np.full((50, 3), 100, np.uint8)
    for suffix in (".xyz", ".xyzn", ".xyzrgb", ".pts"):
        cloud = Scan("x", points, normals=normals, colors=colors)
        write_point_cloud(cloud, tmp_path / f"cloud{suffix}")
        np.testing.assert_allclose(
            load_point_cloud(tmp_path / f"cloud{suffix}").points, points, atol=1e-4
        )


def test_convert_keeps_a_scan_already_in_the_output_unless_told_to_overwrite(tmp_path):
    from omnipq.data.store import write_scan

    rng = np.random.default_rng(4)
    out = tmp_path / "dataset"
    walls = np.array([[0, 0, 1, 1, 0, 0, 2, 2]], np.float32)
    labelled = Scan("room", rng.normal(size=(40, 3)).astype(np.float32), walls=walls)
    write_scan(labelled, str(out))
    src = tmp_path / "clouds"
    src.mkdir()
    np.save(src / "room.npy", rng.normal(size=(50, 3)).astype(np.float32))
    np.save(src / "hall.npy", rng.normal(size=(60, 3)).astype(np.float32))
    report = convert_scans("pointcloud", src, str(out))
    assert [Path(p).name for p in report.written] == ["hall.npz"]
    assert [Path(p).name for p in report.kept] == ["room.npz"] and not report.skipped
    kept = read_scan(str(out / "room.npz"))
    np.testing.assert_array_equal(kept.walls, walls)  # the labelled scan is whole
    # Run again over its own output: everything is kept, and that is a success.
    assert run_convert(_args(format="pointcloud", input=str(src), out=str(out))) == 0
    # --overwrite replaces it with the conversion.
    assert (
        run_convert(_args(format="pointcloud", input=str(src), out=str(out), overwrite=True)) == 0
    )
    assert read_scan(str(out / "room.npz")).walls is None


def test_convert_skips_a_second_input_with_the_same_scan_id(tmp_path):
    # room.npy and room.ply both become scan "room": the second must not replace the first.
    rng = np.random.default_rng(2)
    first, second = rng.normal(size=(50, 3)), rng.normal(size=(60, 3))
    src = tmp_path / "clouds"
    src.mkdir()
    np.save(src / "room.npy", first.astype(np.float32))
    write_point_cloud(Scan("x", second.astype(np.float32)), src / "room.ply")
    report = convert_scans("pointcloud", src, str(tmp_path / "out"))
    assert [Path(p).name for p in report.written] == ["room.npz"]
    ((source, reason),) = report.skipped
    assert source == str(src / "room.ply")
    assert "'room' was already written from" in reason and "room.npy" in reason
    kept = read_scan(str(tmp_path / "out" / "room.npz"))
    np.testing.assert_allclose(kept.points, first, atol=1e-6)  # the first input, untouched

    # Room.xyz's scan names the same file as room's on a case-insensitive file system.
    np.savetxt(src / "Room.xyz", second)
    report = convert_scans("pointcloud", src, str(tmp_path / "out2"))
    assert sorted(Path(p).name for p in report.written) == ["Room.npz"]
    assert sorted(Path(s).name for s, _ in report.skipped) == ["room.npy", "room.ply"]
    reasons = dict(report.skipped)
    assert "'room' was already written from" in reasons[str(src / "room.npy")]
    assert "Room.xyz (as 'Room')" in reasons[str(src / "room.npy")]


def test_training_imports_without_open3d_and_its_use_names_the_missing_package():
    # A GPU machine with torch alone runs the model and the train step; reading files and
    # normals need open3d and say so. `sys.modules["open3d"] = None` makes it unimportable.
    code = (
        "import sys; sys.modules['open3d'] = None\n"
        "import omnipq.training.step, omnipq.training.data, omnipq.training.local\n"
        "import numpy as np\n"
        "from omnipq.data.pointcloud import estimate_normals\n"
        "try:\n"
        "    estimate_normals(np.zeros((4, 3)))\n"
        "except ImportError as error:\n"
        "    print(error)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "omnipq needs open3d" in out.stdout and "pip install" in out.stdout
