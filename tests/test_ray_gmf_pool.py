"""The GMF actor pool against the pure refit: same protocol, bounded, fault tolerant."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from omnipq.config import RayConfig, SemiConfig  # noqa: E402
from omnipq.distributed.gmf_pool import GmfActorPool  # noqa: E402
from omnipq.semi.refiner import (  # noqa: E402
    PseudoLabelBank,
    PseudoLabelRefiner,
    RefineRequest,
    refine_request,
    request_generator,
)

pytestmark = [pytest.mark.ray, pytest.mark.slow]

SEMI = SemiConfig(gmf_num_candidates=2000, gmf_min_points=100)
WALL_X = 1.5  # the true wall is the plane x = 1.5, normal +-x


@pytest.fixture(scope="module")
def ray_cluster():
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    ray.init(address="local", num_cpus=4, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def wall_request(scan_id: str, step: int, seed: int) -> RefineRequest:
    """A wall x = WALL_X (noise 1 cm) plus uniform clutter; the teacher quad is 10 cm off."""
    rng = np.random.default_rng(seed)
    n_wall, n_clutter = 3000, 1500
    wall = np.stack(
        [
            WALL_X + rng.normal(0, 0.01, n_wall),
            rng.uniform(-2, 2, n_wall),
            rng.uniform(0, 2.5, n_wall),
        ],
        1,
    )
    clutter = rng.uniform([-1.5, -2, 0], [1.0, 2, 2.5], (n_clutter, 3))
    clutter_n = rng.normal(size=(n_clutter, 3))
    clutter_n /= np.linalg.norm(clutter_n, axis=1, keepdims=True)
    normals = np.concatenate([np.tile([1.0, 0, 0], (n_wall, 1)), clutter_n])
    quad = np.array([WALL_X + 0.1, 0.0, 1.25, 1.0, 0.0, 0.0, 4.0, 2.5], np.float32)
    return RefineRequest(
        scan_id,
        step,
        quad,
        np.concatenate([wall, clutter]).astype(np.float32),
        normals.astype(np.float32),
    )


def drain(pool: GmfActorPool, expected: int, deadline_s: float = 120.0) -> list:
    results, end = [], time.monotonic() + deadline_s
    while len(results) < expected and pool.queue_depth and time.monotonic() < end:
        results += pool.poll(1.0)
    return results


def in_process_quads(requests: list[RefineRequest], seed: int) -> dict[str, np.ndarray]:
    """The pure refit of each request with its own keyed draws, in this process."""
    return {r.scan_id: refine_request(r, SEMI, request_generator(seed, r)).quad for r in requests}


def assert_same_refits(results: list, expected: dict[str, np.ndarray]) -> None:
    assert sorted(r.scan_id for r in results) == sorted(expected)
    for result in results:
        np.testing.assert_array_equal(result.quad, expected[result.scan_id])


def test_pool_refines_like_the_closed_form_wall(ray_cluster):
    config = RayConfig(
        num_gmf_actors=2, cpus_per_gmf_actor=0.5, gmf_queue_size=8, gmf_timeout_s=120
    )
    pool = GmfActorPool(SEMI, config, seed=0)
    assert isinstance(pool, PseudoLabelRefiner)
    requests = [wall_request(f"scan{i}", 7, seed=i) for i in range(4)]
    assert pool.submit(requests) == 4
    results = drain(pool, 4)
    latencies = pool.take_latencies()
    pool.close()
    # Each refit's submit-to-result time is handed to the metrics once.
    assert len(latencies) == 4 and all(t > 0 for t in latencies) and pool.take_latencies() == []
    assert sum(latencies) == pytest.approx(pool.stats.latency_sum_s)
    assert sorted((r.scan_id, r.teacher_step) for r in results) == [
        (f"scan{i}", 7) for i in range(4)
    ]
    for result in results:
        assert result.quad is not None
        # The refit moved the centre onto the true plane (it started 10 cm off).
        assert abs(result.quad[0] - WALL_X) < 0.05
        assert abs(abs(result.quad[3]) - 1.0) < 1e-3
    bank = PseudoLabelBank()
    assert bank.update(results) == 4
    assert pool.stats.completed == 4 and pool.stats.mean_latency_s > 0
    # Bit for bit the in-process refits: which actor computed a request does not matter.
    assert_same_refits(results, in_process_quads(requests, seed=0))


def test_a_refit_does_not_depend_on_the_pool_size_or_order(ray_cluster):
    requests = [wall_request(f"o{i}", 5 + i, seed=20 + i) for i in range(3)]
    config = RayConfig(
        num_gmf_actors=1, cpus_per_gmf_actor=0.5, gmf_queue_size=8, gmf_timeout_s=120
    )
    pool = GmfActorPool(SEMI, config, seed=2)
    pool.submit(requests[::-1])
    results = drain(pool, 3)
    pool.close()
    expected = in_process_quads(requests, seed=2)
    assert_same_refits(results, expected)
    # The seed does move the draws (the test above would not notice a constant generator).
    other = in_process_quads(requests, seed=3)
    assert all(not np.array_equal(other[k], expected[k]) for k in expected)


def test_queue_bound_drops_and_counts(ray_cluster):
    config = RayConfig(
        num_gmf_actors=1, cpus_per_gmf_actor=0.5, gmf_queue_size=2, gmf_timeout_s=120
    )
    pool = GmfActorPool(SEMI, config, seed=0)
    accepted = pool.submit([wall_request(f"s{i}", 0, seed=i) for i in range(5)])
    assert accepted == 2 and pool.queue_depth == 2
    assert pool.stats.dropped_queue_full == 3
    assert len(drain(pool, 2)) == 2
    pool.close()


def test_timeout_abandons_and_counts(ray_cluster):
    config = RayConfig(
        num_gmf_actors=1, cpus_per_gmf_actor=0.5, gmf_queue_size=4, gmf_timeout_s=0.01
    )
    pool = GmfActorPool(SEMI, config, seed=0)
    pool.submit([wall_request("late", 0, seed=0)])
    time.sleep(0.05)
    results = pool.poll(0.0)
    assert results == [] and pool.queue_depth == 0 and pool.stats.timed_out == 1
    pool.close()


def test_killed_actor_work_is_retried_on_another(ray_cluster):
    config = RayConfig(
        num_gmf_actors=2, cpus_per_gmf_actor=0.5, gmf_queue_size=8, gmf_timeout_s=120
    )
    pool = GmfActorPool(SEMI, config, seed=0)
    requests = [wall_request(f"k{i}", 3, seed=10 + i) for i in range(4)]
    pool.submit(requests)
    ray.kill(pool.actors[0], no_restart=True)
    results = drain(pool, 4)
    stats = pool.stats
    pool.close()
    assert sorted(r.scan_id for r in results) == [f"k{i}" for i in range(4)]
    # One actor died: one replacement, however many of its requests fail (and in which poll).
    assert stats.actor_deaths == 1 and stats.retried >= 1
    assert all(r.quad is not None and abs(r.quad[0] - WALL_X) < 0.05 for r in results)
    # A retried request refits exactly as it would have on the actor that died.
    assert_same_refits(results, in_process_quads(requests, seed=0))


def test_a_schedule_hands_each_refit_over_lag_steps_after_its_request(ray_cluster, tmp_path):
    import torch

    from omnipq.semi.refiner import ScheduledRefiner

    config = RayConfig(
        num_gmf_actors=2, cpus_per_gmf_actor=0.5, gmf_queue_size=8, gmf_timeout_s=120
    )
    scheduled = ScheduledRefiner(GmfActorPool(SEMI, config, seed=4), lag=2, timeout_s=120)
    requests = {
        s: [wall_request(f"d{s}{i}", s, seed=30 + 2 * s + i) for i in range(2)] for s in range(4)
    }
    handed = {}
    for step in range(4):
        assert scheduled.submit(requests[step]) == 2
        handed[step], lost = scheduled.deliver(step)
        assert lost == 0
    # Whenever the actors finished, step s got step s - 2's refits, in scan order, exactly
    # as the pure refit computes them.
    assert [[r.scan_id for r in handed[s]] for s in range(4)] == [
        [],
        [],
        ["d00", "d01"],
        ["d10", "d11"],
    ]
    assert_same_refits(handed[2] + handed[3], in_process_quads(requests[0] + requests[1], seed=4))

    # A checkpoint of the refits in flight (steps 2 and 3), read back weights-only in a
    # fresh schedule over a fresh pool, hands them over at the uninterrupted run's steps.
    path = tmp_path / "pending.pt"
    torch.save({"pending": scheduled.pending_state()}, path)
    scheduled.close()
    restored = ScheduledRefiner(GmfActorPool(SEMI, config, seed=4), lag=2, timeout_s=120)
    restored.restore_pending(torch.load(path, weights_only=True)["pending"])
    for step, due in ((4, requests[2]), (5, requests[3])):
        results, lost = restored.deliver(step)
        assert lost == 0
        assert_same_refits(results, in_process_quads(due, seed=4))
    assert restored.deliver(6) == ([], 0)
    restored.close()


def test_a_schedule_waits_for_room_rather_than_let_a_full_pool_drop(ray_cluster):
    from omnipq.semi.refiner import ScheduledRefiner

    # Two refits a step, three steps in flight, a queue of two: the pool alone would drop
    # whichever requests came while the earlier ones were out.
    config = RayConfig(
        num_gmf_actors=1, cpus_per_gmf_actor=0.5, gmf_queue_size=2, gmf_timeout_s=120
    )
    pool = GmfActorPool(SEMI, config, seed=0)
    scheduled = ScheduledRefiner(pool, lag=3, timeout_s=120, capacity=2)
    for step in range(3):
        assert scheduled.submit([wall_request(f"r{step}{i}", step, seed=i) for i in range(2)]) == 2
        assert scheduled.deliver(step) == ([], 0)
    handed = [scheduled.deliver(step) for step in range(3, 6)]
    assert [[r.scan_id for r in results] for results, _ in handed] == [
        [f"r{s}0", f"r{s}1"] for s in range(3)
    ]
    assert pool.stats.dropped_queue_full == 0 and all(lost == 0 for _, lost in handed)
    scheduled.close()


def test_a_scheduled_refit_that_never_comes_back_is_lost_and_counted(ray_cluster):
    from omnipq.semi.refiner import ScheduledRefiner

    # The pool abandons every request at once, as it would one stuck on a dead node.
    config = RayConfig(
        num_gmf_actors=1, cpus_per_gmf_actor=0.5, gmf_queue_size=4, gmf_timeout_s=0.0
    )
    scheduled = ScheduledRefiner(GmfActorPool(SEMI, config, seed=0), lag=1, timeout_s=0.5)
    scheduled.submit([wall_request("gone", 0, seed=0)])
    assert scheduled.deliver(0) == ([], 0)  # not due yet
    assert scheduled.deliver(1) == ([], 1)  # due, and out past the wait: lost
    assert scheduled.deliver(2) == ([], 0)  # counted once
    scheduled.close()
