"""The distributed service end to end on real Ray (loopback): data streaming past the
object store, a two-node fit with identical teachers, resume, reruns that repeat the run
bit for bit (refits in the step, or on the actor pool on a schedule), and a killed worker
whose restored run ends where the uninterrupted one does."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")

from omnipq.config import load_job  # noqa: E402
from omnipq.data.synth import ensure_synthetic_data  # noqa: E402

pytestmark = [pytest.mark.ray, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "jobs" / "smoke.toml"


def smoke_config(tmp: Path, name: str, *overrides: str):
    """jobs/smoke.toml with its data and outputs under ``tmp`` (data generated once)."""
    config, specs = load_job(
        str(SMOKE),
        [
            f'run.name="{name}"',
            f'run.out_dir="{tmp / "runs"}"',
            f'data.train="{tmp / "data" / "train"}"',
            f'data.val="{tmp / "data" / "val"}"',
            # Small fractions: two 1-CPU nodes hold 2 workers, 2 GMF actors and data tasks.
            "ray.cpus_per_data_task=0.1",
            "ray.cpus_per_gmf_actor=0.1",
            *overrides,
        ],
    )
    ensure_synthetic_data(config.data, specs)
    return config


def evaluate_like_cli(checkpoint: Path, data: str) -> dict:
    """`omnipq eval --checkpoint CHECKPOINT --data DATA`, its counts and F1."""
    import argparse
    import contextlib
    import io

    from omnipq.training.predict import run_eval

    printed = io.StringIO()
    args = argparse.Namespace(
        checkpoint=str(checkpoint), data=data, score_threshold=None, nms_iou=None, weights="auto"
    )
    with contextlib.redirect_stdout(printed):
        assert run_eval(args) == 0
    result = json.loads(printed.getvalue().strip().splitlines()[-1])
    return {key: result[key] for key in ("tp", "num_pred", "num_gt", "f1", "weights")}


@pytest.fixture(scope="module")
def two_nodes():
    from ray.cluster_utils import Cluster

    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, log_to_driver=False)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ray-training")


def test_two_node_fit_teacher_identical_and_resume(two_nodes, workdir):
    from omnipq.distributed.trainer import run_training

    # 0.75 CPU per worker on 1-CPU nodes: the placement group cannot pack both on one node.
    config = smoke_config(workdir, "twonode", "ray.cpus_per_worker=0.75")
    summary = run_training(config, evaluate=True)
    m = summary.metrics
    assert summary.steps == config.train.num_steps == m["step"]
    assert summary.gmf_mode == "async-actor-pool"
    assert len(set(m["worker_nodes"])) == 2  # one Train worker per node
    assert m["teacher_identical"] and len(set(m["teacher_digests"])) == 1
    assert m["totals"]["steps"] == 2 * config.train.num_steps  # both ranks, every step
    assert m["totals"]["labelled_scans"] == 2 * config.train.num_steps * config.train.batch_size
    assert m["totals"]["pseudo_labels_requested"] >= m["totals"]["gmf"]["completed"] > 0
    # Every rank's refits reach every rank's bank (a scan goes to either rank next time).
    assert m["bank_identical"] and m["bank_size"] > 0
    ckpt = Path(summary.checkpoint)
    assert (ckpt / "state.pt").is_file()
    history = [json.loads(line) for line in (ckpt / "metrics.jsonl").read_text().splitlines()]
    assert [row["step"] for row in history] == [3, 6]
    assert np.isfinite(m["loss"]) and summary.eval["num_scans"] > 0
    # The driver's score of the reported checkpoint is what `omnipq eval` prints for it.
    assert evaluate_like_cli(ckpt / "state.pt", config.data.val) == {
        key: summary.eval[key] for key in ("tp", "num_pred", "num_gt", "f1", "weights")
    }

    # Same name, more steps: resumes at 6 with the checkpoint's student AND teacher.
    resumed = run_training(
        replace(config, train=replace(config.train, num_steps=8)), evaluate=False
    )
    r = resumed.metrics
    assert r["restored_from_step"] == 6 and resumed.steps == 8
    assert r["restored_teacher_digest"] == history[-1]["teacher_digest"]
    assert r["restored_student_digest"] == history[-1]["student_digest"]
    assert resumed.ledger.steps_redone == 0
    # ... and its datasets read on from step 6's place in the seeded order (no bad file
    # here, so no rank had run ahead of its slots).
    assert {(start.step, start.skip) for start in resumed.ledger.data_starts} == {(6, 0)}


def test_diverged_run_raises_its_reason_once_and_is_not_retried(two_nodes, workdir):
    from omnipq.distributed.trainer import run_training
    from omnipq.training.step import MAX_SKIPPED_STEPS_IN_A_ROW, DivergedError

    # A learning rate of 1e30 without clipping: step 0's update throws the weights to
    # ~1e30, every later forward overflows, and each rank's averaged gradient is NaN. The
    # teacher's NaN quads also reach GMF's actor pool, which must not stop the run first.
    steps = 3 * MAX_SKIPPED_STEPS_IN_A_ROW
    config = smoke_config(
        workdir,
        "diverged",
        "optim.lr=1e30",
        "optim.decoder_lr=1e30",
        "optim.grad_clip=0.0",
        f"train.num_steps={steps}",
        "ray.max_failures=2",
    )
    with pytest.raises(
        DivergedError, match=rf"{MAX_SKIPPED_STEPS_IN_A_ROW} steps in a row"
    ) as raised:
        run_training(config, evaluate=True)
    # The driver's own error, not Train's wrapper of a failed worker group: the workers
    # ended normally, so the run was not retried from a checkpoint (max_failures allows 2).
    assert type(raised.value) is DivergedError
    rows = [
        json.loads(line)
        for path in (Path(config.run.out_dir) / "ray" / config.run.name).rglob("metrics.jsonl")
        for line in path.read_text().splitlines()
    ]
    # Checkpoints were reported while the steps were skipped, and none after the stop.
    assert rows and max(row["step"] for row in rows) <= MAX_SKIPPED_STEPS_IN_A_ROW + 1
    assert any(not np.isfinite(row["loss"]) for row in rows)


# QMT + GMF jobs that repeat bit for bit: refits run in the step (sync), or on the actor
# pool, each handed over two steps after its request (scheduled; the pool's finish in any
# order, so without the schedule the step a label is first used at depends on timing).
MODES = {
    "sync": ("train.num_steps=9", "semi.gmf_async=false"),
    "scheduled": ("train.num_steps=9", "semi.gmf_async=true", "semi.gmf_delivery_lag=2"),
}
GMF_MODES = {"sync": "sync-in-process", "scheduled": "async-actor-pool"}
COMPARED = ("step", "loss", "student_digest", "teacher_digest", "gmf_generator_digest")
COMPARED += ("bank_digest", "pseudo_labels_accepted")


def compared(rows) -> dict[int, tuple]:
    """step -> the compared values of each of these reports (a later one of a step wins)."""
    return {row["step"]: tuple(row[k] for k in COMPARED) for row in rows}


def reported(summary) -> dict[int, tuple]:
    """step -> the compared values of each report in the run's final checkpoint."""
    rows = (Path(summary.checkpoint) / "metrics.jsonl").read_text().splitlines()
    return compared(map(json.loads, rows))


@pytest.fixture(scope="module")
def bad_pool(workdir) -> BadPool:
    """A copy of the smoke pool with two files unreadable from the start: rank 1's first
    labelled visit and rank 0's first unlabelled one (and their later epochs). Those ranks
    run ahead of their slots from step 1 on, before any checkpoint, and more at each epoch
    the bad files come round to them."""
    from omnipq.distributed.data import (
        LABELLED,
        epoch_order,
        passes_for_run,
        pool_slots,
        rank_visits,
        resolve_pools,
    )

    smoke_config(workdir, "bad-pool")  # generates the smoke data
    train = workdir / "bad-pool" / "train"
    shutil.copytree(workdir / "data" / "train", train)
    override = f'data.train="{train}"'
    config = smoke_config(workdir, "bad-pool", *MODES["sync"], override)
    pools = resolve_pools(config.data, config.semi.method)
    visits, bad = {}, set()
    for name, rank in ((LABELLED, 1), ("unlabelled", 0)):
        paths = pools.labelled if name == LABELLED else pools.unlabelled
        for r in range(config.ray.num_workers):
            slots = pool_slots(config, name, r)
            per_step = slots.world * slots.per_rank
            passes = passes_for_run(len(paths), per_step, config.train.num_steps)
            visits[name, r] = rank_visits(epoch_order(paths, passes, config.train.seed), slots)
        bad.add(visits[name, rank][0].path)
    for path in bad:
        Path(path).write_bytes(b"not a scan")
    return BadPool(override, frozenset(bad), visits)


class BadPool(NamedTuple):
    """The job override of :func:`bad_pool`'s folder, its unreadable files, and each
    (pool, rank)'s visits of the seeded order (path and epoch)."""

    override: str
    bad: frozenset
    visits: dict


def skips_at(pool: BadPool, step: int, per_rank: int = 2) -> dict[tuple[str, int], int]:
    """(pool, rank) -> the bad visits a rank had read when it had ``step`` batches of
    ``per_rank`` good ones: counted from its visits alone, independently of the trainer."""
    skips = {}
    for key, visits in pool.visits.items():
        good = [i for i, v in enumerate(visits) if v.path not in pool.bad]
        last = good[step * per_rank - 1]
        skips[key] = sum(v.path in pool.bad for v in visits[: last + 1])
    return skips


@pytest.fixture(scope="module", params=sorted(MODES))
def steady(request, two_nodes, workdir, bad_pool):
    """(mode, the mode's job on the pool with bad files, run once, uninterrupted)."""
    from omnipq.distributed.trainer import run_training

    mode = request.param
    config = smoke_config(workdir, f"steady-{mode}", *MODES[mode], bad_pool.override)
    summary = run_training(config, False)
    first = reported(summary)
    assert sorted(first) == [3, 6, 9] and all(np.isfinite(row[1]) for row in first.values())
    assert first[3][2] != first[9][2]  # the weights moved
    assert summary.metrics["bank_size"] > 0 and summary.gmf_mode == GMF_MODES[mode]
    return mode, summary


def registered_checkpoints(snapshot: Path) -> list:
    """The checkpoints Train's controller has registered in its snapshot file, [] if none.

    The controller rewrites the file in place, not atomically: a read can catch it empty or
    half written, which is not yet a registration (the next poll reads it whole).
    """
    try:
        return json.loads(snapshot.read_text())["checkpoint_results"]
    except (FileNotFoundError, json.JSONDecodeError):
        return []


def test_killed_worker_restores_and_counts_redone_steps(two_nodes, workdir, steady, bad_pool):
    from omnipq.distributed import trainer

    mode, uninterrupted = steady
    config = smoke_config(workdir, f"killed-{mode}", *MODES[mode], bad_pool.override)
    outcome: dict = {}
    handles: list = []

    def fit() -> None:
        try:
            outcome["summary"] = trainer.run_training(config, False, handles.append)
        except BaseException as error:  # reported below, in the test's own thread
            outcome["error"] = error

    thread = threading.Thread(target=fit)
    thread.start()
    while not handles and thread.is_alive():  # a run failing at start must not hang here
        time.sleep(0.1)
    assert handles, f"the run failed before training: {outcome.get('error')!r}"
    ledger = handles[0]
    # A checkpoint is durable once Train's controller registered it (it polls every 2 s):
    # wait for it in the run's snapshot, and for a step after it, then kill rank 1.
    snapshot = config.run_dir.parent / "ray" / config.run.name / "checkpoint_manager_snapshot.json"
    deadline = time.monotonic() + 400
    registered = False
    while time.monotonic() < deadline:
        registered = bool(registered_checkpoints(snapshot))
        if registered and ray.get(ledger.max_step.remote()) >= 4:
            break
        time.sleep(0.2)
    step_at_kill = ray.get(ledger.max_step.remote())
    # Without a registered checkpoint the kill would test a restart from scratch, and fail
    # below for a reason that hides this one (a machine too loaded to reach step 4 in time).
    assert registered and step_at_kill >= 4, (
        f"no checkpoint registered and step 4 reached within 400 s (step {step_at_kill})"
    )
    victim = next(w for w in ray.get(ledger.workers.remote()) if w.rank == 1 and w.attempt == 1)
    os.kill(victim.pid, signal.SIGKILL)
    thread.join(timeout=600)
    assert not thread.is_alive(), "the restarted run did not finish within 600 s of the kill"
    assert "error" not in outcome, f"the run failed: {outcome.get('error')!r}"
    summary = outcome["summary"]
    assert summary.steps == 9 and summary.gmf_mode == GMF_MODES[mode]
    assert summary.ledger.num_attempts == 2
    (restored,) = summary.ledger.restored_from_steps
    assert restored in (3, 6) and restored <= step_at_kill
    assert summary.ledger.steps_redone >= step_at_kill - restored >= 0
    assert summary.metrics["restored_from_step"] == restored
    ckpt = Path(summary.checkpoint)
    history = [json.loads(line) for line in (ckpt / "metrics.jsonl").read_text().splitlines()]
    # First, the run repeats: the first attempt's reports up to the kill are the
    # uninterrupted run's. Each rank read the scans of its own slots of the seeded order, in
    # order, drew the same dropout masks and refit quantiles, and its bank took the same
    # labels at the same steps. (A failure here is not the restore's: runs do not repeat.)
    expected = reported(uninterrupted)
    first_attempt = compared(row for row in history if row["attempt"] == 1)
    assert first_attempt and all(step <= step_at_kill for step in first_attempt)
    assert first_attempt == {step: expected[step] for step in first_attempt}
    # Student AND teacher came from that checkpoint (its report recorded their digests).
    (at_restore,) = [row for row in history if row["step"] == restored and row["attempt"] == 1]
    assert summary.metrics["restored_teacher_digest"] == at_restore["teacher_digest"]
    assert summary.metrics["restored_student_digest"] == at_restore["student_digest"]
    if mode == "sync":
        # ... and so did each rank's refit draws: the restarted refiners hold the generator
        # states the checkpoint's report gathered, which had moved on from their seeds.
        seeded = trainer.generators_digest(
            [
                torch.Generator()
                .manual_seed(config.train.seed + trainer.RANK_SEED_STRIDE * r)
                .get_state()
                for r in range(2)
            ]
        )
        assert at_restore["gmf_generator_digest"] not in ("", seeded)
        restored_generators = summary.metrics["restored_gmf_generator_digest"]
        assert restored_generators == at_restore["gmf_generator_digest"]
    # The restarted group's datasets start at the restored step's data position, each
    # rank past the bad files it had met by then (skipped, their rows dropped), so the
    # redone steps read what they read before.
    assert sorted(Path(p) for p, _ in summary.ledger.bad_files) == sorted(map(Path, bad_pool.bad))
    starts = summary.ledger.data_starts
    half = len(starts) // 2
    assert [(s.step, s.skip) for s in starts[:half]] == [(0, 0)] * half
    skips = skips_at(bad_pool, restored)
    assert {s.dataset: s.skip for s in starts[half:]} == {
        f"{name}-rank{rank}": skip for (name, rank), skip in skips.items()
    }
    assert all(s.step == restored for s in starts[half:]) and max(skips.values()) > 0
    assert summary.metrics["teacher_identical"]
    # Then every rank resumed its own random streams and data slots (and, scheduled, the
    # bank and its refits in flight), so the redone steps and the rest are the uninterrupted
    # run's, bit for bit.
    assert reported(summary) == expected


def test_each_rank_gets_its_own_refit_draws_back(caplog):
    """A restarted rank's refiner draws on from the checkpoint's state of that rank."""
    from omnipq.config import SemiConfig
    from omnipq.distributed import trainer
    from omnipq.semi.refiner import InProcessRefiner

    moved = [torch.Generator().manual_seed(10 + r) for r in range(2)]
    for r, g in enumerate(moved):
        torch.rand(3 + r, generator=g)  # as refits would have drawn before the checkpoint
    states = [g.get_state() for g in moved]
    extra = {trainer.GMF_GENERATORS: states}

    refiner = InProcessRefiner(SemiConfig(), seed=99)
    trainer._restore_generator(refiner, extra, rank=1, world=2)
    assert torch.equal(refiner.generator_state(), states[1])
    assert trainer.generators_digest(states) != trainer.generators_digest(states[::-1])

    # Another world size: rank r's draws do not exist, so the seed's stay (and it says so).
    fresh = InProcessRefiner(SemiConfig(), seed=99)
    seeded = fresh.generator_state()
    trainer._restore_generator(fresh, extra, rank=1, world=3)
    assert torch.equal(fresh.generator_state(), seeded)
    assert "2 GMF generator states for 3 ranks" in caplog.text
