"""The Ray Train driver (:func:`run_training`) and the per-worker loop (:func:`train_worker`).

Each worker builds the same :class:`TrainState`, wraps the student in DDP
(``prepare_model``), pulls its shard of the labelled and unlabelled pools, and
calls the one :func:`~omnipq.training.step.train_step`. After each step the
teacher's buffers are pooled across ranks (``omnipq.distributed.sync``), so its
pseudo-labels and checkpoints are the same on every rank. Rank 0 writes the
checkpoints; every rank calls ``ray.train.report`` at the same steps (it is a
barrier). Re-running a job with the same name resumes from its last checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import ray
import ray.train
import ray.train.torch
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from omnipq.atomic import write_text_atomically
from omnipq.config import JobConfig, config_to_dict, has_teacher, uses_gmf, uses_unlabelled
from omnipq.distributed.data import (
    LABELLED,
    UNLABELLED,
    CyclingShard,
    DataLead,
    ScanPools,
    lead_skip,
    ordered_ingest_options,
    pool_dataset,
    pool_slots,
    rank_dataset_name,
    resolve_pools,
    step_inputs_from_views,
)
from omnipq.distributed.ledger import LedgerSummary, RunLedger
from omnipq.distributed.sync import (
    gather_objects,
    gather_strings,
    module_digest,
    synchronize_teacher_buffers,
)
from omnipq.semi.refiner import BANK_CHECKPOINT_KEY, PENDING_CHECKPOINT_KEY

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "state.pt"
HISTORY_FILE = "metrics.jsonl"
RANK_SEED_STRIDE = 7919  # per-rank offset of the step generator's seed
# The checkpoint's ``extra`` key of the synchronous refiners' RNG states, one per rank.
GMF_GENERATORS = "gmf_generators"
RANK_RNG_STATES = "rank_rng_states"  # each rank's global python/numpy/torch generators
# Each rank's lead over its data slots, {pool: DataLead}, rank order (the bad files it met:
# CyclingShard.skipped), in the reported metrics (the driver starts a resumed group's
# datasets past it) and in the checkpoint (a restored rank reports it until it reads on).
DATA_SKIPS = "data_skips"
# GMF's label state has one entry per rank under omnipq.semi.refiner's checkpoint keys: the
# bank's labels and, with a delivery schedule, the refits taken and not yet handed over.


# ---------------------------------------------------------------- worker side


@dataclass
class RankTotals:
    """Counters one rank accumulates (summed over ranks at each report)."""

    steps: int = 0
    labelled_scans: int = 0
    unlabelled_scans: int = 0
    pseudo_labels_requested: int = 0
    pseudo_labels_accepted: int = 0
    pseudo_labels_missed: int = 0
    skipped_updates: int = 0  # steps whose NaN or inf gradients took no update
    data_wait_s: float = 0.0
    step_s: float = 0.0
    gmf: dict = field(default_factory=dict)

    def add(self, other: RankTotals) -> RankTotals:
        out = RankTotals()
        for name in (
            "steps",
            "labelled_scans",
            "unlabelled_scans",
            "pseudo_labels_requested",
            "pseudo_labels_accepted",
            "pseudo_labels_missed",
            "skipped_updates",
            "data_wait_s",
            "step_s",
        ):
            setattr(out, name, getattr(self, name) + getattr(other, name))
        keys = set(self.gmf) | set(other.gmf)
        out.gmf = {k: self.gmf.get(k, 0) + other.gmf.get(k, 0) for k in keys}
        return out


class RankSharedRefiner:
    """One rank's view of its GMF actor pool, with every rank's returned refits shared.

    Ray Data hands a scan to whichever rank asks next, so a pseudo-label refined for one
    rank is mostly used by another: each ``poll`` gathers the results of all ranks, and
    every rank's bank holds every label. ``poll`` is therefore a collective; the
    asynchronous train step polls exactly once per step on every rank.
    """

    def __init__(self, pool):
        self.pool = pool

    def submit(self, requests) -> int:
        return self.pool.submit(requests)

    def poll(self, timeout_s: float = 0.0) -> list:
        return [r for part in gather_objects(self.pool.poll(timeout_s)) for r in part]

    def deliver(self, step: int) -> tuple[list, int]:
        """Every rank's refits due at ``step`` (rank order; each rank's own in its
        ``ScheduledRefiner``'s order), and how many of this rank's were lost. A collective."""
        results, lost = self.pool.deliver(step)
        return [r for part in gather_objects(results) for r in part], lost

    def pending_state(self) -> list[dict]:
        return self.pool.pending_state()

    def restore_pending(self, records: list[dict]) -> None:
        self.pool.restore_pending(records)

    @property
    def queue_depth(self) -> int:
        return self.pool.queue_depth

    @property
    def stats(self):
        return self.pool.stats

    def take_latencies(self) -> list[float]:
        return self.pool.take_latencies()

    def close(self) -> None:
        self.pool.close()


def _build_refiner(config: JobConfig, rank: int):
    """(refiner, bank, mode) for GMF runs, (None, None, "none") otherwise."""
    if not uses_gmf(config.semi.method):
        return None, None, "none"
    from omnipq.semi.refiner import InProcessRefiner, PseudoLabelBank

    if config.semi.gmf_async:
        from omnipq.distributed.gmf_pool import GmfActorPool
        from omnipq.semi.refiner import ScheduledRefiner

        # One seed on every rank: a request's refit is then the same whichever rank, actor or
        # restored worker group computes it (the draws are keyed by the request).
        pool = GmfActorPool(config.semi, config.ray, seed=config.train.seed)
        lag = config.semi.gmf_delivery_lag
        own = pool
        if lag > 0:
            own = ScheduledRefiner(pool, lag, config.ray.gmf_timeout_s, config.ray.gmf_queue_size)
        return RankSharedRefiner(own), PseudoLabelBank(), "async-actor-pool"
    seed = config.train.seed + RANK_SEED_STRIDE * rank
    return InProcessRefiner(config.semi, seed=seed), PseudoLabelBank(), "sync-in-process"


def generators_digest(states: list) -> str:
    """SHA-256 of the ranks' refit generator states (rank order); "" when there are none."""
    if not states:
        return ""
    digest = hashlib.sha256()
    for s in states:
        digest.update(s.contiguous().numpy().tobytes())
    return digest.hexdigest()


def _rank_state(extra: dict, key: str, rank: int, world: int, what: str, lost: str | None):
    """This rank's entry of the per-rank list ``extra[key]`` a checkpoint holds; None when it
    holds none for this world, with a warning that the steps after the restore ``lost``
    (none when ``lost`` is None: the state is kept but a resume does not need it)."""
    states = extra.get(key)
    if states is None or len(states) != world:
        if lost is None:
            return None
        log.warning(
            "the checkpoint holds %s %s for %d ranks: the %s than an uninterrupted run",
            "no" if states is None else len(states),
            what,
            world,
            lost,
        )
        return None
    return states[rank]


def _restore_generator(refiner, extra: dict, rank: int, world: int) -> None:
    """Give this rank's synchronous refiner the draws it had at the checkpoint, so the refits
    after a restore take the size quantiles the uninterrupted run would have taken."""
    lost = "refits after the restore draw other size quantiles"
    state = _rank_state(extra, GMF_GENERATORS, rank, world, "GMF generator states", lost)
    if state is not None:
        refiner.restore_generator(state)


def _restore_labels(config: JobConfig, refiner, bank, extra: dict, rank: int, world: int) -> None:
    """Give this rank of a GMF run the bank it had at the checkpoint (the labels of earlier
    steps that an asynchronous step uses) and the scheduled refits it had not handed over."""
    if bank is None:
        return
    # A synchronous step reads only the labels it refitted itself: a checkpoint written
    # before banks were kept resumes exactly all the same, and is not warned about.
    lost = "steps after the restore start from an empty bank" if config.semi.gmf_async else None
    state = _rank_state(extra, BANK_CHECKPOINT_KEY, rank, world, "GMF label banks", lost)
    if state is not None:
        bank.restore(state)
    if config.semi.gmf_async and config.semi.gmf_delivery_lag > 0:
        lost = "refits in flight at the checkpoint are not handed over"
        state = _rank_state(extra, PENDING_CHECKPOINT_KEY, rank, world, "scheduled refits", lost)
        if state is not None:
            refiner.restore_pending(state)


def _restore_rank_rng(extra: dict, rank: int, world: int) -> bool:
    """Give this rank the global random streams (dropout above all) it had at the
    checkpoint; False (nothing restored) when the checkpoint holds no state for it."""
    from omnipq.training.state import restore_rng_state

    lost = "steps after the restore draw other dropout masks"
    state = _rank_state(extra, RANK_RNG_STATES, rank, world, "random states", lost)
    if state is not None:
        restore_rng_state(state)
    return state is not None


def _restore(state, checkpoint) -> dict:
    from omnipq.training.checkpoint import load_checkpoint

    with checkpoint.as_directory() as folder:
        return load_checkpoint(Path(folder) / CHECKPOINT_FILE, state)


def _report(state, config, metrics: dict, history: list[dict], is_rank0: bool, extra: dict, sink):
    """Every rank reports (a barrier); rank 0 attaches the checkpoint."""
    from omnipq.training.checkpoint import save_checkpoint

    started = time.perf_counter()
    if not is_rank0:
        ray.train.report(metrics)
        return
    with tempfile.TemporaryDirectory(prefix="omnipq-ckpt-") as folder:
        save_checkpoint(Path(folder) / CHECKPOINT_FILE, state, extra=extra)
        with open(Path(folder) / HISTORY_FILE, "w") as out:
            for row in history:
                out.write(json.dumps(row) + "\n")
        ray.train.report(metrics, checkpoint=ray.train.Checkpoint.from_directory(folder))
    sink.observe_checkpoint(time.perf_counter() - started)


def train_worker(loop_config: dict) -> None:
    """The loop every Train worker runs; ``loop_config = {"job": JobConfig, "ledger": handle}``."""
    from omnipq.monitoring.ray_metrics import RayMetricsSink
    from omnipq.training.state import (
        build_train_state,
        capture_rng_state,
        seed_everything,
        step_generator,
    )
    from omnipq.training.step import DivergedError, train_step

    config: JobConfig = loop_config["job"]
    ledger = loop_config["ledger"]
    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    is_rank0 = rank == 0
    device = ray.train.torch.get_device()
    if config.train.num_threads > 0:  # as the local mode: N workers on one box share its cores
        import torch

        torch.set_num_threads(config.train.num_threads)

    # Same seed on every rank: student and teacher start identical (DDP would only
    # broadcast the student).
    seed_everything(config.train.seed)
    state = build_train_state(config, device)
    checkpoint = ray.train.get_checkpoint()
    extra = _restore(state, checkpoint) if checkpoint is not None else {}
    restored_step = state.step if checkpoint is not None else None
    # Proof of what was restored (compared with the digests the checkpoint's report gave).
    restored_digests = {
        "restored_student_digest": module_digest(state.student_module) if checkpoint else "",
        "restored_teacher_digest": (
            module_digest(state.teacher) if checkpoint and state.teacher is not None else ""
        ),
        "restored_gmf_generator_digest": "",  # set once the refiner is built, below
    }
    # Each rank its own stream: the one it had at the checkpoint when restoring, so the
    # steps after a restore draw the uninterrupted run's dropout masks.
    if checkpoint is None or not _restore_rank_rng(extra, rank, world):
        seed_everything(config.train.seed + RANK_SEED_STRIDE * rank + state.step)
    state.student = ray.train.torch.prepare_model(state.student)

    attempt = ray.get(ledger.start_attempt.remote(restored_step)) if is_rank0 else 0
    attempt = int(gather_strings(str(attempt))[0])  # every rank learns rank 0's attempt number
    node_id = ray.get_runtime_context().get_node_id()
    ledger.register_worker.remote(attempt, rank, os.getpid(), node_id)

    with_unlabelled = uses_unlabelled(config.semi.method)
    shards = {}
    for name in [LABELLED] + ([UNLABELLED] if with_unlabelled else []):
        slots = pool_slots(config, name, rank)
        shard = ray.train.get_dataset_shard(rank_dataset_name(name, rank))
        skip = lead_skip(extra.get(DATA_SKIPS), name, slots)  # where PositionedDataset began
        shards[name] = CyclingShard(
            shard, slots.per_rank, name == LABELLED, slots=slots, start_skip=skip
        )
    labelled, unlabelled = shards[LABELLED], shards.get(UNLABELLED)
    refiner, bank, gmf_mode = _build_refiner(config, rank)
    # Only the synchronous refiners hold a run-long generator; the actor pool's draws are
    # keyed by each request. The digest is of the states the refiners now hold (a collective).
    if hasattr(refiner, "restore_generator") and checkpoint is not None:
        _restore_generator(refiner, extra, rank, world)
        restored_digests["restored_gmf_generator_digest"] = generators_digest(
            gather_objects(refiner.generator_state())
        )
    if checkpoint is not None:
        _restore_labels(config, refiner, bank, extra, rank, world)
    sink = RayMetricsSink(rank=rank, run_name=config.run.name)
    totals = RankTotals()
    history: list[dict] = [dict(r) for r in extra.get("history", [])]
    last_metrics = None
    last_reported = -1

    def report_now() -> None:
        # The digests are taken as the steps left the teacher (each step ends with the
        # buffer sync): proof that the per-step sync works, not one made for the report.
        nonlocal last_reported
        local = json.dumps(
            {
                "totals": asdict(totals)
                | {"gmf": refiner.stats.as_dict() if hasattr(refiner, "stats") else {}},
                "teacher": module_digest(state.teacher) if state.teacher is not None else "",
                "student": module_digest(state.student_module),
                "node": node_id,
                "bank": bank.digest() if bank is not None else "",
            }
        )
        gathered = [json.loads(s) for s in gather_strings(local)]
        # The synchronous refiners' draws (a collective, as every rank reports here).
        generators = (
            gather_objects(refiner.generator_state()) if hasattr(refiner, "generator_state") else []
        )
        rng_states = gather_objects(capture_rng_state())
        skips = gather_objects(
            # Plain lists: the checkpoint is loaded with weights_only=True.
            {n: list(DataLead(s.slots.per_rank, s.skipped(state.step))) for n, s in shards.items()}
        )
        labels = {}
        if bank is not None:
            # Asynchronous: every rank's bank holds every label; synchronous: its own.
            labels[BANK_CHECKPOINT_KEY] = gather_objects(bank.state())
            if config.semi.gmf_async and config.semi.gmf_delivery_lag > 0:
                labels[PENDING_CHECKPOINT_KEY] = gather_objects(refiner.pending_state())
        summed = RankTotals()
        for row in gathered:
            summed = summed.add(RankTotals(**row["totals"]))
        if summed.gmf.get("completed"):
            summed.gmf["mean_latency_s"] = summed.gmf["latency_sum_s"] / summed.gmf["completed"]
        digests = [row["teacher"] for row in gathered]
        metrics = {
            **(last_metrics.as_dict() if last_metrics is not None else {}),
            "step": state.step,
            "world_size": world,
            "attempt": attempt,
            "restored_from_step": -1 if restored_step is None else restored_step,
            **restored_digests,
            "teacher_digest": digests[0],
            "student_digest": gathered[0]["student"],
            "totals": asdict(summed),
            "teacher_digests": digests,
            "teacher_identical": len(set(digests)) == 1,
            "bank_size": len(bank) if bank is not None else 0,
            "bank_identical": len({row["bank"] for row in gathered}) == 1,
            "bank_digest": gathered[0]["bank"],
            "worker_nodes": [row["node"] for row in gathered],
            "gmf_mode": gmf_mode,
            "gmf_generator_digest": generators_digest(generators),
            DATA_SKIPS: skips,
        }
        if is_rank0:
            history.append({k: v for k, v in metrics.items() if not isinstance(v, list | dict)})
        # The data position is the step and each rank's skips (in the metrics for
        # PositionedDataset on the driver, in the checkpoint for the restored ranks).
        stored = {"history": history, RANK_RNG_STATES: rng_states, DATA_SKIPS: skips}
        stored |= ({GMF_GENERATORS: generators} if generators else {}) | labels
        _report(state, config, metrics, history, is_rank0, stored, sink)
        last_reported = state.step

    try:
        while state.step < config.train.num_steps:
            waited = time.perf_counter()
            views_l = labelled.next()
            views_u = unlabelled.next() if unlabelled is not None else None
            inputs = step_inputs_from_views(views_l, views_u, with_teacher=with_unlabelled)
            started = time.perf_counter()
            rng = step_generator(config.train.seed + RANK_SEED_STRIDE * rank, state.step)
            try:
                last_metrics = train_step(state, inputs, config, refiner, bank, rng)
            except DivergedError as error:
                # Every rank stops at this step (the averaged gradients are NaN on all of
                # them). A retry from the last checkpoint would diverge again, so the worker
                # group ends normally and the driver raises the ledger's message.
                if is_rank0:
                    ray.get(ledger.record_divergence.remote(str(error)))
                return
            if state.teacher is not None:
                synchronize_teacher_buffers(state.teacher)
            finished = time.perf_counter()
            sink.observe_step(last_metrics, finished - started, started - waited)
            if refiner is not None:
                sink.observe_gmf(refiner.queue_depth, refiner.take_latencies())
            totals.steps += 1
            totals.labelled_scans += last_metrics.num_labelled
            totals.unlabelled_scans += last_metrics.num_unlabelled
            totals.pseudo_labels_requested += last_metrics.pseudo_labels_requested
            totals.pseudo_labels_accepted += last_metrics.pseudo_labels_accepted
            totals.pseudo_labels_missed += last_metrics.pseudo_labels_missed
            totals.skipped_updates += last_metrics.update_skipped
            totals.data_wait_s += started - waited
            totals.step_s += finished - started
            if is_rank0:
                ledger.mark_step.remote(state.step)
            every = config.train.checkpoint_every
            if (every > 0 and state.step % every == 0) or state.step == config.train.num_steps:
                report_now()
        if last_reported != state.step:  # a resumed run that had nothing left to do
            report_now()
    finally:
        if refiner is not None:
            refiner.close()


# ---------------------------------------------------------------- driver side


@dataclass(frozen=True)
class RunSummary:
    """What a finished distributed run tells its caller (and ``summary.json``).

    Fields:
        name: the run name (= Ray Train experiment name; reusing it resumes).
        steps: optimizer steps the model has taken.
        metrics: the last report of rank 0 (step metrics, summed totals, teacher digests).
        checkpoint: where the last checkpoint lives (local path or URI).
        ledger: bad files, attempts, restores and redone steps.
        gmf_mode: ``none``, ``sync-in-process`` or ``async-actor-pool``.
        num_labelled_files, num_unlabelled_files: the pools.
        seconds: wall time of ``fit``.
        eval: the layout metric on ``data.val`` (empty when not evaluated).
    """

    name: str
    steps: int
    metrics: dict
    checkpoint: str
    ledger: LedgerSummary
    gmf_mode: str
    num_labelled_files: int
    num_unlabelled_files: int
    seconds: float
    eval: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["ledger"] = self.ledger.as_dict()
        out["steps_redone"] = self.ledger.steps_redone
        out["num_bad_files"] = self.ledger.num_bad_files
        return out


def storage_for(config: JobConfig):
    """(storage_path, storage_filesystem) for ``RunConfig``: a local folder or an S3 prefix."""
    return _storage_location(
        config.ray.storage_path or str(Path(config.run.out_dir).resolve() / "ray")
    )


def _storage_location(path: str):
    if "://" not in path:
        return str(Path(path).resolve()), None
    import pyarrow.fs

    from omnipq.data.store import resolve_location

    fs, inner = resolve_location(path)
    return inner, pyarrow.fs.PyFileSystem(pyarrow.fs.FSSpecHandler(fs))


def latest_checkpoint_metrics(storage: str, run_name: str) -> dict:
    """The metrics reported with the run's latest registered checkpoint, {} when it has
    none: those of the step a worker group that starts now restores (Train resumes from the
    latest checkpoint)."""
    path, filesystem = _storage_location(storage)
    try:
        result = ray.train.Result.from_path(f"{path.rstrip('/')}/{run_name}", filesystem)
    except (RuntimeError, OSError):  # no run folder or no snapshot yet
        return {}
    if result.checkpoint is None:
        return {}
    return dict(result.metrics or {})


@dataclass(frozen=True)
class PositionedDataset:
    """The dataset factory Train calls each time it starts a worker group (the first and
    every restart): one rank's share of the pool in its seeded order from the position of
    the checkpoint that group restores, so a resumed run reads on instead of starting the
    order again.

    Fields:
        config, pools: the job and its resolved file lists.
        name: ``labelled`` or ``unlabelled``.
        rank: the Train rank it feeds.
        ledger: the run's :class:`RunLedger` (bad files; the start of each attempt's data).
        storage: the run's storage root (absolute path or URI, as ``storage_for``).
    """

    config: JobConfig
    pools: ScanPools
    name: str
    rank: int
    ledger: object
    storage: str

    def __call__(self):
        # The restored step's slots, and past them the rank's lead (lead_skip: 0 without a
        # checkpoint, or for one of other slots or written before leads were kept).
        metrics = latest_checkpoint_metrics(self.storage, self.config.run.name)
        step = int(metrics.get("step", 0))
        slots = pool_slots(self.config, self.name, self.rank)
        skip = lead_skip(metrics.get(DATA_SKIPS), self.name, slots)
        dataset = rank_dataset_name(self.name, self.rank)
        self.ledger.record_data_start.remote(dataset, step, skip)
        return pool_dataset(self.config, self.pools, self.name, self.rank, self.ledger, step, skip)


def build_trainer(config: JobConfig, ledger, datasets: dict):
    """The ``TorchTrainer`` of a job (gloo on CPU, nccl on GPU)."""
    from ray.train import CheckpointConfig, FailureConfig, RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    r = config.ray
    resources = {"CPU": r.cpus_per_worker}
    if r.use_gpu:
        resources["GPU"] = 1
    storage_path, storage_filesystem = storage_for(config)
    return TorchTrainer(
        train_worker,
        train_loop_config={"job": config, "ledger": ledger},
        torch_config=TorchConfig(backend="nccl" if r.use_gpu else "gloo"),
        scaling_config=ScalingConfig(
            num_workers=r.num_workers, use_gpu=r.use_gpu, resources_per_worker=resources
        ),
        run_config=RunConfig(
            name=config.run.name,
            storage_path=storage_path,
            storage_filesystem=storage_filesystem,
            failure_config=FailureConfig(max_failures=r.max_failures),
            checkpoint_config=CheckpointConfig(num_to_keep=r.num_checkpoints_to_keep),
        ),
        datasets=datasets,
        # Each rank has datasets of its own (``rank_dataset_name``), read whole and in order:
        # no split hands a block to whichever rank asks first.
        dataset_config=ray.train.DataConfig(
            datasets_to_split=[], execution_options=ordered_ingest_options()
        ),
    )


def evaluate_checkpoint(config: JobConfig, checkpoint) -> dict:
    """Layout metric of the checkpoint's teacher (else student) on ``data.val``, the scans
    chosen by :func:`omnipq.training.data.validation_scans`.

    Raises:
        NoValidationScans (no labelled scan left in ``data.val``), OSError (it cannot be
        read).
    """
    from omnipq.training.checkpoint import load_model_for_inference
    from omnipq.training.data import read_validation_scans
    from omnipq.training.predict import evaluate_model

    if not config.data.val:
        return {}
    # The same selection and presampling as the local mode, so Ray and local runs compare.
    scans, _ = read_validation_scans(config.data)
    weights = "teacher" if has_teacher(config.semi.method) else "student"
    with checkpoint.as_directory() as folder:
        model, _ = load_model_for_inference(Path(folder) / CHECKPOINT_FILE, "cpu", weights)
    result = evaluate_model(model, scans, config.model, config.eval)
    return {"weights": weights, **result.as_dict()}


def check_inputs(config: JobConfig, evaluate: bool = True) -> ScanPools:
    """The job's pools, and its val folder read when the run is evaluated: a missing
    folder, a pool without labelled scans or a val folder without one fails here, before
    the cluster does any work, not after hours of training.

    Raises:
        ScanError naming the folder, ValueError for pools that cannot be used together.
    """
    from omnipq.training.data import read_validation_scans

    pools = resolve_pools(config.data, config.semi.method)
    if evaluate and config.data.val:
        read_validation_scans(config.data)  # a val set is small; read again after the fit
    return pools


def run_training(
    config: JobConfig,
    evaluate: bool = True,
    on_ledger: Callable[[object], None] | None = None,
    materialize: bool = False,
    pools: ScanPools | None = None,
) -> RunSummary:
    """Fit the job on the connected Ray cluster (``ray.init`` must have run) and summarise it.

    Args:
        evaluate: score the last checkpoint on ``data.val`` in the driver.
        on_ledger: called with the run's :class:`RunLedger` handle before training starts
            (to watch progress, e.g. from a test or a notebook).
        materialize: preprocess every epoch of the pools into the object store before
            training (small pools only): the steps then run without data tasks beside them,
            which is how the benchmark isolates the cost of distribution.
        pools: what :func:`check_inputs` returned for this job, if the caller ran it
            already (the pools are not listed twice).
    """
    if pools is None:
        pools = check_inputs(config, evaluate)
    # On the driver's node, whose loss ends the job anyway: placed elsewhere, the loss of a
    # worker node would take the ledger with it and fail every later restart.
    ledger = RunLedger.options(
        name=f"omnipq-ledger-{config.run.name}-{uuid.uuid4().hex[:8]}",
        scheduling_strategy=NodeAffinitySchedulingStrategy(
            ray.get_runtime_context().get_node_id(), soft=False
        ),
    ).remote()
    if on_ledger is not None:
        on_ledger(ledger)
    names = [LABELLED] + ([UNLABELLED] if pools.unlabelled else [])
    ranks = range(config.ray.num_workers)
    if materialize:  # from the start of the order: the benchmark runs fresh names only
        datasets = {
            rank_dataset_name(n, r): pool_dataset(config, pools, n, r, ledger).materialize()
            for n in names
            for r in ranks
        }
    else:
        path, filesystem = storage_for(config)
        storage = path if filesystem is None else config.ray.storage_path
        datasets = {
            rank_dataset_name(n, r): PositionedDataset(config, pools, n, r, ledger, storage)
            for n in names
            for r in ranks
        }
    trainer = build_trainer(config, ledger, datasets)
    started = time.perf_counter()
    result = trainer.fit()
    seconds = time.perf_counter() - started
    metrics = dict(result.metrics or {})
    ledger_summary = ray.get(ledger.summary.remote())
    if ledger_summary.diverged:
        from omnipq.training.step import DivergedError

        ray.kill(ledger)
        raise DivergedError(ledger_summary.diverged)
    checkpoint = result.checkpoint
    eval_result = {}
    if evaluate and checkpoint:
        from omnipq.training.data import NoValidationScans

        try:
            eval_result = evaluate_checkpoint(config, checkpoint)
        # The val folder was listed before training, and can have gone bad since: the run's
        # summary (its ledger, its checkpoint) is kept, and says why it has no score.
        except (NoValidationScans, OSError) as error:
            log.error("evaluation on %s failed: %s", config.data.val, error)
            eval_result = {"error": str(error)}
    summary = RunSummary(
        name=config.run.name,
        steps=int(metrics.get("step", 0)),
        metrics=metrics,
        checkpoint=_checkpoint_uri(config, checkpoint),
        ledger=ledger_summary,
        gmf_mode=str(metrics.get("gmf_mode", "none")),
        num_labelled_files=len(pools.labelled),
        num_unlabelled_files=len(pools.unlabelled),
        seconds=seconds,
        eval=eval_result,
    )
    ray.kill(ledger)
    return summary


def _checkpoint_uri(config: JobConfig, checkpoint) -> str:
    """The checkpoint's location as a user passes it: Train gives S3 paths without a scheme."""
    if checkpoint is None:
        return ""
    storage = config.ray.storage_path
    if "://" in storage and "://" not in checkpoint.path:
        return f"{storage.split('://', 1)[0]}://{checkpoint.path.lstrip('/')}"
    return checkpoint.path


def write_summary(summary: RunSummary, config: JobConfig) -> Path:
    """``<run_dir>/summary.json`` (with the job config beside the results)."""
    path = config.run_dir / "summary.json"
    summary_json = json.dumps({**summary.as_dict(), "config": config_to_dict(config)}, indent=2)
    write_text_atomically(path, summary_json)
    return path
