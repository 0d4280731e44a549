"""Presampling and cached FPS views: deterministic, shared across runs, distinct per role."""

import numpy as np

from omnipq.data.preprocess import farthest_point_indices
from omnipq.data.scan import Scan
from omnipq.training.data import StepInputStream, ViewCache, presample, presample_indices


def _scan(scan_id: str, n: int = 3000, labelled: bool = True) -> Scan:
    rng = np.random.default_rng(abs(hash(scan_id)) % 2**32)
    walls = np.array([[0, 0, 1, 1, 0, 0, 2, 2]], np.float32) if labelled else None
    return Scan(scan_id, rng.uniform(-2, 2, size=(n, 3)).astype(np.float32), walls=walls)


def test_presample_is_a_seeded_subset_keyed_by_scan_id():
    scan = _scan("a")
    first, second = presample(scan, 1000), presample(scan, 1000)
    np.testing.assert_array_equal(first.points, second.points)
    assert first.num_points == 1000
    # every kept point is one of the original points
    original = {tuple(p) for p in scan.points}
    assert all(tuple(p) in original for p in first.points)
    assert presample(scan, 0) is scan and presample(scan, 10**6) is scan
    # the subset's indices carry per-point labels along (benchmarks/normal_quality.py)
    keep = presample_indices("a", scan.num_points, 1000)
    assert np.all(np.diff(keep) > 0) and len(keep) == 1000
    np.testing.assert_array_equal(scan.points[keep], first.points)
    np.testing.assert_array_equal(presample_indices("a", 5, 0), np.arange(5))


def test_disk_cache_is_reused_and_equals_fresh_fps(tmp_path):
    scan = _scan("b")
    cache = ViewCache(3, 256, 0, str(tmp_path))
    indices = cache.indices(scan, 1)
    files = list(tmp_path.rglob("*.npy"))
    assert len(files) == 1
    # a second cache (another run) reads the file instead of recomputing: it returns what
    # the file holds, even where FPS would have picked other points
    stored = np.arange(256, dtype=indices.dtype)
    assert not np.array_equal(np.sort(indices), stored)
    np.save(files[0], stored)
    again = ViewCache(3, 256, 0, str(tmp_path)).indices(scan, 1)
    np.testing.assert_array_equal(again, stored)
    # the cached sample is a genuine FPS sample: same set as FPS from its seed
    seed = int(np.random.SeedSequence([__import__("zlib").crc32(b"b"), 1]).generate_state(1)[0])
    np.testing.assert_array_equal(
        np.sort(indices), np.sort(farthest_point_indices(scan.points, 256, seed))
    )


def _teacher_stream(labelled, unlabelled, folder) -> StepInputStream:
    return StepInputStream(
        labelled,
        unlabelled,
        num_points=256,
        batch_size=2,
        num_unlabelled=2,
        with_teacher_view=True,
        seed=0,
        prefetch=False,
        view_cache=ViewCache(4, 256, 0, str(folder)),
    )


def test_student_and_teacher_views_differ_with_cache(tmp_path):
    labelled = [_scan(f"l{i}") for i in range(3)]
    unlabelled = [_scan(f"u{i}", labelled=False) for i in range(3)]
    stream = _teacher_stream(labelled, unlabelled, tmp_path)
    inputs = stream.batch_at(0)
    assert inputs.student_view.scan_ids == inputs.teacher_view.scan_ids
    for b in range(inputs.student_view.size):
        assert not np.array_equal(
            inputs.student_view.points[b].numpy(), inputs.teacher_view.points[b].numpy()
        )
    # a pure function of the step: a fresh stream with an empty cache, asked for its steps in
    # another order, gives step 3 the same inputs
    fresh = _teacher_stream(labelled, unlabelled, tmp_path / "fresh")
    for step in (5, 1, 0):
        fresh.batch_at(step)
    again = fresh.batch_at(3)
    first = stream.batch_at(3)
    assert again.student_view.scan_ids == first.student_view.scan_ids
    np.testing.assert_array_equal(first.student_view.points, again.student_view.points)
    np.testing.assert_array_equal(first.teacher_view.points, again.teacher_view.points)


def test_labelled_student_samples_do_not_depend_on_the_teacher_view(tmp_path):
    """One seed, with and without a teacher view: the labelled scans' student inputs are the
    same samples, so a baseline and a teacher method on that seed are sample-paired. Checked
    without a cache (each visit draws fresh FPS views) and with one."""
    labelled = [_scan(f"l{i}") for i in range(3)]
    unlabelled = [_scan(f"u{i}", labelled=False) for i in range(3)]
    for cache in (None, ViewCache(4, 256, 0, str(tmp_path))):
        streams = [
            StepInputStream(
                labelled,
                unlabelled if teacher else [],
                num_points=256,
                batch_size=2,
                num_unlabelled=2 if teacher else 0,
                with_teacher_view=teacher,
                seed=5,
                prefetch=False,
                view_cache=cache,
            )
            for teacher in (False, True)
        ]
        for step in (0, 1, 4):  # step 4 draws from the third and fourth passes over the set
            alone, with_teacher = (s.batch_at(step) for s in streams)
            assert alone.teacher_view is None and with_teacher.teacher_view.size == 4
            assert with_teacher.student_view.scan_ids[:2] == alone.student_view.scan_ids
            np.testing.assert_array_equal(
                with_teacher.student_view.points[:2].numpy(), alone.student_view.points.numpy()
            )
