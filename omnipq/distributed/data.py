"""Ray Data pipelines: scan files -> decoded, validated, FPS-sampled views -> Train shards.

The pool is streamed: a dataset of visits, (path, epoch) pairs in the run's seeded order
(:func:`epoch_order`), is read, decoded and preprocessed by Ray Data tasks with fractional
CPUs, and streamed to the Train workers. Nothing is materialised, so the pool may be larger
than the object store.

Each rank reads a dataset of its own: the visits its slots of each step take in the seeded
order (:func:`rank_visits`), streamed in order. So which scans a rank trains on at a step
is a pure function of the job, not of the timing of Ray Data's tasks (a split handed out
block by block, ``streaming_split``, gives blocks to whichever rank asks first), and a Ray
run with synchronous refits repeats bit for bit.

A visit's two FPS views are a pure function of (job seed, scan id, epoch), whichever
task or worker prepares it and whenever: a resumed run sees the views the uninterrupted
one would have seen, and every epoch other subsets than the last.

A bad file costs only itself: its read or decode returns ``ok=False`` with the error,
records the path in the run ledger, and the row is dropped from its block
(:func:`prepare_block`). The rank's later batches then take the next visits of its slots, so
it runs ahead of its slots by the bad files it met (:meth:`CyclingShard.skipped`); the
checkpoint keeps that lead, and a resumed dataset starts past it (``skip``), so the redone
steps read what they read before.

Row schema after :func:`prepare_block` (K = ``model.num_points``, G = ``MAX_WALLS``):
    scan_id: str; path: str; epoch: int; visit: int (the visit's index in the seeded order);
    ok: bool; error: str;
    student_points, teacher_points: (K, 3) float32;
    student_normals, teacher_normals: (K, 3) float32;
    walls: (G, 8) float32 zero-padded; num_walls: int (-1 when unlabelled).
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, TypeVar

import numpy as np
import ray
import ray.data
import torch
from ray.data.collate_fn import NumpyBatchCollateFn

from omnipq.config import DataConfig, JobConfig, RayConfig, uses_gmf, uses_unlabelled
from omnipq.data.batch import Batch, concat_batches
from omnipq.data.scan import MAX_WALLS, WALL_DIM, ScanError
from omnipq.training.data import default_unlabelled, split_labelled
from omnipq.training.records import StepInputs

log = logging.getLogger(__name__)

LABELLED = "labelled"
UNLABELLED = "unlabelled"


# ---------------------------------------------------------------- which files


class _ScanRef(NamedTuple):
    """A file known only by its id and path (what :func:`split_labelled` sorts on)."""

    scan_id: str
    path: str


def labelled_split(paths: Sequence[str], fraction: float) -> tuple[list[str], list[str]]:
    """(labelled, rest) paths: the local mode's rule (:func:`split_labelled`, first
    ``int(N * fraction)`` of the id-sorted scans), applied to file names before any decode."""
    from omnipq.data.store import scan_id_from_source

    refs = [_ScanRef(scan_id_from_source(p), p) for p in paths]
    labelled, rest = split_labelled(refs, fraction)  # only reads ``.scan_id``
    return [r.path for r in labelled], [r.path for r in rest]


@dataclass(frozen=True)
class ScanPools:
    """File lists of one run (paths inside ``filesystem``, i.e. without ``s3://``).

    Fields:
        labelled: scans whose walls supervise the student.
        unlabelled: scans used only through the teacher (may be empty).
        filesystem: the fsspec filesystem for both (None: local).
    """

    labelled: list[str]
    unlabelled: list[str]
    filesystem: object | None


def _inner_paths(location: str) -> tuple[list[str], object | None]:
    from omnipq.data.store import list_scan_paths, resolve_location

    fs, _ = resolve_location(location)
    paths = [fs._strip_protocol(p) for p in list_scan_paths(location, fs)]
    is_local = getattr(fs, "protocol", "file") in ("file", ("file", "local"))
    return paths, (None if is_local else fs)


def resolve_pools(config: DataConfig, semi_method: str) -> ScanPools:
    """The labelled and unlabelled file lists of a job's data section.

    ``unlabelled`` empty: the rest of ``train`` feeds the teacher in semi-supervised runs
    (all of ``train`` when every scan is labelled: :func:`default_unlabelled`) and is
    dropped in supervised ones.
    """
    train_paths, fs = _inner_paths(config.train)
    labelled, rest = labelled_split(train_paths, config.labelled_fraction)
    if not labelled:
        raise ValueError(
            f"{config.train}: no labelled scans (labelled_fraction {config.labelled_fraction})"
        )
    if not uses_unlabelled(semi_method):
        return ScanPools(labelled, [], fs)
    if config.unlabelled:
        unlabelled, fs_u = _inner_paths(config.unlabelled)
        if (fs is None) != (fs_u is None):
            raise ValueError("data.train and data.unlabelled must live on the same kind of store")
        return ScanPools(labelled, unlabelled, fs)
    return ScanPools(labelled, default_unlabelled(labelled, rest), fs)


# ---------------------------------------------------------------- per-scan preprocessing


def scan_seed(base_seed: int, scan_id: str, epoch: int) -> int:
    """A stable 63-bit seed for one visit's FPS views: a pure function of the job seed, the
    scan and the epoch (never of the worker, the task or the time)."""
    digest = hashlib.blake2b(f"{base_seed}:{scan_id}:{epoch}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") >> 1


def empty_row(path: str, num_points: int, error: str, epoch: int = 0) -> dict:
    """The row of a file that could not be used (same columns and shapes as a good one)."""
    zeros = np.zeros((num_points, 3), np.float32)
    return {
        "scan_id": "",
        "path": path,
        "epoch": epoch,
        "ok": False,
        "error": error,
        "student_points": zeros,
        "has_normals": False,
        "student_normals": zeros,
        "teacher_points": zeros,
        "teacher_normals": zeros,
        "walls": np.zeros((MAX_WALLS, WALL_DIM), np.float32),
        "num_walls": -1,
    }


def prepare_row(
    path: str,
    epoch: int,
    num_points: int,
    base_seed: int,
    drop_walls: bool,
    need_normals: bool,
    filesystem=None,
    ledger=None,
) -> dict:
    """Read and decode one file and sample its student and teacher views (CPU, in Ray Data).

    Args:
        path: the file, inside ``filesystem`` (a local path when it is None).
        epoch: which pass over the pool this visit belongs to; with ``base_seed`` and the
            scan id it fixes the views (:func:`scan_seed`), so each epoch sees other FPS
            subsets (the paper's "invariant transformation" is two independent subsamples).
        num_points: K, the model's input size.
        base_seed: the job seed.
        drop_walls: True for the unlabelled pool (its walls, if any, must not supervise).
        need_normals: estimate point normals when the file has none (GMF uses them).
        filesystem: the fsspec filesystem of ``path`` (None: local).
        ledger: a :class:`~omnipq.distributed.ledger.RunLedger` handle that counts bad files.
    """
    from omnipq.data.preprocess import ensure_normals, prepare_views
    from omnipq.data.store import read_scan

    path = str(path)
    try:
        scan = read_scan(path, filesystem)
        if drop_walls:
            scan = scan.with_(walls=None)
        if need_normals:
            scan = ensure_normals(scan)
        seed = scan_seed(base_seed, scan.scan_id, epoch)
        student, teacher = prepare_views(scan, num_points, seed)
    # A missing or unusable dependency is the process's failure, not the file's: counted as
    # bad files, it would skip every scan this worker reads (a worker torn down in the middle
    # of open3d's first import raises ImportError for each of its remaining rows).
    except ImportError:
        raise
    # Any failure of one file (unreadable, a bad record, open3d's RuntimeError on degenerate
    # points, a MemoryError on a huge scan) costs that file only: counted, logged with its path.
    except Exception as error:  # noqa: BLE001
        message = str(error) if isinstance(error, ScanError) else f"{type(error).__name__}: {error}"
        log.warning("skipping bad scan %s: %s", path, message)
        if ledger is not None:
            ledger.record_bad.remote(path, message)
        return empty_row(path, num_points, message, epoch)
    walls = np.zeros((MAX_WALLS, WALL_DIM), np.float32)
    num_walls = -1
    if student.walls is not None:
        num_walls = len(student.walls)
        walls[:num_walls] = student.walls
    return {
        "scan_id": scan.scan_id,
        "path": path,
        "epoch": epoch,
        "ok": True,
        "error": "",
        "student_points": student.points,
        "has_normals": student.normals is not None and teacher.normals is not None,
        "student_normals": _normals_or_zeros(student.normals, num_points),
        "teacher_points": teacher.points,
        "teacher_normals": _normals_or_zeros(teacher.normals, num_points),
        "walls": walls,
        "num_walls": num_walls,
    }


def _normals_or_zeros(normals: np.ndarray | None, num_points: int) -> np.ndarray:
    # Arrow tensor columns need one shape in every row; ``has_normals`` says which are real.
    return np.zeros((num_points, 3), np.float32) if normals is None else normals


def prepare_block(batch: dict[str, np.ndarray], num_points: int, **kwargs) -> dict[str, np.ndarray]:
    """:func:`prepare_row` over one block of visits (``batch``: ``path``, ``epoch`` and
    ``visit`` columns of B visits), the good rows stacked column by column and the bad ones
    dropped.

    One call and one Arrow conversion per block instead of one per row (each row holds four
    (K, 3) arrays). A block of bad files only gives an empty block of the same schema.
    """
    rows = [
        prepare_row(path, int(epoch), num_points, **kwargs) | {"visit": int(visit)}
        for path, epoch, visit in zip(batch["path"], batch["epoch"], batch["visit"], strict=True)
    ]
    good = [row for row in rows if row["ok"]] or [empty_row("", num_points, "") | {"visit": -1}]
    columns = {key: np.stack([row[key] for row in good]) for key in good[0]}
    if not good[0]["ok"]:  # every file of the block was bad: an empty block, same schema
        columns = {key: value[:0] for key, value in columns.items()}
    return columns


class Visit(NamedTuple):
    """One file met in one epoch of the run's seeded order."""

    path: str
    epoch: int


def epoch_order(paths: Sequence[str], num_passes: int, seed: int) -> list[Visit]:
    """``num_passes`` seeded permutations of ``paths``, one after the other.

    One streamed pass over this list is ``num_passes`` epochs: the pipeline starts once
    (Ray Data worker processes import torch and open3d, and a new pass waits for its first
    read) instead of once per epoch, which on a small pool cost more than the epoch itself.
    """
    order: list[Visit] = []
    for epoch in range(num_passes):
        rng = np.random.default_rng([seed, epoch])
        order += [Visit(paths[i], epoch) for i in rng.permutation(len(paths))]
    return order


class RankSlots(NamedTuple):
    """Which visits of the seeded order one Train rank reads.

    Step s takes ``world * per_rank`` consecutive visits, rank r the ``per_rank`` of them
    from ``s * world * per_rank + r * per_rank`` on.
    """

    rank: int
    world: int
    per_rank: int


_V = TypeVar("_V")


def rank_visits(visits: Sequence[_V], slots: RankSlots) -> list[_V]:
    """The visits of ``slots.rank``, in order; the tail that would not fill a whole step for
    every rank is dropped, so all ranks get as many visits and start a new pass together."""
    rank, world, per_rank = slots
    if not 0 <= rank < world or per_rank < 1:
        raise ValueError(f"bad rank slots {tuple(slots)}: need 0 <= rank < world, per_rank >= 1")
    per_step = world * per_rank
    whole = len(visits) - len(visits) % per_step
    return [visit for i, visit in enumerate(visits[:whole]) if (i % per_step) // per_rank == rank]


def rank_visits_through(index: int, slots: RankSlots) -> int:
    """How many of the rank's slots the seeded order holds from its start up to and
    including visit ``index`` (0 for ``index`` < 0): its visits read once it read that one."""
    if index < 0:
        return 0
    steps, within = divmod(index + 1, slots.world * slots.per_rank)
    mine = min(max(within - slots.rank * slots.per_rank, 0), slots.per_rank)
    return steps * slots.per_rank + mine


# The share of a pool's files the seeded order is sized to hold bad (unreadable, or no scan):
# it holds 1 / (1 - share) times the epochs the run consumes, plus one. A rank reads past its
# bad visits within its own slots, and the ranks meet the bad files unevenly; sized for a
# third, a pool with up to a quarter of its files bad leaves every rank's slots a whole run of
# good visits, by a margin that grows with the run (tests/test_ray_data.py counts it for four
# layouts), so no rank starts its pass over and a restore keeps the data position
# (:meth:`CyclingShard.skipped`). It is a margin, not a guarantee: a rank with one slot a
# step over a pool of a few files, for a few steps, can meet more than its share and run
# short. A worse pool is a broken one, not a few corrupt scans: it still trains, but a
# restore leaves the path.
BAD_FILE_ALLOWANCE = 1 / 3


# The order is held as a list of visits that each rank's dataset hands Ray Data (a block per
# ``scans_per_block`` visits), so its length is bounded: at most 64 epochs, or more for a small
# pool, up to this many visits. A few labelled scans trained for thousands of steps (the
# semi-supervised case: 16 scans, 2000 steps of 8 take 1000 epochs) fit whole, so their run
# keeps its data position to the end; a run that needs more starts its order over. The
# driver builds each rank's dataset at every start of the worker group: 6 s for that case's
# 3,000 blocks a rank, 16 s for 12,000, on a 2-core machine (benchmarks/results/order.md).
MAX_ORDER_VISITS = 100_000


def passes_for_run(
    pool_size: int,
    scans_per_step: int,
    num_steps: int,
    cap: int | None = None,
    bad_allowance: float = BAD_FILE_ALLOWANCE,
) -> int:
    """Epochs one streamed pass must hold to feed ``num_steps`` steps of the whole worker group
    (``scans_per_step`` summed over the ranks) with ``bad_allowance`` of the pool's files bad,
    plus one for ``drop_last`` and restarts; at most ``cap`` (by default 64, or as many as
    :data:`MAX_ORDER_VISITS` allows for a small pool).

    Extra epochs leave the run's path as it is, since the order is the same prefix whatever
    the number of epochs (:func:`epoch_order`), and cost only their entries in each rank's
    list of visits: a streamed pass prepares only the visits read and a few blocks ahead (a
    materialised one, ``run_training(materialize=True)``, prepares them all).
    """
    if not 0 <= bad_allowance < 1:
        raise ValueError(f"bad_allowance must lie in [0, 1), got {bad_allowance}")
    if pool_size <= 0:
        return 1
    if cap is None:
        cap = max(64, MAX_ORDER_VISITS // pool_size)
    good_per_epoch = pool_size * (1 - bad_allowance)
    return max(1, min(cap, math.ceil(num_steps * scans_per_step / good_per_epoch) + 1))


def scan_dataset(
    paths: Sequence[str],
    filesystem,
    num_points: int,
    base_seed: int,
    drop_walls: bool,
    need_normals: bool,
    ray_config: RayConfig,
    ledger=None,
    num_passes: int = 1,
    start: int = 0,
    slots: RankSlots | None = None,
    skip: int = 0,
) -> ray.data.Dataset:
    """A lazy, streamed dataset of preprocessed rows (see the module docstring).

    One pass of the dataset visits every file ``num_passes`` times, each epoch in its own
    seeded order (:func:`epoch_order`); iterating the dataset again repeats the same visits.
    ``start`` > 0: the seeded order without its first ``start`` visits (a resumed run's data
    position, :func:`data_start`). ``slots``: only one rank's visits of what is left
    (:func:`rank_visits`); streamed in that order (:func:`ordered_ingest_options`), without
    its first ``skip`` (the lead a resumed rank had taken over its slots, by the bad files it
    had met: :meth:`CyclingShard.skipped`). Each row keeps its visit's index in the order.
    """
    if skip and slots is None:
        raise ValueError(f"skip={skip} needs the rank's slots: a skip is past one rank's slots")
    visits = list(enumerate(epoch_order(paths, num_passes, base_seed)))[start:]
    if slots is not None:
        visits = rank_visits(visits, slots)[skip:]
    # The visits themselves are a few bytes each; the files are read inside the preparing
    # task, so a file's bytes never enter the object store, only its prepared views do.
    ds = ray.data.from_items(
        [{"path": v.path, "epoch": v.epoch, "visit": i} for i, v in visits],
        override_num_blocks=max(1, -(-len(visits) // max(1, ray_config.scans_per_block))),
    )
    # A whole block per call (batch_size=None), at a fractional CPU share (the default of
    # 1 CPU would starve a 2-core box), at most ``max_data_tasks`` at once when capped.
    return ds.map_batches(
        prepare_block,
        batch_size=None,
        batch_format="numpy",
        fn_kwargs={
            "num_points": num_points,
            "base_seed": base_seed,
            "drop_walls": drop_walls,
            "need_normals": need_normals,
            "filesystem": filesystem,
            "ledger": ledger,
        },
        num_cpus=ray_config.cpus_per_data_task,
        compute=ray.data.TaskPoolStrategy(size=ray_config.max_data_tasks or None),
    )


def data_start(step: int, scans_per_step: int, pool_size: int, num_passes: int) -> int:
    """Files of the seeded order the worker group consumed in ``step`` steps
    (``scans_per_step`` summed over the ranks): where a run resumed at ``step`` reads on.

    Past the end of the order (a run longer than the capped passes) the position wraps.
    """
    total = pool_size * num_passes
    return 0 if total <= 0 else (step * scans_per_step) % total


def rank_dataset_name(name: str, rank: int) -> str:
    """The Train dataset that feeds pool ``name`` to ``rank``."""
    return f"{name}-rank{rank}"


def ordered_ingest_options():
    """Train's ingest options with Ray Data's ``preserve_order`` on: blocks reach a rank in
    the order of its visits, not in the order their tasks finish."""
    from ray.train import DataConfig as TrainDataConfig

    options = TrainDataConfig.default_ingest_options()
    options.preserve_order = True
    return options


class DataLead(NamedTuple):
    """How far one rank's reads of one pool ran ahead of its slots at a checkpoint
    (:meth:`CyclingShard.skipped`), with the slots' width it was counted in: a lead only
    holds for the same slots (another ``batch_size`` lays the order out otherwise)."""

    per_rank: int
    skip: int


def lead_skip(leads, name: str, slots: RankSlots) -> int:
    """The visits rank ``slots.rank`` of pool ``name`` starts past its slots, from a
    checkpoint's leads (a list over the ranks of ``{pool: DataLead}``, as JSON or not).
    0 without them, and for a checkpoint of another world size or other slots."""
    if not isinstance(leads, list | tuple) or len(leads) != slots.world:
        return 0
    entry = leads[slots.rank].get(name)
    if entry is None:
        return 0
    lead = DataLead(*entry)
    return lead.skip if lead.per_rank == slots.per_rank else 0


def pool_slots(config: JobConfig, name: str, rank: int) -> RankSlots:
    """Rank ``rank``'s slots of the ``labelled`` or ``unlabelled`` pool: each step takes
    ``train.batch_size`` labelled and ``semi.unlabelled_per_batch`` (default the same)
    unlabelled visits from every rank."""
    if name == LABELLED:
        per_rank = config.train.batch_size
    elif name == UNLABELLED:
        per_rank = config.semi.unlabelled_per_batch or config.train.batch_size
    else:
        raise ValueError(f"unknown dataset {name!r}: expected {LABELLED!r} or {UNLABELLED!r}")
    return RankSlots(rank, config.ray.num_workers, per_rank)


def pool_dataset(
    config: JobConfig,
    pools: ScanPools,
    name: str,
    rank: int,
    ledger=None,
    start_step: int = 0,
    skip: int = 0,
) -> ray.data.Dataset:
    """Rank ``rank``'s share of the ``labelled`` or ``unlabelled`` pool of a run, positioned
    at ``start_step`` and ``skip`` visits past the rank's slots of it.

    It holds as many epochs as the whole run consumes (:func:`passes_for_run`), in the
    same seeded order whatever the start, so a resumed run reads on where it stopped; of
    that order, the visits the rank's slots take (:func:`rank_visits`).
    """
    slots = pool_slots(config, name, rank)
    if name == LABELLED:
        paths, drop_walls, need_normals = pools.labelled, False, False
    else:
        paths, drop_walls, need_normals = pools.unlabelled, True, uses_gmf(config.semi.method)
    per_step = slots.world * slots.per_rank
    passes = passes_for_run(len(paths), per_step, config.train.num_steps)
    dataset = scan_dataset(
        paths,
        pools.filesystem,
        num_points=config.model.num_points,
        base_seed=config.train.seed,
        drop_walls=drop_walls,
        need_normals=need_normals,
        ray_config=config.ray,
        ledger=ledger,
        num_passes=passes,
        start=data_start(start_step, per_step, len(paths), passes),
        slots=slots,
        skip=skip,
    )
    # Each rank executes its datasets in its own process, whose terminal progress bars
    # would reach the job's log as cursor escapes around every line (the run summary's too).
    dataset.context.enable_progress_bars = False
    return dataset


# ---------------------------------------------------------------- rows -> StepInputs


class PoolViews(NamedTuple):
    """One batch of a pool as a rank reads it: the student and teacher views of its B scans,
    and the seeded order's index of its last visit (-1 for none)."""

    student: Batch
    teacher: Batch
    last_visit: int


def _batch_from_columns(batch: dict[str, np.ndarray], prefix: str, labelled: bool) -> Batch:
    num_walls = batch["num_walls"].astype(np.int64)
    size = len(num_walls)
    num_slots = max(1, int(num_walls.max(initial=0)))
    mask = np.arange(num_slots)[None, :] < num_walls[:, None]  # (B, G)
    return Batch(
        scan_ids=tuple(str(s) for s in batch["scan_id"]),
        points=torch.from_numpy(np.ascontiguousarray(batch[f"{prefix}_points"], np.float32)),
        normals=(
            torch.from_numpy(np.ascontiguousarray(batch[f"{prefix}_normals"], np.float32))
            if bool(np.all(batch["has_normals"]))
            else None
        ),
        walls=torch.from_numpy(np.ascontiguousarray(batch["walls"][:, :num_slots], np.float32)),
        wall_mask=torch.from_numpy(mask),
        labelled=torch.full((size,), labelled, dtype=torch.bool),
    )


class ViewsCollate(NumpyBatchCollateFn):
    """Rows of one pool -> :class:`PoolViews`, both views (B, K, 3) on the CPU.

    Ray Data calls this on its prefetch threads; device transfer happens in the worker.
    """

    def __init__(self, labelled: bool):
        self.labelled = labelled

    def __call__(self, batch: dict[str, np.ndarray]) -> PoolViews:
        visits = batch["visit"]
        return PoolViews(
            _batch_from_columns(batch, "student", self.labelled),
            _batch_from_columns(batch, "teacher", self.labelled),
            int(visits.max()) if len(visits) else -1,
        )


def step_inputs_from_views(
    labelled: PoolViews, unlabelled: PoolViews | None, with_teacher: bool
) -> StepInputs:
    """One step's inputs: labelled + unlabelled student views, and the teacher views."""
    if unlabelled is None:
        student, teacher = labelled.student, labelled.teacher
    else:
        student = concat_batches(labelled.student, unlabelled.student)
        teacher = concat_batches(labelled.teacher, unlabelled.teacher)
    return StepInputs(student_view=student, teacher_view=teacher if with_teacher else None)


class CyclingShard:
    """Endless batches of one dataset shard: a new pass starts when one ends.

    ``passes`` counts completed passes; a pass holds as many epochs of the pool as the run
    needs (:func:`pool_dataset`), so a second pass (the same visits again) only comes after
    the capped number of epochs (:func:`passes_for_run`). The data position is the step and
    the rank's lead over its slots (:meth:`skipped`): a resumed worker group gets datasets
    that start there (``PositionedDataset`` in ``omnipq.distributed.trainer``), and
    ``start_skip`` is the lead its dataset started with. All ranks get as many visits
    (:func:`rank_visits`), so every rank starts its next pass at the same step and their
    epochs stay in lockstep.
    """

    def __init__(
        self,
        shard,
        batch_size: int,
        labelled: bool,
        shuffle_buffer: int = 0,
        slots: RankSlots | None = None,
        start_skip: int = 0,
    ):
        self.shard = shard
        self.batch_size = batch_size
        self.collate = ViewsCollate(labelled)
        self.shuffle_buffer = shuffle_buffer
        self.slots = slots
        self.start_skip = start_skip
        self.passes = 0
        self.batches_in_pass = 0
        self.last_visit = -1  # the furthest visit of the seeded order read in this pass
        self._iterator = None

    def skipped(self, steps: int) -> int:
        """Visits of the rank's slots this shard has read beyond ``steps`` batches of them:
        the bad files it met (their rows were dropped), by which it runs ahead of its slots.

        A resumed dataset starts that far past the slots of ``steps`` (``pool_dataset``'s
        ``skip``), so the redone steps take the batches they took before. Before the first
        batch, the lead it started with. 0 without ``slots``, with a shuffle buffer (rows
        then come up to a buffer ahead), and once a pass started over (past the order's
        spare epochs, sized by :data:`BAD_FILE_ALLOWANCE`, or a run longer than the order
        holds, :func:`passes_for_run`)
        or the order wrapped: there the position no longer follows the steps.
        """
        if self.slots is None or self.passes > 0 or self.shuffle_buffer > 0:
            return 0
        if self.last_visit < 0:
            return self.start_skip
        ahead = rank_visits_through(self.last_visit, self.slots) - steps * self.slots.per_rank
        return max(0, ahead)

    def _start_pass(self):
        kwargs = {}
        if self.shuffle_buffer > 0:
            kwargs["local_shuffle_buffer_size"] = self.shuffle_buffer
        return iter(
            self.shard.iter_torch_batches(
                batch_size=self.batch_size,
                collate_fn=self.collate,
                drop_last=True,
                prefetch_batches=1,
                **kwargs,
            )
        )

    def next(self) -> PoolViews:
        for _ in range(2):
            if self._iterator is None:
                self._iterator = self._start_pass()
            try:
                item = next(self._iterator)
                self.batches_in_pass += 1
                self.last_visit = max(self.last_visit, item.last_visit)
                return item
            except StopIteration:
                empty = self.batches_in_pass == 0
                self._iterator = None
                self.passes += 1
                self.batches_in_pass = 0
                self.last_visit = -1
                if empty:
                    break
        raise RuntimeError(
            f"a data shard yields no batch of {self.batch_size} scans: give the pool more "
            "scans or lower train.batch_size / ray.num_workers"
        )
