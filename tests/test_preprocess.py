"""Seeded FPS against a brute-force float64 reference; sampling keeps rows together."""

from __future__ import annotations

import numpy as np
import pytest

from omnipq.data.preprocess import (
    ensure_normals,
    farthest_point_indices,
    fps_start_index,
    prepare_views,
    sample_scan,
    select_points,
    transform_scan,
)
from omnipq.data.scan import Scan, validate_scan
from omnipq.geometry.transforms import SceneTransform


def brute_force_fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """(N, 3), k, start -> (k,) greedy FPS order, float64, first argmax on ties."""
    points = points.astype(np.float64)
    chosen = [start]
    dist = np.sum((points - points[start]) ** 2, axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.sum((points - points[nxt]) ** 2, axis=1))
    return np.array(chosen)


def covering_radius(points: np.ndarray, chosen: np.ndarray) -> float:
    """max over points of the distance to the nearest chosen point."""
    d = np.linalg.norm(points[:, None, :].astype(np.float64) - points[chosen][None], axis=-1)
    return float(d.min(axis=1).max())


@pytest.mark.parametrize("seed", range(4))
def test_fps_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-3, 3, size=(1500, 3)).astype(np.float32)
    k = 200
    got = farthest_point_indices(points, k, seed)
    assert got.dtype == np.int64 and got.shape == (k,)
    assert len(np.unique(got)) == k
    start = fps_start_index(len(points), seed)
    expected = brute_force_fps(points, k, start)
    # open3d returns the selection in index order; the set must be identical.
    np.testing.assert_array_equal(np.sort(got), np.sort(expected))
    assert start in got
    assert covering_radius(points, got) == pytest.approx(
        covering_radius(points, expected), abs=1e-9
    )


def test_fps_with_ties_has_the_same_coverage():
    # A regular grid: many equidistant candidates, so tie-breaking may differ.
    g = np.arange(8, dtype=np.float32)
    points = np.stack(np.meshgrid(g, g, g[:3], indexing="ij"), axis=-1).reshape(-1, 3)
    got = farthest_point_indices(points, 40, seed=0, start_index=0)
    expected = brute_force_fps(points, 40, 0)
    assert covering_radius(points, got) == pytest.approx(
        covering_radius(points, expected), abs=1e-9
    )


def test_fps_seed_changes_start_and_is_reproducible():
    points = np.random.default_rng(0).normal(size=(800, 3)).astype(np.float32)
    a = farthest_point_indices(points, 100, seed=1)
    np.testing.assert_array_equal(a, farthest_point_indices(points, 100, seed=1))
    others = [farthest_point_indices(points, 100, seed=s) for s in range(2, 6)]
    assert any(not np.array_equal(a, b) for b in others)


def test_fps_pads_by_repetition_when_too_few_points():
    points = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    got = farthest_point_indices(points, 120, seed=3)
    assert got.shape == (120,)
    assert set(got[:50]) == set(range(50)) and got.max() < 50
    assert len(farthest_point_indices(points, 50, seed=3)) == 50


def test_fps_of_duplicated_points_still_gives_k_distinct_points():
    # 800 positions written three times over (an exporter that repeats its vertices), and a
    # scan of one position: open3d stops at the distinct positions, the view must not.
    unique = np.random.default_rng(0).uniform(0, 5, size=(800, 3)).astype(np.float32)
    tiled = np.tile(unique, (3, 1))
    got = farthest_point_indices(tiled, 1024, seed=2)
    assert got.shape == (1024,) and len(np.unique(got)) == 1024 and np.all(np.diff(got) > 0)
    assert len(np.unique(tiled[got], axis=0)) == 800  # every distinct position is kept
    np.testing.assert_array_equal(got, farthest_point_indices(tiled, 1024, seed=2))
    assert farthest_point_indices(tiled, 500, seed=2).shape == (500,)  # below: plain FPS
    one = np.zeros((5000, 3), np.float32)
    assert len(np.unique(farthest_point_indices(one, 256, seed=1))) == 256


def _scan(n: int = 3000, seed: int = 0) -> Scan:
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 4, size=(n, 3)).astype(np.float32)
    # Colours and normals encode the row so that misaligned sampling shows.
    colors = (np.arange(n)[:, None] % 256 * np.ones(3)).astype(np.uint8)
    normals = np.zeros((n, 3), np.float32)
    angle = points[:, 0] * 3.0
    normals[:, 0], normals[:, 1] = np.cos(angle), np.sin(angle)
    walls = np.array([[2, 0, 1.3, 0, 1, 0, 4, 2.6]], np.float32)
    return validate_scan(Scan("room", points, colors=colors, normals=normals, walls=walls))


def test_sample_scan_keeps_rows_together():
    scan = _scan()
    sampled = sample_scan(scan, 500, seed=4)
    assert sampled.num_points == 500
    index = farthest_point_indices(scan.points, 500, seed=4)
    np.testing.assert_array_equal(sampled.points, scan.points[index])
    np.testing.assert_array_equal(sampled.colors, scan.colors[index])
    np.testing.assert_array_equal(sampled.normals, scan.normals[index])
    np.testing.assert_array_equal(sampled.walls, scan.walls)
    validate_scan(sampled)


def test_prepare_views_are_two_different_fps_subsets():
    scan = _scan()
    student, teacher = prepare_views(scan, 400, seed=0)
    assert student.num_points == teacher.num_points == 400
    s_rows = {tuple(p) for p in student.points}
    t_rows = {tuple(p) for p in teacher.points}
    all_rows = {tuple(p) for p in scan.points}
    assert s_rows <= all_rows and t_rows <= all_rows
    assert s_rows != t_rows
    np.testing.assert_array_equal(student.walls, teacher.walls)
    # Both are proper FPS subsets: their coverage is far better than a random subset's.
    rand = np.random.default_rng(0).choice(scan.num_points, 400, replace=False)
    idx = lambda v: np.array([np.flatnonzero((scan.points == p).all(1))[0] for p in v.points])  # noqa: E731
    for view in (student, teacher):
        assert covering_radius(scan.points, idx(view)) < 0.8 * covering_radius(scan.points, rand)
    a, b = prepare_views(scan, 400, seed=0)
    np.testing.assert_array_equal(a.points, student.points)
    np.testing.assert_array_equal(b.points, teacher.points)


def test_prepare_views_student_is_the_teacherless_sample():
    """The student view is sample_scan's with the same seed, and the teacher view starts
    elsewhere, for every seed (a 2-point scan included, where only one other start exists)."""
    scan = _scan()
    for seed in range(20):
        student, teacher = prepare_views(scan, 300, seed)
        np.testing.assert_array_equal(student.points, sample_scan(scan, 300, seed).points)
        assert not np.array_equal(student.points, teacher.points)
    pair = select_points(scan, np.array([0, 1]))
    for seed in range(10):
        student, teacher = prepare_views(pair, 1, seed)
        assert {tuple(student.points[0]), tuple(teacher.points[0])} == {
            tuple(p) for p in pair.points
        }


def test_ensure_normals_adds_unit_normals_once():
    scan = _scan().with_(normals=None)
    with_normals = ensure_normals(scan)
    np.testing.assert_allclose(np.linalg.norm(with_normals.normals, axis=1), 1.0, atol=1e-5)
    validate_scan(with_normals)
    assert ensure_normals(with_normals) is with_normals


def test_transform_scan_moves_every_field():
    scan = _scan()
    t = SceneTransform(True, False, 0.3, 1.1)
    moved = validate_scan(transform_scan(scan, t))
    np.testing.assert_allclose(moved.points, t.apply_points(scan.points), atol=1e-6)
    np.testing.assert_allclose(moved.normals, t.apply_normals(scan.normals), atol=1e-6)
    np.testing.assert_allclose(moved.walls, t.apply_quads(scan.walls), atol=1e-6)
    np.testing.assert_array_equal(moved.colors, scan.colors)
