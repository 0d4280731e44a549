"""The synthetic two-domain generator and the renderer.

References are independent float64 numpy / scipy computations on the generated
points and quads (wall support grids, nearest-wall sides, dense rectangle
sampling), never snapshots of generator output.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from omnipq.data.scan import MAX_WALLS, validate_scan
from omnipq.data.synth import (
    DOMAINS,
    SHAPES,
    describe_domains,
    generate_plan,
    generate_room,
    generate_room_with_plan,
    scan_id_for,
    scan_rng,
    synthesize_dataset,
)
from omnipq.viz import distance_to_quads, load_scannet_sample, render_scan

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
NUM_SCANS = 8  # per domain for the statistical checks


@cache
def _scans(domain: str, seed: int = 1, num: int = NUM_SCANS):
    return [
        generate_room_with_plan(domain, scan_rng(seed, i), scan_id_for(domain, seed, i))
        for i in range(num)
    ]


def _tangent(n: np.ndarray) -> np.ndarray:
    return np.stack([n[..., 1], -n[..., 0], np.zeros_like(n[..., 0])], axis=-1)


def _wall_support(
    points: np.ndarray, quad: np.ndarray, cell: float = 0.25, tol: float = 0.05
) -> float:
    """Fraction of the wall's cell x cell grid with a point within ``tol`` of the plane."""
    c, n, w, h = quad[:3], quad[3:6], quad[6], quad[7]
    rel = points - c
    d, a, b = rel @ n, rel @ _tangent(n), rel[:, 2]
    on = (np.abs(d) < tol) & (np.abs(a) < w / 2) & (np.abs(b) < h / 2)
    na, nb = max(1, int(w / cell)), max(1, int(h / cell))
    ia = np.clip(((a[on] + w / 2) / w * na).astype(int), 0, na - 1)
    ib = np.clip(((b[on] + h / 2) / h * nb).astype(int), 0, nb - 1)
    return len(np.unique(ia * nb + ib)) / (na * nb)


def _segment_distances(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 2), (G, 2), (G, 2) -> (N, G), float64 reference (independent of the generator's)."""
    out = np.empty((len(xy), len(a)))
    for g in range(len(a)):
        d = b[g] - a[g]
        t = np.clip(((xy - a[g]) @ d) / (d @ d), 0, 1)
        out[:, g] = np.hypot(*(xy - a[g] - t[:, None] * d).T)
    return out


# ------------------------------------------------------------------ determinism


def test_same_seed_same_arrays():
    a = generate_room("arkit", scan_rng(7, 3), "x")
    b = generate_room("arkit", scan_rng(7, 3), "x")
    for field in ("points", "normals", "colors", "walls"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    c = generate_room("arkit", scan_rng(7, 4), "x")
    assert c.points.shape != a.points.shape or not np.array_equal(c.points, a.points)


def test_random_yaw_rotates_the_same_room_about_z():
    from omnipq.data.synth import domain_params

    upright = generate_room("arkit", scan_rng(7, 3), "x", domain_params("arkit", False))
    turned = generate_room("arkit", scan_rng(7, 3), "x", domain_params("arkit", True))
    assert upright.points.shape == turned.points.shape
    a, b = upright.points.astype(np.float64), turned.points.astype(np.float64)
    np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-5)
    np.testing.assert_allclose(np.hypot(*b[:, :2].T), np.hypot(*a[:, :2].T), atol=1e-4)
    # one rotation for all points: the angle between the two xy vectors is the same everywhere
    angle = np.angle((b[:, 0] + 1j * b[:, 1]) / (a[:, 0] + 1j * a[:, 1]))
    far = np.hypot(*a[:, :2].T) > 0.5
    assert np.ptp(np.unwrap(angle[far])) < 1e-3 and abs(angle[far][0]) > 1e-3
    assert _axis_aligned_length_share(upright.walls) >= 0.5


def test_scan_independent_of_num_scans(tmp_path):
    from omnipq.data.store import read_scan

    few = synthesize_dataset("scannet", 2, 5, str(tmp_path / "few"), progress=False)
    many = synthesize_dataset("scannet", 3, 5, str(tmp_path / "many"), progress=False)
    assert [Path(p).name for p in few] == [f"synth-scannet-5-{i:05d}.npz" for i in range(2)]
    assert len(many) == 3
    for p, q in zip(few, many[:2], strict=True):
        s, t = read_scan(p), read_scan(q)
        assert s.scan_id == t.scan_id and s.domain == "synthetic-scannet"
        np.testing.assert_array_equal(s.points, t.points)
        np.testing.assert_array_equal(s.walls, t.walls)
        np.testing.assert_array_equal(s.normals, t.normals)


# ------------------------------------------------------------------ labels


@pytest.mark.parametrize("domain", list(DOMAINS))
def test_labels_valid(domain):
    for scan, _ in _scans(domain):
        validate_scan(scan)
        assert scan.domain == f"synthetic-{domain}"
        assert scan.scan_id.startswith(f"synth-{domain}-1-")
        assert 4 <= len(scan.walls) <= MAX_WALLS
        walls = scan.walls.astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(walls[:, 3:6], axis=1), 1.0, atol=1e-5)
        assert np.abs(walls[:, 5]).max() < 1e-6
        assert (
            (walls[:, 6] > 0.2).all()
            and (walls[:, 7] >= 2.2 - 1e-4).all()
            and (walls[:, 7] <= 3.5 + 1e-4).all()
        )
        np.testing.assert_allclose(
            np.linalg.norm(scan.normals.astype(np.float64), axis=1), 1.0, atol=1e-4
        )
        assert scan.colors is not None and scan.colors.dtype == np.uint8


@pytest.mark.parametrize("domain", list(DOMAINS))
def test_walls_supported_by_points(domain):
    """Most of every wall's area carries points; openings/occlusion/holes remove only part."""
    supports, widths = [], []
    for scan, _ in _scans(domain):
        pts = scan.points.astype(np.float64)
        for q in scan.walls.astype(np.float64):
            supports.append(_wall_support(pts, q))
            widths.append(q[6])
    supports, widths = np.array(supports), np.array(widths)
    long = supports[widths >= 1.0]
    assert (long >= 0.1).all(), f"a wall >= 1 m is almost empty: {long.min():.2f}"
    assert np.median(supports) > 0.6


@pytest.mark.parametrize("domain", list(DOMAINS))
def test_gt_normals_point_into_room(domain):
    """Floor points lie on the positive side of their nearest wall; point normals agree."""
    positive, total, agree = 0, 0, []
    for scan, plan in _scans(domain):
        q = scan.walls.astype(np.float64)
        pts = scan.points.astype(np.float64)
        # Just off each wall's centre along its normal is free room space, just behind it is not.
        mid = q[:, :2]
        assert plan.free_space(mid + 0.03 * q[:, 3:5]).all()
        assert not plan.free_space(mid - 0.03 * q[:, 3:5]).any()
        floor = pts[np.abs(pts[:, 2] - plan.floor_z) < 0.03, :2]
        t = _tangent(q[:, 3:6])[:, :2]
        dist = _segment_distances(floor, q[:, :2] - q[:, 6:7] / 2 * t, q[:, :2] + q[:, 6:7] / 2 * t)
        k = dist.argmin(1)
        side = ((floor - q[k, :2]) * q[k, 3:5]).sum(1)
        near = (dist.min(1) < 0.5) & (np.abs(side) > 0.03)
        positive += int((side[near] > 0).sum())
        total += int(near.sum())
        normals = scan.normals.astype(np.float64)
        for g in range(len(q)):
            rel = pts - q[g, :3]
            on = (np.abs(rel @ q[g, 3:6]) < 0.01) & (
                np.abs(rel @ _tangent(q[g, 3:6])) < q[g, 6] / 2 - 0.1
            )
            on &= np.abs(rel[:, 2]) < q[g, 7] / 2 - 0.1
            if on.sum() >= 30:
                agree.append(np.median(normals[on] @ q[g, 3:6]))
    assert positive / total > 0.95
    assert np.min(agree) > 0.8, "point normals on a wall disagree with its GT normal"


# ------------------------------------------------------------------ domains and shapes


def _axis_aligned_length_share(walls: np.ndarray) -> float:
    n = walls[:, 3:5].astype(np.float64)
    aligned = np.abs(n).max(1) > 1 - 1e-4
    return float(walls[aligned, 6].sum() / walls[:, 6].sum())


def test_domains_differ_in_documented_statistics():
    scannet = [s for s, _ in _scans("scannet")]
    arkit = [s for s, _ in _scans("arkit")]
    # Point count: ScanNet scans are cut to exactly 50k; ARKit varies within 30-80k.
    assert all(s.num_points == 50_000 for s in scannet)
    counts = np.array([s.num_points for s in arkit])
    assert counts.min() >= 30_000 and counts.max() <= 80_000 and counts.std() > 3_000
    # Yaw: neither is rotated (ARKitScenes' wall labels are axis-aligned boxes, so are the
    # scans they label): most wall length of every room is axis-aligned in both domains.
    for scans in (scannet, arkit):
        assert min(_axis_aligned_length_share(s.walls) for s in scans) >= 0.5

    # Coverage: ARKit walls are less completely scanned.
    def mean_support(scans):
        return np.mean(
            [
                _wall_support(s.points.astype(np.float64), q)
                for s in scans
                for q in s.walls.astype(np.float64)
            ]
        )

    assert mean_support(arkit) < mean_support(scannet) - 0.03

    # Noise: spread of wall points around their plane is larger in ARKit.
    def plane_spread(scans):
        out = []
        for s in scans:
            q = s.walls[np.argmax(s.walls[:, 6])].astype(np.float64)
            d = (s.points.astype(np.float64) - q[:3]) @ q[3:6]
            out.append(np.median(np.abs(d[np.abs(d) < 0.06])))
        return np.median(out)

    assert plane_spread(arkit) > plane_spread(scannet)
    table = describe_domains()
    assert "`scannet`" in table and "`arkit`" in table and "points per scan" in table


@pytest.mark.parametrize("domain", list(DOMAINS))
def test_shapes_present_across_seeds(domain):
    # Plans only (no points): the shape statistics need many rooms.
    plans = [generate_plan(DOMAINS[domain], scan_rng(11, i)) for i in range(60)]
    assert {p.shape for p in plans} == set(SHAPES)
    non_right = interior = 0
    for plan in plans:
        q = plan.wall_quads().astype(np.float64)
        cos = np.abs(q[:, None, 3:5] @ q[:, 3:5].T[None]).reshape(len(q), len(q))
        non_right += bool(((cos > 0.05) & (cos < 0.95)).any())
        # Two-sided interior wall: opposite normals, planes < 0.2 m apart, centres aligned.
        for i in range(len(q)):
            for j in range(len(q)):
                if q[i, 3:5] @ q[j, 3:5] < -0.999:
                    gap = abs((q[j, :2] - q[i, :2]) @ q[i, 3:5])
                    along = abs((q[j, :2] - q[i, :2]) @ _tangent(q[i, 3:6])[:2])
                    interior += gap < 0.2 and along < 0.1
    assert non_right >= 4
    assert interior >= 2 * 2  # two ordered pairs per partition, at least two partitions


# ------------------------------------------------------------------ renderer


def test_distance_to_quads_matches_dense_sampling():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(3, 2))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    quads = np.column_stack(
        [rng.uniform(-2, 2, (3, 3)), n, np.zeros(3), rng.uniform(0.5, 3, (3, 2))]
    )
    dense = []
    for q in quads:
        a, b = np.meshgrid(
            np.linspace(-q[6] / 2, q[6] / 2, 300), np.linspace(-q[7] / 2, q[7] / 2, 300)
        )
        dense.append(
            q[:3] + a.reshape(-1, 1) * _tangent(q[3:6]) + b.reshape(-1, 1) * np.array([0, 0, 1.0])
        )
    tree = cKDTree(np.concatenate(dense))
    pts = rng.uniform(-3, 3, (500, 3))
    ref, _ = tree.query(pts)
    np.testing.assert_allclose(distance_to_quads(pts, quads), ref, atol=0.012)


def test_render_synthetic_and_real(tmp_path):
    import matplotlib.image as mpimg

    scan, _ = _scans("scannet")[0]
    pred = np.column_stack([scan.walls[:3], np.full(3, 0.9)])
    out = render_scan(scan, tmp_path / "s.png", predicted=pred, title="t")
    image = mpimg.imread(out)
    assert image.ndim == 3 and image.shape[0] > 300 and image.std() > 0.01
    vert = DATA / "scannet_sample" / "scene0000_00_vert.npy"
    if not vert.exists():
        pytest.skip("real ScanNet sample not present")
    real, mask = load_scannet_sample(vert)
    assert 0.05 < mask.mean() < 0.5
    assert mpimg.imread(render_scan(real, tmp_path / "r.png", wall_point_mask=mask)).shape[0] > 300


def test_cli_handlers_synth_then_viz(tmp_path, capsys):
    import argparse
    import json

    import matplotlib.image as mpimg

    from omnipq.data.store import read_scan
    from omnipq.data.synth import run_synth
    from omnipq.viz import run_viz

    out = tmp_path / "data"
    run_synth(
        argparse.Namespace(domain="arkit", num_scans=1, seed=2, out=str(out), random_yaw=None)
    )
    path = out / "synth-arkit-2-00000.npz"
    scan = read_scan(str(path))
    pred = np.column_stack([scan.walls, np.full(len(scan.walls), 0.7)])
    (tmp_path / "p.json").write_text(json.dumps({scan.scan_id: pred.tolist()}))
    args = argparse.Namespace(
        input=str(path),
        out=str(tmp_path / "v.png"),
        predictions=str(tmp_path / "p.json"),
        checkpoint=None,
    )
    assert run_viz(args) == 0
    drawn = mpimg.imread(tmp_path / "v.png")
    assert drawn.shape[0] > 300
    # The predictions are drawn: without them the picture is another one.
    bare = argparse.Namespace(**{**vars(args), "predictions": None, "out": str(tmp_path / "b.png")})
    assert run_viz(bare) == 0
    plain = mpimg.imread(tmp_path / "b.png")
    assert plain.shape == drawn.shape and not np.array_equal(plain, drawn)
    capsys.readouterr()
    assert run_viz(argparse.Namespace(**{**vars(bare), "out": str(tmp_path / "c")})) == 0
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'c.png'}"  # the file written
    assert (tmp_path / "c.png").is_file()
    # The file `omnipq predict` writes renders too.
    from omnipq.evaluation.predictions import write_predictions

    write_predictions(str(tmp_path / "predicted.json"), {scan.scan_id: pred})
    args.predictions, args.out = str(tmp_path / "predicted.json"), str(tmp_path / "w.png")
    assert run_viz(args) == 0
    assert mpimg.imread(tmp_path / "w.png").shape[0] > 300


def test_predictions_are_read_for_their_scan_in_every_format(tmp_path):
    import json

    from omnipq.evaluation.predictions import write_predictions
    from omnipq.viz import _read_predictions

    rows = np.arange(18, dtype=np.float64).reshape(2, 9)
    other = rows + 100
    formats = {
        "list": rows.tolist(),
        "quads": {"quads": rows.tolist()},
        "by_scan": {"room_b": other.tolist(), "room_a": rows.tolist()},
        "by_scan_quads": {"room_a": {"quads": rows.tolist()}},
    }
    for name, data in formats.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(data))
        np.testing.assert_array_equal(
            _read_predictions(str(tmp_path / f"{name}.json"), "room_a"), rows
        )
    write_predictions(str(tmp_path / "predict.json"), {"room_b": other, "room_a": rows})
    np.testing.assert_array_equal(_read_predictions(str(tmp_path / "predict.json"), "room_a"), rows)
    # A file keyed by scan without this one is refused by name, in both keyed formats.
    for name in ("by_scan", "predict"):
        with pytest.raises(SystemExit, match=f"{name}.json: no predictions for scan 'room_c'"):
            _read_predictions(str(tmp_path / f"{name}.json"), "room_c")
