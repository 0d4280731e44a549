"""Ray Data pipeline: a pool bigger than the object store streams through, bad files are
counted and skipped, labelled = first int(N p) sorted ids, every good scan once per pass."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from omnipq.config import DataConfig, RayConfig  # noqa: E402
from omnipq.data.scan import Scan  # noqa: E402
from omnipq.data.store import write_scan  # noqa: E402
from omnipq.distributed.data import (  # noqa: E402
    MAX_ORDER_VISITS,
    CyclingShard,
    DataLead,
    RankSlots,
    Visit,
    data_start,
    epoch_order,
    labelled_split,
    lead_skip,
    passes_for_run,
    prepare_block,
    prepare_row,
    rank_visits,
    rank_visits_through,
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
    epochs = [[v.path for v in order[i * 20 : (i + 1) * 20]] for i in range(3)]
    assert len(order) == 60 and all(sorted(e) == sorted(paths) for e in epochs)
    assert [v.epoch for v in order] == [i // 20 for i in range(60)]
    assert epochs[0] != epochs[1] != epochs[2]
    assert order == epoch_order(paths, 3, seed=7) and order != epoch_order(paths, 3, seed=8)


def test_a_visits_views_depend_on_the_seed_scan_and_epoch_only(tmp_path):
    rng = np.random.default_rng(3)
    scan = Scan("room", rng.normal(size=(2000, 3)).astype(np.float32))
    path = write_scan(scan, str(tmp_path))
    kwargs = dict(num_points=256, drop_walls=True, need_normals=False)

    def views(epoch: int, seed: int = 0) -> np.ndarray:
        row = prepare_row(path, epoch, base_seed=seed, **kwargs)
        assert row["ok"] and row["epoch"] == epoch
        return np.stack([row["student_points"], row["teacher_points"]])

    first = views(1)
    assert np.array_equal(first, views(1))  # again, later, elsewhere: the same subsets
    assert not np.array_equal(first, views(2)) and not np.array_equal(first, views(1, seed=1))
    # The two views of a visit are two different subsets of the scan's points.
    assert not np.array_equal(first[0], first[1])


def test_passes_for_run_covers_the_run():
    # 100 steps x 8 scans (2 ranks x batch 4) over 30 files: 27 epochs, plus one spare.
    assert passes_for_run(30, 8, 100, bad_allowance=0) == 28
    # Sized for a third of 33 files bad: 800 visits of 22 good ones an epoch, 37 epochs + 1.
    assert passes_for_run(33, 8, 100) == 38
    assert passes_for_run(30, 8, 100, cap=10) == 10
    # A few labelled scans for a long run fit whole (1000 epochs, 1501 with the allowance:
    # 24016 visits); a large pool's order stops at 64 epochs.
    assert passes_for_run(16, 8, 2000) == 1501
    assert passes_for_run(10_000, 64, 100_000) == 64
    assert passes_for_run(16, 8, 100_000) == MAX_ORDER_VISITS // 16
    assert passes_for_run(0, 8, 100) == 1 and passes_for_run(1000, 4, 1) == 2
    with pytest.raises(ValueError, match="bad_allowance"):
        passes_for_run(30, 8, 100, bad_allowance=1)


@pytest.mark.parametrize(
    ("pool_size", "world", "per_rank", "num_steps"),
    [(40, 2, 2, 200), (37, 3, 2, 150), (101, 4, 1, 500), (16, 1, 4, 60)],
)
def test_the_order_feeds_every_rank_a_whole_run_past_its_bad_files(
    pool_size, world, per_rank, num_steps
):
    """With a quarter of the pool bad, each rank's slots of the order hold at least the run's
    good visits, so no rank starts its pass over (where a restore would leave the run's
    path); counted by brute force over the visits, for several bad sets."""
    paths = [f"scan{i:03d}.npz" for i in range(pool_size)]
    per_step = world * per_rank
    needed = num_steps * per_rank

    def shortest(passes: int, bad: set[str]) -> int:
        """The fewest good visits any rank's slots hold in ``passes`` epochs."""
        order = epoch_order(paths, passes, seed=3)
        return min(
            sum(v.path not in bad for v in rank_visits(order, RankSlots(rank, world, per_rank)))
            for rank in range(world)
        )

    rng = np.random.default_rng(0)
    for _ in range(20):
        num_bad = pool_size // 4
        bad = {paths[i] for i in rng.choice(pool_size, num_bad, replace=False)}
        assert shortest(passes_for_run(pool_size, per_step, num_steps), bad) >= needed
        # The one spare epoch alone does not hold them: the allowance is what keeps them.
        assert (
            shortest(passes_for_run(pool_size, per_step, num_steps, bad_allowance=0), bad) < needed
        )


def test_data_start_is_the_scans_the_group_consumed():
    # 2 ranks x batch 4 = 8 scans a step over a 30-file pool held for 28 epochs.
    assert data_start(0, 8, 30, 28) == 0
    assert data_start(6, 8, 30, 28) == 48
    assert data_start(200, 8, 30, 28) == 1600 % 840  # past the capped passes: wraps
    assert data_start(5, 8, 0, 1) == 0


def test_rank_visits_are_each_ranks_slots_of_every_step():
    # 2 ranks x 3 scans a step over 20 visits: 3 whole steps (18 visits), 2 left over.
    order = [Visit(f"s{i}", i // 10) for i in range(20)]
    shares = [rank_visits(order, RankSlots(r, 2, 3)) for r in range(2)]
    assert [len(s) for s in shares] == [9, 9]  # equal: the partial step is dropped
    # Step s is rank 0's s-th batch then rank 1's: the group reads the order as it stands.
    steps = [shares[r][3 * s : 3 * s + 3] for s in range(3) for r in range(2)]
    assert [v for batch in steps for v in batch] == order[:18]
    assert rank_visits(order, RankSlots(0, 1, 4)) == order  # one rank: all of it, whole steps
    with pytest.raises(ValueError, match="rank slots"):
        rank_visits(order, RankSlots(2, 2, 3))


def test_rank_visits_through_counts_the_ranks_slots_up_to_a_visit():
    # Against a count of the rank's own share of an order of indices, for every index.
    for world, per_rank in ((1, 4), (2, 3), (3, 2)):
        order = list(range(60))
        for rank in range(world):
            slots = RankSlots(rank, world, per_rank)
            mine = rank_visits(order, slots)
            for index in range(-1, 60):
                count = sum(1 for i in mine if i <= index)
                assert rank_visits_through(index, slots) == count, (slots, index)


def test_prepare_block_keeps_the_good_rows_of_a_block_in_order(tmp_path):
    rng = np.random.default_rng(1)
    scans = [
        Scan(scan_id=f"s{i}", points=rng.normal(size=(500, 3)).astype(np.float32)) for i in range(3)
    ]
    paths = [write_scan(scan, str(tmp_path)) for scan in scans]
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    paths.insert(1, str(tmp_path / "bad.npz"))
    paths.append(str(tmp_path / "gone.npz"))  # listed, then deleted before the read
    block = {"path": np.array(paths), "epoch": np.array([0, 0, 3, 1, 0]), "visit": np.arange(5)}
    kwargs = dict(num_points=64, base_seed=0, drop_walls=True, need_normals=False)
    columns = prepare_block(block, **kwargs)
    assert list(columns["scan_id"]) == ["s0", "s1", "s2"] and columns["ok"].all()
    assert list(columns["path"]) == [paths[0], paths[2], paths[3]]
    assert list(columns["epoch"]) == [0, 3, 1] and list(columns["visit"]) == [0, 2, 3]
    assert columns["student_points"].shape == (3, 64, 3) and columns["walls"].shape[0] == 3
    for i, scan in enumerate(scans):  # every view point is one of the scan's own points
        view = columns["student_points"][i].astype(np.float64)
        nearest = np.min(np.linalg.norm(view[:, None] - scan.points[None], axis=-1), axis=1)
        assert nearest.max() < 1e-6
    only_bad = {"path": np.array(paths[1:2]), "epoch": np.array([0]), "visit": np.array([1])}
    bad = prepare_block(only_bad, **kwargs)
    assert set(bad) == set(columns)
    assert all(bad[k].shape == (0, *columns[k].shape[1:]) for k in columns)


def test_a_file_failing_in_preprocessing_costs_only_its_row(tmp_path, monkeypatch):
    # Fault injection: open3d raising on one scan (a RuntimeError, not a ScanError).
    import omnipq.data.preprocess as preprocess

    real = preprocess.ensure_normals

    def flaky(scan):
        if scan.scan_id == "b":
            raise RuntimeError("[Open3D] KDTree build failed")
        return real(scan)

    monkeypatch.setattr(preprocess, "ensure_normals", flaky)
    rng = np.random.default_rng(2)
    paths = [
        write_scan(Scan(name, rng.normal(size=(300, 3)).astype(np.float32)), str(tmp_path))
        for name in "abc"
    ]
    block = {"path": np.array(paths), "epoch": np.zeros(3, np.int64), "visit": np.arange(3)}
    columns = prepare_block(block, num_points=64, base_seed=0, drop_walls=True, need_normals=True)
    assert list(columns["scan_id"]) == ["a", "c"]


def test_a_process_that_cannot_import_open3d_fails_instead_of_skipping_good_files(tmp_path):
    # A real poisoned process: open3d's native module initialises once per process, so an
    # import after its modules left sys.modules fails, as every import does after a worker
    # was interrupted in the middle of the first one (a Ray worker torn down mid-import).
    path = write_scan(Scan("good", np.random.default_rng(3).normal(size=(300, 3))), str(tmp_path))
    code = (
        "import sys\n"
        "import open3d\n"
        "for name in [m for m in sys.modules if m.split('.')[0] == 'open3d']:\n"
        "    del sys.modules[name]\n"
        "from omnipq.distributed.data import prepare_row\n"
        "try:\n"
        f"    row = prepare_row({path!r}, 0, 64, 0, drop_walls=True, need_normals=True)\n"
        "    print('ROW', row['ok'], row['error'])\n"
        "except ImportError as error:\n"
        "    print('RAISED', error)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # The good file is not returned as a skipped row (nor counted as bad): the task fails,
    # naming open3d, the native module's own error and the way out.
    last = out.stdout.strip().splitlines()[-1]
    assert last.startswith("RAISED open3d is installed but this process cannot import it"), last
    assert "already registered" in last and "new process" in last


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


def _ids_and_views(ds) -> dict[tuple[str, int], np.ndarray]:
    """(scan id, epoch) -> (2, K, 3) student and teacher views, of every row of one pass."""
    views = {}
    for batch in ds.iter_batches(batch_size=4, batch_format="numpy"):
        assert batch["ok"].all()
        for i, key in enumerate(zip(batch["scan_id"], batch["epoch"], strict=True)):
            key = (str(key[0]), int(key[1]))
            assert key not in views  # every good scan once per epoch
            views[key] = np.stack([batch["student_points"][i], batch["teacher_points"][i]])
    return views


def test_pool_bigger_than_object_store_streams(big_pool, tmp_path):
    pool_mb = sum(p.stat().st_size for p in big_pool.iterdir()) / 2**20
    assert pool_mb > 2 * OBJECT_STORE_MB
    spill = tmp_path / "spill"
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    ray.init(
        address="local",
        num_cpus=2,
        object_store_memory=OBJECT_STORE_MB * 2**20,
        include_dashboard=False,
        log_to_driver=False,
        # Spilled objects land here: a pipeline that held the pool would spill.
        _system_config={
            "object_spilling_config": json.dumps(
                {"type": "filesystem", "params": {"directory_path": str(spill)}}
            )
        },
    )
    try:
        ledger = RunLedger.remote()
        pools = resolve_pools(DataConfig(train=str(big_pool), labelled_fraction=1.0), "supervised")
        assert len(pools.labelled) == NUM_GOOD + NUM_BAD and pools.filesystem is None

        def dataset(paths, num_points: int, **kwargs):
            return scan_dataset(
                paths,
                None,
                num_points=num_points,
                base_seed=0,
                drop_walls=False,
                need_normals=False,
                ledger=ledger,
                **kwargs,
            )

        # The prepared rows themselves outgrow the store: the views keep every point
        # (K = N: 4 arrays of (N, 3) float32, 12 MB a row, 312 MB a pass through an 80 MB
        # store), and nothing spills, so no more than a few blocks were ever held.
        whole = dataset(
            pools.labelled,
            NUM_POINTS_PER_SCAN,
            ray_config=RayConfig(cpus_per_data_task=0.5, scans_per_block=1),
        )
        rows, row_mb = 0, 0.0
        for batch in whole.iter_batches(batch_size=1, batch_format="numpy"):
            rows += 1
            row_mb = sum(v.nbytes for v in batch.values()) / 2**20
        assert rows == NUM_GOOD and rows * row_mb > 3 * OBJECT_STORE_MB
        assert not spill.exists() or not any(spill.rglob("*"))

        sampled = dataset(pools.labelled, 128, ray_config=RayConfig(cpus_per_data_task=0.5))
        first = _ids_and_views(sampled)
        assert sorted(first) == [(f"scan{i:03d}", 0) for i in range(NUM_GOOD)]
        for views in first.values():  # two views drawn with different seeds
            assert views.shape == (2, 128, 3) and not np.array_equal(views[0], views[1])
        # A second pass repeats the same visits: the same views, whichever task drew them.
        second = _ids_and_views(sampled)
        assert all(np.array_equal(first[key], second[key]) for key in first)

        # Several epochs in one streamed pass (uneven blocks of 3 + 3 + 2 files, bad files
        # among them): every good scan once per epoch, each epoch with other views.
        def two_epochs(start: int, max_tasks: int = 0) -> dict[tuple[str, int], np.ndarray]:
            block3 = RayConfig(cpus_per_data_task=0.5, scans_per_block=3, max_data_tasks=max_tasks)
            return _ids_and_views(
                dataset(pools.labelled[:8], 128, ray_config=block3, num_passes=2, start=start)
            )

        good = [Path(p).stem for p in pools.labelled[:8] if "bad" not in p]
        full = two_epochs(0)
        assert sorted(full) == sorted((g, e) for g in good for e in (0, 1))
        assert all(not np.array_equal(full[(g, 0)], full[(g, 1)]) for g in good)
        # One task at a time (ray.max_data_tasks) reads the same rows.
        one_at_a_time = two_epochs(0, max_tasks=1)
        assert sorted(one_at_a_time) == sorted(full)
        assert all(np.array_equal(one_at_a_time[key], full[key]) for key in full)
        # A resumed run's dataset: the seeded order without the visits already read, with
        # the views the uninterrupted run drew for them.
        rest = [(Path(v.path).stem, v.epoch) for v in epoch_order(pools.labelled[:8], 2, 0)[5:]]
        rest = [key for key in rest if "bad" not in key[0]]
        resumed = two_epochs(5)
        assert sorted(resumed) == sorted(rest) and len(rest) < len(full)
        assert all(np.array_equal(resumed[key], full[key]) for key in rest)
        summary = ray.get(ledger.summary.remote())
        assert sorted(Path(p).name for p, _ in summary.bad_files) == [
            "bad_empty.npz",
            "bad_npy.npz",
            "bad_truncated.npz",
        ]
        assert summary.diverged == ""
        # A worker group that stops on NaN gradients leaves its reason for the driver.
        ray.get(ledger.record_divergence.remote("step 12: the gradients were NaN"))
        assert ray.get(ledger.summary.remote()).diverged == "step 12: the gradients were NaN"
    finally:
        ray.shutdown()


def test_a_lead_holds_only_for_the_slots_it_was_counted_in():
    slots = RankSlots(1, 2, 3)
    leads = [{"labelled": [3, 0]}, {"labelled": [3, 2], "unlabelled": DataLead(3, 5)}]
    assert lead_skip(leads, "labelled", slots) == 2
    assert lead_skip(json.loads(json.dumps(leads)), "unlabelled", slots) == 5  # from metrics
    assert lead_skip(leads, "labelled", RankSlots(1, 2, 4)) == 0  # another batch size
    assert lead_skip(leads, "labelled", RankSlots(1, 3, 3)) == 0  # another world size
    assert lead_skip(leads[:1], "labelled", RankSlots(0, 1, 3)) == 0  # rank 0 had no lead
    assert lead_skip(None, "labelled", slots) == 0  # no checkpoint, or one before leads
    assert lead_skip([{}, {}], "unlabelled", slots) == 0
    # Before its first batch a resumed shard reports the lead its dataset started with.
    assert CyclingShard(None, 3, True, slots=slots, start_skip=2).skipped(7) == 2
    assert CyclingShard(None, 3, True, shuffle_buffer=8, slots=slots).skipped(7) == 0
    with pytest.raises(ValueError, match="needs the rank's slots"):
        scan_dataset(["a.npz"], None, 8, 0, True, False, RayConfig(), skip=1)


def test_a_resumed_rank_reads_on_past_the_bad_files_it_met(tmp_path):
    """A rank that met bad files runs ahead of its slots by as many visits; its resumed
    dataset, started that far past the step's slots, reads what the uninterrupted one read."""
    rng = np.random.default_rng(3)
    paths = [
        write_scan(Scan(f"s{i:02d}", rng.normal(size=(200, 3)).astype(np.float32)), str(tmp_path))
        for i in range(12)
    ]
    order = epoch_order(paths, 2, 0)
    slots = [RankSlots(r, 2, 2) for r in range(2)]
    # Three files unreadable from the start (in both epochs, wherever the order puts them).
    bad = {rank_visits(order, slots[r])[k].path for r, k in ((0, 0), (0, 3), (1, 1))}
    for path in bad:
        Path(path).write_bytes(b"not a scan")
    config = RayConfig(cpus_per_data_task=0.5, scans_per_block=2)

    def shard(rank: int, start: int = 0, skip: int = 0) -> CyclingShard:
        ds = scan_dataset(
            paths,
            None,
            32,
            0,
            True,
            False,
            config,
            num_passes=2,
            start=start,
            slots=slots[rank],
            skip=skip,
        )
        ds.context.execution_options.preserve_order = True  # as Train's ingest reads it
        return CyclingShard(ds, 2, False, slots=slots[rank])

    def read(source: CyclingShard, steps: int) -> list[tuple[str, bytes]]:
        """(scan id, student view bytes) of each row of the next ``steps`` batches."""
        rows = []
        for _ in range(steps):
            views = source.next()
            points = views.student.points.numpy()
            rows += [(i, points[n].tobytes()) for n, i in enumerate(views.student.scan_ids)]
        return rows

    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        for rank in range(2):
            mine = rank_visits(order, slots[rank])
            good = [v for v in mine if v.path not in bad]
            whole = shard(rank)
            rows, skipped = [], {}
            for steps in range(1, len(good) // 2 + 1):
                rows += read(whole, 1)
                skipped[steps] = whole.skipped(steps)
                # Independently: the bad visits before the rank's (2 steps)-th good one.
                last = mine.index(good[2 * steps - 1])
                assert skipped[steps] == sum(v.path in bad for v in mine[: last + 1])
            assert [i for i, _ in rows] == [Path(v.path).stem for v in good[: len(rows)]]
            assert max(skipped.values()) > 0
            for steps in (1, 3):
                start = data_start(steps, 4, len(paths), 2)
                resumed = read(shard(rank, start, skipped[steps]), len(rows) // 2 - steps)
                assert resumed == rows[2 * steps :], (rank, steps)
                if skipped[steps]:  # read from the step's slots alone, it would reread
                    stale = read(shard(rank, start), len(rows) // 2 - steps)
                    assert stale != rows[2 * steps :]
    finally:
        ray.shutdown()
