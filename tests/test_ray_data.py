"""Ray Data pipeline: a pool bigger than the object store streams through, bad files are
counted and skipped, labelled = first int(N p) sorted ids, every good scan once per pass."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from omnipq.config import DataConfig, RayConfig  # noqa: E402
from omnipq.data.scan import Scan  # noqa: E402
from omnipq.data.store import write_scan  # noqa: E402
from omnipq.distributed.data import (  # noqa: E402
    data_start,
    epoch_order,
    labelled_split,
    passes_for_run,
    prepare_block,
    resolve_pools,
    scan_dataset,
)
from omnipq.distributed.ledger import RunLedger  # noqa: E402

pytestmark = [pytest.mark.ray, pytest.mark.slow]

OBJECT_STORE_MB = 80
NUM_POINTS_PER_SCAN = 250_000  # (N, 3) points + normals + colours: 6.75 MB per file
NUM_GOOD, NUM_BAD = 26, 3  # 175 MB of scans, > 2x the object store


def test_labelled_split_is_first_int_n_p_of_sorted_ids():
    paths = [f"/d/scene{i:04d}_00.npz" for i in (5, 3, 9, 1, 7, 2, 8)]
    labelled, rest = labelled_split(paths, 0.3)
    ids = sorted(paths)
    assert labelled == ids[: int(7 * 0.3)] and rest == ids[int(7 * 0.3) :]


def test_pools_of_a_fully_labelled_split_give_the_teacher_all_of_train(tmp_path):
    for i in (2, 0, 1):
        (tmp_path / f"scene{i:04d}_00.npz").write_bytes(b"")  # only the names are read
    names = [f"scene{i:04d}_00.npz" for i in range(3)]
    semi = resolve_pools(DataConfig(train=str(tmp_path), labelled_fraction=0.5), "qmt")
    assert [Path(p).name for p in semi.unlabelled] == names[1:]  # the rest, disjoint
    full = resolve_pools(DataConfig(train=str(tmp_path), labelled_fraction=1.0), "qmt_gmf")
    assert full.unlabelled == full.labelled and [Path(p).name for p in full.labelled] == names
    assert resolve_pools(DataConfig(train=str(tmp_path)), "supervised").unlabelled == []


def test_epoch_order_is_a_sequence_of_distinct_seeded_permutations():
    paths = [f"/d/s{i}.npz" for i in range(20)]
    order = epoch_order(paths, 3, seed=7)
    epochs = [order[i * 20 : (i + 1) * 20] for i in range(3)]
    assert len(order) == 60 and all(sorted(e) == sorted(paths) for e in epochs)
    assert epochs[0] != epochs[1] != epochs[2]
    assert order == epoch_order(paths, 3, seed=7) and order != epoch_order(paths, 3, seed=8)


def test_passes_for_run_covers_the_run():
    # 100 steps x 8 scans (2 ranks x batch 4) over 30 files: 27 epochs, plus one spare.
    assert passes_for_run(30, 8, 100) == 28
    assert passes_for_run(30, 8, 100, cap=10) == 10
    assert passes_for_run(0, 8, 100) == 1 and passes_for_run(1000, 4, 1) == 2


def test_data_start_is_the_scans_the_group_consumed():
    # 2 ranks x batch 4 = 8 scans a step over a 30-file pool held for 28 epochs.
    assert data_start(0, 8, 30, 28) == 0
    assert data_start(6, 8, 30, 28) == 48
    assert data_start(200, 8, 30, 28) == 1600 % 840  # past the capped passes: wraps
    assert data_start(5, 8, 0, 1) == 0


def test_prepare_block_keeps_the_good_rows_of_a_block_in_order(tmp_path):
    from omnipq.data.store import encode_scan

    rng = np.random.default_rng(1)
    scans = [
        Scan(scan_id=f"s{i}", points=rng.normal(size=(500, 3)).astype(np.float32)) for i in range(3)
    ]
    data = [encode_scan(scans[0]), b"not an npz", encode_scan(scans[1]), encode_scan(scans[2])]
    paths = [str(tmp_path / f"{name}.npz") for name in ("s0", "bad", "s1", "s2")]
    block = {"bytes": np.array(data, dtype=object), "path": np.array(paths)}
    kwargs = dict(num_points=64, base_seed=0, drop_walls=True, need_normals=False)
    columns = prepare_block(block, **kwargs)
    assert list(columns["scan_id"]) == ["s0", "s1", "s2"] and columns["ok"].all()
    assert list(columns["path"]) == [paths[0], paths[2], paths[3]]
    assert columns["student_points"].shape == (3, 64, 3) and columns["walls"].shape[0] == 3
    for i, scan in enumerate(scans):  # every view point is one of the scan's own points
        view = columns["student_points"][i].astype(np.float64)
        nearest = np.min(np.linalg.norm(view[:, None] - scan.points[None], axis=-1), axis=1)
        assert nearest.max() < 1e-6
    bad = prepare_block(
        {"bytes": np.array([b"x"], dtype=object), "path": np.array(["b"])}, **kwargs
    )
    assert set(bad) == set(columns)
    assert all(bad[k].shape == (0, *columns[k].shape[1:]) for k in columns)


def test_a_file_failing_in_preprocessing_costs_only_its_row(tmp_path, monkeypatch):
    # Fault injection: open3d raising on one scan (a RuntimeError, not a ScanError).
    import omnipq.data.preprocess as preprocess
    from omnipq.data.store import encode_scan

    real = preprocess.ensure_normals

    def flaky(scan):
        if scan.scan_id == "b":  # ids come from the file names
            raise RuntimeError("[Open3D] KDTree build failed")
        return real(scan)

    monkeypatch.setattr(preprocess, "ensure_normals", flaky)
    rng = np.random.default_rng(2)
    data = [
        encode_scan(Scan(f"s{i}", rng.normal(size=(300, 3)).astype(np.float32))) for i in range(3)
    ]
    block = {"bytes": np.array(data, dtype=object), "path": np.array(["a", "b", "c"])}
    columns = prepare_block(block, num_points=64, base_seed=0, drop_walls=True, need_normals=True)
    assert list(columns["scan_id"]) == ["a", "c"]


@pytest.fixture(scope="module")
def big_pool(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("pool")
    rng = np.random.default_rng(0)
    for i in range(NUM_GOOD):
        points = rng.uniform(-3, 3, (NUM_POINTS_PER_SCAN, 3)).astype(np.float32)
        normals = rng.normal(size=(NUM_POINTS_PER_SCAN, 3)).astype(np.float32)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        colors = rng.integers(0, 255, (NUM_POINTS_PER_SCAN, 3), dtype=np.uint8)
        walls = np.array([[1, 0, 1, 1, 0, 0, 4, 2.5]], np.float32)
        write_scan(Scan(f"scan{i:03d}", points, colors, normals, walls), str(folder))
    (folder / "bad_empty.npz").write_bytes(b"")
    (folder / "bad_truncated.npz").write_bytes((folder / "scan000.npz").read_bytes()[:5000])
    (folder / "bad_npy.npz").write_bytes(b"\x93NUMPY not a zip")
    return folder


def test_pool_bigger_than_object_store_streams(big_pool):
    pool_mb = sum(p.stat().st_size for p in big_pool.iterdir()) / 2**20
    assert pool_mb > 2 * OBJECT_STORE_MB
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    ray.init(
        address="local",
        num_cpus=2,
        object_store_memory=OBJECT_STORE_MB * 2**20,
        include_dashboard=False,
        log_to_driver=False,
    )
    try:
        ledger = RunLedger.remote()
        pools = resolve_pools(DataConfig(train=str(big_pool), labelled_fraction=1.0), "supervised")
        assert len(pools.labelled) == NUM_GOOD + NUM_BAD and pools.filesystem is None
        ds = scan_dataset(
            pools.labelled,
            None,
            num_points=128,
            base_seed=0,
            drop_walls=False,
            need_normals=False,
            ray_config=RayConfig(cpus_per_data_task=0.5),
            ledger=ledger,
        )
        for _ in range(2):  # two passes: each good scan exactly once per pass
            seen = []
            for batch in ds.iter_batches(batch_size=4, batch_format="numpy"):
                assert batch["student_points"].shape[1:] == (128, 3)
                assert batch["ok"].all()
                seen += list(batch["scan_id"])
                # Both views are subsets of the scan's points, drawn with different seeds.
                assert not np.array_equal(batch["student_points"], batch["teacher_points"])
            assert sorted(seen) == [f"scan{i:03d}" for i in range(NUM_GOOD)]

        # Several epochs in one streamed pass: every good scan once per epoch, bad files
        # recorded once however often they are met, a bad file costing only its own row.
        def two_epochs_ids(start: int) -> list[str]:
            ds = scan_dataset(
                pools.labelled[:8],
                None,
                num_points=128,
                base_seed=0,
                drop_walls=False,
                need_normals=False,
                # Uneven blocks (3 + 3 + 2 files per epoch, bad files among them).
                ray_config=RayConfig(cpus_per_data_task=0.5, scans_per_block=3),
                ledger=ledger,
                num_passes=2,
                start=start,
            )
            return [str(s) for b in ds.iter_batches(batch_size=4) for s in b["scan_id"]]

        good = [Path(p).stem for p in pools.labelled[:8] if "bad" not in p]
        assert sorted(two_epochs_ids(0)) == sorted(good * 2)
        # A resumed run's dataset: the same seeded order without the files already read.
        rest = [Path(p).stem for p in epoch_order(pools.labelled[:8], 2, 0)[5:] if "bad" not in p]
        assert sorted(two_epochs_ids(5)) == sorted(rest) and len(rest) < len(good * 2)
        summary = ray.get(ledger.summary.remote())
        assert sorted(Path(p).name for p, _ in summary.bad_files) == [
            "bad_empty.npz",
            "bad_npy.npz",
            "bad_truncated.npz",
        ]
    finally:
        ray.shutdown()
