"""Gamma Mixture Filtering (Sec. III-B) on a pool of CPU Ray actors.

:class:`GmfActorPool` implements the ``PseudoLabelRefiner`` protocol of
``omnipq.semi.refiner`` (``submit``, ``poll``, ``queue_depth``, ``close``), so the
train step uses it exactly like the synchronous ``InProcessRefiner``. Each
actor calls the pure ``refine_request``; the pool only schedules:

- bounded: at most ``gmf_queue_size`` requests in flight; a request that does
  not fit is dropped and counted (the step goes on without that pseudo-label);
- timed out: a request older than ``gmf_timeout_s`` is abandoned and counted;
- fault tolerant: when an actor dies its requests are resubmitted to another
  actor (a replacement actor is started so the pool keeps its size);
- reproducible per refit: a request's random draws (the K_s size quantiles) come from
  ``request_generator(seed, request)``, so its refined quad does not depend on which actor
  computes it, in which order, after how many retries, or whether the run was restored.
  When a result arrives, and so the step that first uses it, still depends on timing.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import ray
from ray.exceptions import GetTimeoutError, RayActorError

from omnipq.config import RayConfig, SemiConfig

log = logging.getLogger(__name__)

MAX_ATTEMPTS = 3  # one request survives two actor deaths


@ray.remote(max_restarts=0)
class GmfActor:
    """Holds the GMF config and the pool's seed; refits one quad per call."""

    def __init__(self, config: SemiConfig, seed: int):
        self.config = config
        self.seed = seed

    def refine(self, request):
        from omnipq.semi.refiner import refine_request, request_generator

        return refine_request(request, self.config, request_generator(self.seed, request))

    def pid(self) -> int:
        import os

        return os.getpid()


@dataclass
class GmfPoolStats:
    """Counters of one pool (plain numbers, for the run summary and the sinks)."""

    submitted: int = 0
    completed: int = 0
    dropped_queue_full: int = 0
    timed_out: int = 0
    retried: int = 0
    actor_deaths: int = 0
    failed: int = 0  # refine_request raised, or a request outlived MAX_ATTEMPTS
    latency_sum_s: float = 0.0

    @property
    def mean_latency_s(self) -> float:
        return self.latency_sum_s / self.completed if self.completed else 0.0

    def as_dict(self) -> dict:
        out = asdict(self)
        out["mean_latency_s"] = self.mean_latency_s
        return out


@dataclass
class _InFlight:
    request: object
    actor_index: int
    actor: object  # the handle it was sent to: a slot's replacement is not the dead actor
    submitted_at: float
    attempts: int


class GmfActorPool:
    """The asynchronous ``PseudoLabelRefiner``: requests go to ``num_actors`` actors.

    Args:
        config: the GMF hyper-parameters handed to ``refine_request``.
        ray_config: ``num_gmf_actors``, ``cpus_per_gmf_actor``, ``gmf_queue_size``,
            ``gmf_timeout_s``.
        seed: a request's draws come from ``request_generator(seed, request)``; give every
            rank's pool the job's seed, so a refit does not depend on the rank that asked.
    """

    def __init__(self, config: SemiConfig, ray_config: RayConfig, seed: int = 0):
        if ray_config.num_gmf_actors < 1:
            raise ValueError("ray.num_gmf_actors must be >= 1 for the asynchronous pool")
        self.config = config
        self.num_cpus = ray_config.cpus_per_gmf_actor
        self.queue_size = ray_config.gmf_queue_size
        self.timeout_s = ray_config.gmf_timeout_s
        self.seed = seed
        self.actors = [self._spawn() for _ in range(ray_config.num_gmf_actors)]
        self._in_flight: dict[ray.ObjectRef, _InFlight] = {}
        self.stats = GmfPoolStats()
        self._latencies: list[float] = []

    # -- scheduling

    def _spawn(self):
        return GmfActor.options(num_cpus=self.num_cpus).remote(self.config, self.seed)

    def _least_loaded(self, exclude: int | None = None) -> int:
        load = [0] * len(self.actors)
        for item in self._in_flight.values():
            load[item.actor_index] += 1
        order = sorted(range(len(self.actors)), key=lambda i: (i == exclude, load[i]))
        return order[0]

    def _dispatch(self, request, attempts: int, submitted_at: float, exclude: int | None = None):
        index = self._least_loaded(exclude)
        ref = self.actors[index].refine.remote(request)
        self._in_flight[ref] = _InFlight(request, index, self.actors[index], submitted_at, attempts)

    def submit(self, requests: Sequence) -> int:
        """Queue refits; returns how many were accepted (the rest are dropped and counted)."""
        accepted = 0
        for request in requests:
            if len(self._in_flight) >= self.queue_size:
                self.stats.dropped_queue_full += 1
                continue
            self._dispatch(request, attempts=1, submitted_at=time.monotonic())
            self.stats.submitted += 1
            accepted += 1
        return accepted

    def _replace_dead(self, item: _InFlight) -> None:
        """Start a replacement for the actor ``item`` was sent to, once per dead actor: its
        other requests fail in this poll or a later one, after the slot was refilled."""
        if self.actors[item.actor_index] is not item.actor:
            return
        self.stats.actor_deaths += 1
        log.warning("GMF actor %d died; starting a replacement", item.actor_index)
        # An actor only unreachable for a while (ActorUnavailableError) would live on beside
        # its replacement and keep its CPU: end it for good first.
        with contextlib.suppress(Exception):
            ray.kill(item.actor, no_restart=True)
        self.actors[item.actor_index] = self._spawn()

    def poll(self, timeout_s: float = 0.0) -> list:
        """Finished refits (``RefinedQuad``), waiting at most ``timeout_s`` for the first."""
        results = []
        if not self._in_flight:
            return results
        ready, _ = ray.wait(
            list(self._in_flight), num_returns=len(self._in_flight), timeout=max(0.0, timeout_s)
        )
        for ref in ready:
            item = self._in_flight.pop(ref)
            try:
                result = ray.get(ref, timeout=1.0)
            except RayActorError:
                self._replace_dead(item)
                self._retry(item)
                continue
            except GetTimeoutError:  # pragma: no cover - ready refs resolve at once
                self._in_flight[ref] = item
                continue
            except Exception as error:  # refine_request raised: that request is lost
                log.warning("GMF refit failed: %s", error)
                self.stats.failed += 1
                continue
            latency = time.monotonic() - item.submitted_at
            self.stats.completed += 1
            self.stats.latency_sum_s += latency
            self._latencies.append(latency)
            results.append(result)
        self._expire()
        return results

    def _retry(self, item: _InFlight) -> None:
        if item.attempts >= MAX_ATTEMPTS:
            self.stats.failed += 1
            return
        self.stats.retried += 1
        self._dispatch(item.request, item.attempts + 1, item.submitted_at, exclude=item.actor_index)

    def _expire(self) -> None:
        now = time.monotonic()
        for ref, item in list(self._in_flight.items()):
            if now - item.submitted_at > self.timeout_s:
                del self._in_flight[ref]
                _cancel_quietly(ref)
                self.stats.timed_out += 1

    @property
    def queue_depth(self) -> int:
        """Requests submitted and not yet returned by ``poll``."""
        return len(self._in_flight)

    def take_latencies(self) -> list[float]:
        """Submit-to-result seconds of each refit ``poll`` returned since the last call."""
        latencies, self._latencies = self._latencies, []
        return latencies

    def actor_pids(self) -> list[int]:
        return ray.get([a.pid.remote() for a in self.actors])

    def close(self) -> None:
        for ref in self._in_flight:
            _cancel_quietly(ref)
        self._in_flight.clear()
        for actor in self.actors:
            ray.kill(actor)
        self.actors = []


def _cancel_quietly(ref: ray.ObjectRef) -> None:
    # A running synchronous actor task cannot be interrupted; its result is just ignored.
    try:
        ray.cancel(ref)
    except Exception:  # noqa: BLE001 - cancellation is best effort
        pass
