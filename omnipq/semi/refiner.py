"""The pseudo-label refinement interface between the training step and GMF.

The training step submits one :class:`RefineRequest` per unlabelled scene (the teacher quad
chosen by :func:`omnipq.semi.gmf.select_quad_to_refine`, in the scan's own frame) and reads
refined quads back from a :class:`PseudoLabelBank`. :class:`InProcessRefiner` computes on
submit (the paper's synchronous behaviour), a step's requests in one batched fit
(:func:`refine_requests`); the Ray actor pool in ``omnipq.distributed.gmf_pool`` implements
the same :class:`PseudoLabelRefiner` protocol and calls :func:`refine_request`, which gives
the same refit from the same generator. Everything crossing this boundary is numpy.
:class:`ScheduledRefiner` wraps either and hands each refit over a fixed number of steps
after it was asked for, so that when a label enters the bank does not depend on timing.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from omnipq.config import SemiConfig
from omnipq.seeds import derived_seed, scan_key
from omnipq.semi.gmf import refine_walls_iteratively


@dataclass(frozen=True)
class RefineRequest:
    """One teacher quad to refine.

    Fields:
        scan_id: the unlabelled scan.
        teacher_step: the training step whose teacher predicted ``quad``.
        quad: (8,) ``[c, n, w, h]`` in the scan's own (untransformed) frame.
        points: (N, 3) the scan's points, same frame.
        normals: (N, 3) unit point normals.
    """

    scan_id: str
    teacher_step: int
    quad: np.ndarray
    points: np.ndarray
    normals: np.ndarray


@dataclass(frozen=True)
class RefinedQuad:
    """The GMF result for one request.

    Fields:
        scan_id, teacher_step: copied from the request.
        quad: (8,) float32 refined quad y_TR in the scan's own frame, or None when the
            refinement was not valid (too few kept points or a degenerate mixture fit): no
            pseudo-label for this request.
        num_kept: points the filter kept.
        seconds: wall time of the refinement (of its batch, when refit with others).
        teacher_quad: (8,) float32 the request's teacher quad y_T, same frame: Eq. (10)
            matches the student to it, not to y_TR.
    """

    scan_id: str
    teacher_step: int
    quad: np.ndarray | None
    num_kept: int
    seconds: float
    teacher_quad: np.ndarray


def refine_request(
    request: RefineRequest, config: SemiConfig, generator: torch.Generator | None = None
) -> RefinedQuad:
    """Refit one request's teacher quad (CPU, float64 fit): ``config.gmf_refit_steps`` GMF
    steps on the quad grown by ``config.gmf_reach`` (1 and 0: the paper's single refit,
    :func:`omnipq.semi.gmf.refine_quads`)."""
    return _refine_together([request], config, generator)[0]


def refine_requests(
    requests: Sequence[RefineRequest],
    config: SemiConfig,
    generator: torch.Generator | None = None,
) -> list[RefinedQuad]:
    """:func:`refine_request` of each request in order, from one ``generator``, with the
    requests that can share a batched fit refit together: runs of consecutive requests with
    the same number of points (one training step's scenes all have ``model.num_points``).

    The results are bit for bit those of the one-by-one loop: each row of the mixture fit
    iterates on its own, and the K_s size quantiles are drawn row after row, as the loop
    draws them. That holds for one refit step only; with ``gmf_refit_steps`` > 1 the loop
    draws all of one request's steps before the next request's, so each request is refit
    alone. ``seconds`` of each result is its batch's wall time (how long it waited).
    """
    results: list[RefinedQuad] = []
    start = 0
    while start < len(requests):
        end = start + 1
        if config.gmf_refit_steps == 1:
            size = np.shape(requests[start].points)[0]
            while end < len(requests) and np.shape(requests[end].points)[0] == size:
                end += 1
        results.extend(_refine_together(requests[start:end], config, generator))
        start = end
    return results


def _refine_together(
    requests: Sequence[RefineRequest], config: SemiConfig, generator: torch.Generator | None
) -> list[RefinedQuad]:
    """One batched refit of requests whose scans have the same number of points."""
    start = time.perf_counter()

    def stacked(field: str) -> torch.Tensor:  # (M, ...) float32
        return torch.from_numpy(
            np.stack([np.asarray(getattr(r, field), dtype=np.float32) for r in requests])
        )

    refinement = refine_walls_iteratively(
        stacked("points"),  # (M, N, 3)
        stacked("normals"),
        stacked("quad"),  # (M, 8)
        config,
        config.gmf_refit_steps,
        config.gmf_reach,
        generator,
    )
    seconds = time.perf_counter() - start
    return [
        RefinedQuad(
            scan_id=r.scan_id,
            teacher_step=r.teacher_step,
            quad=refinement.quads[i].numpy().astype(np.float32) if refinement.valid[i] else None,
            num_kept=int(refinement.num_kept[i]),
            seconds=seconds,
            teacher_quad=np.asarray(r.quad, dtype=np.float32),
        )
        for i, r in enumerate(requests)
    ]


def request_generator(seed: int, request: RefineRequest) -> torch.Generator:
    """A CPU generator that is a pure function of ``seed``, the request's scan and its
    teacher step: refits computed from it are the same in any process, order or retry.

    The asynchronous actor pool draws each refit from it; the synchronous refiner keeps one
    generator for the whole run (its state is checkpointed instead)."""
    key = derived_seed(seed, request.teacher_step, scan_key(request.scan_id))
    return torch.Generator().manual_seed(key)


@runtime_checkable
class PseudoLabelRefiner(Protocol):
    """Where refinement requests go and results come back from."""

    def submit(self, requests: list[RefineRequest]) -> int:
        """Queue requests (may compute them right away); returns how many were taken: the
        first ones (the rest were dropped: the queue was full)."""
        ...

    def poll(self, timeout_s: float = 0.0) -> list[RefinedQuad]:
        """Results finished since the last poll, waiting at most ``timeout_s`` for the first."""
        ...

    @property
    def queue_depth(self) -> int:
        """Requests submitted and not yet finished."""
        ...

    def take_latencies(self) -> list[float]:
        """Submit-to-result seconds of each refit finished since the last call."""
        ...

    def close(self) -> None: ...


class InProcessRefiner:
    """Computes each request synchronously in :meth:`submit` (the local, paper-faithful mode)."""

    def __init__(self, config: SemiConfig, seed: int = 0):
        self.config = config
        self._generator = torch.Generator().manual_seed(seed)
        self._done: list[RefinedQuad] = []
        self._latencies: list[float] = []
        self._closed = False

    def submit(self, requests: list[RefineRequest]) -> int:
        if self._closed:
            raise RuntimeError("InProcessRefiner is closed")
        done = refine_requests(requests, self.config, self._generator)
        self._done.extend(done)
        self._latencies.extend(r.seconds for r in done)
        return len(done)

    def poll(self, timeout_s: float = 0.0) -> list[RefinedQuad]:
        done, self._done = self._done, []
        return done

    def generator_state(self) -> torch.Tensor:
        """The state of the refits' random draws (the K_s size quantiles), for a checkpoint:
        a run resumed with it refits exactly as the uninterrupted run would have."""
        return self._generator.get_state()

    def restore_generator(self, state: torch.Tensor) -> None:
        self._generator.set_state(state)

    @property
    def queue_depth(self) -> int:
        return 0  # nothing is ever pending: submit finished the work

    def take_latencies(self) -> list[float]:
        latencies, self._latencies = self._latencies, []
        return latencies

    def close(self) -> None:
        self._closed = True
        self._done = []


RefitKey = tuple[int, str]  # (teacher step, scan id): the order refits are handed over in

# The checkpoint keys of GMF's label state, in the local mode and (one entry per rank) in Ray:
# PseudoLabelBank.state() and ScheduledRefiner.pending_state().
BANK_CHECKPOINT_KEY = "gmf_bank"
PENDING_CHECKPOINT_KEY = "gmf_pending"

# How long ScheduledRefiner waits in one poll of its inner refiner for a refit that is due.
SCHEDULED_POLL_S = 0.05


def refit_key(item: RefineRequest | RefinedQuad) -> RefitKey:
    return (item.teacher_step, item.scan_id)


def refined_record(result: RefinedQuad) -> dict:
    """``result`` as tensors and primitives, for a checkpoint read with ``weights_only``."""
    return {
        "scan_id": result.scan_id,
        "teacher_step": int(result.teacher_step),
        "quad": None if result.quad is None else torch.from_numpy(np.array(result.quad)),
        "num_kept": int(result.num_kept),
        "seconds": float(result.seconds),
        "teacher_quad": torch.from_numpy(np.array(result.teacher_quad)),
    }


def refined_from_record(record: dict) -> RefinedQuad:
    """The inverse of :func:`refined_record`."""
    quad = record["quad"]
    return RefinedQuad(
        scan_id=str(record["scan_id"]),
        teacher_step=int(record["teacher_step"]),
        quad=None if quad is None else quad.numpy().astype(np.float32),
        num_kept=int(record["num_kept"]),
        seconds=float(record["seconds"]),
        teacher_quad=record["teacher_quad"].numpy().astype(np.float32),
    )


class ScheduledRefiner:
    """Hands each refit over exactly ``lag`` steps after the step that asked for it.

    An asynchronous pool returns refits whenever its actors finish, so the step at which a
    label enters the bank, and with it every later weight, depends on timing. This wrapper
    holds the refits that come back early and, at their due step, waits (at most
    ``timeout_s``) for the ones that are late: the bank then changes at the same steps in
    every run, while the refits of the last ``lag`` steps still overlap with training.
    Only a refit that never comes back (timed out, or failed on every actor it was tried
    on) makes a run depend on timing; it is lost at its due step and counted. For the same
    reason a submit that would overfill the inner refiner's queue first waits for room
    (a full pool drops requests, and which ones depends on how many happened to be back).

    :meth:`pending_state` and :meth:`restore_pending` carry the refits in flight across a
    checkpoint, so a restored run hands over what the uninterrupted one would have.

    Args:
        inner: the refiner that computes (``GmfActorPool`` or ``InProcessRefiner``).
        lag: steps from a request to its hand-over, >= 1 (``semi.gmf_delivery_lag``).
        timeout_s: the longest wait for a due refit (the pool's ``ray.gmf_timeout_s``).
        capacity: the inner refiner's queue size (``ray.gmf_queue_size``); None: unbounded.
    """

    def __init__(
        self,
        inner: PseudoLabelRefiner,
        lag: int,
        timeout_s: float,
        capacity: int | None = None,
    ):
        if lag < 1:
            raise ValueError(f"ScheduledRefiner needs a lag of at least 1 step, got {lag}")
        self.inner = inner
        self.lag = lag
        self.timeout_s = timeout_s
        self.capacity = capacity
        self._expected: set[RefitKey] = set()  # taken by the inner refiner, not back yet
        self._held: dict[RefitKey, RefinedQuad] = {}  # back, not yet due

    def submit(self, requests: Sequence[RefineRequest]) -> int:
        """Queue ``requests`` once the inner queue has room for them; returns how many were
        taken (fewer only when more than ``capacity`` come at once)."""
        if self.capacity is not None and requests:
            room = max(0, self.capacity - len(requests))
            self._wait_until(lambda: self.inner.queue_depth <= room)
        taken = self.inner.submit(list(requests))
        self._expected.update(refit_key(r) for r in requests[:taken])
        return taken

    def deliver(self, step: int) -> tuple[list[RefinedQuad], int]:
        """The refits due at ``step`` (asked for at ``step - lag`` or before), in (teacher
        step, scan) order, and how many due ones were lost (never came back)."""
        due = {key for key in self._expected if key[0] + self.lag <= step}
        lost = self._wait_for(due)
        self._expected -= lost
        keys = sorted(key for key in self._held if key[0] + self.lag <= step)
        return [self._held.pop(key) for key in keys], len(lost)

    def _wait_for(self, keys: set[RefitKey]) -> set[RefitKey]:
        """Take in what the inner refiner has finished, waiting while any of ``keys`` is out;
        returns the ones still out."""
        self._wait_until(lambda: not keys & self._expected)
        return keys & self._expected

    def _wait_until(self, done: Callable[[], bool]) -> None:
        """Take in what the inner refiner has finished, then go on polling it until
        ``done()`` or ``timeout_s`` has passed."""
        self._take(self.inner.poll(0.0))
        deadline = time.monotonic() + self.timeout_s
        while not done() and time.monotonic() < deadline:
            wait = min(SCHEDULED_POLL_S, max(0.0, deadline - time.monotonic()))
            self._take(self.inner.poll(wait))

    def _take(self, results: Iterable[RefinedQuad]) -> None:
        for result in results:
            key = refit_key(result)
            if key in self._expected:  # one declared lost and back late is left out
                self._expected.discard(key)
                self._held[key] = result

    def pending_state(self) -> list[dict]:
        """The refits taken and not yet handed over, as checkpoint records: waits for the
        ones in flight, since an actor's work does not survive a restore but its result must
        (one still out after ``timeout_s`` is left out, as its due step would lose it)."""
        self._wait_for(set(self._expected))
        return [refined_record(self._held[key]) for key in sorted(self._held)]

    def restore_pending(self, records: Iterable[dict]) -> None:
        """Hold the refits of a checkpoint's :meth:`pending_state` until they are due."""
        for result in map(refined_from_record, records):
            self._held[refit_key(result)] = result

    @property
    def queue_depth(self) -> int:
        return self.inner.queue_depth

    @property
    def stats(self):
        """The inner refiner's counters (the actor pool's ``GmfPoolStats``)."""
        return getattr(self.inner, "stats", None)

    def take_latencies(self) -> list[float]:
        return self.inner.take_latencies()

    def close(self) -> None:
        self.inner.close()
        self._expected.clear()
        self._held.clear()


class PseudoLabelBank:
    """The newest valid refined quad per scan.

    Results can arrive out of order from a pool; one from an older teacher never replaces a
    newer one, and an invalid result (``quad is None``) never erases a valid label.
    """

    def __init__(self) -> None:
        self._labels: dict[str, RefinedQuad] = {}

    def update(self, results: Iterable[RefinedQuad]) -> int:
        """Store the results; returns how many labels were added or replaced."""
        changed = 0
        for result in results:
            if result.quad is None:
                continue
            current = self._labels.get(result.scan_id)
            if current is None or result.teacher_step >= current.teacher_step:
                self._labels[result.scan_id] = result
                changed += 1
        return changed

    def lookup(self, scan_id: str, min_teacher_step: int | None = None) -> RefinedQuad | None:
        """The label for ``scan_id``; None if absent or older than ``min_teacher_step``."""
        label = self._labels.get(scan_id)
        if label is None or (
            min_teacher_step is not None and label.teacher_step < min_teacher_step
        ):
            return None
        return label

    def __len__(self) -> int:
        return len(self._labels)

    def state(self) -> list[dict]:
        """Every label as a checkpoint record (scan order): in asynchronous mode the labels a
        student uses come from earlier steps, so a restored run needs them back."""
        return [refined_record(self._labels[scan_id]) for scan_id in sorted(self._labels)]

    def restore(self, records: Iterable[dict]) -> None:
        """Replace the labels with those of a checkpoint's :meth:`state`."""
        self._labels = {}
        self.update(map(refined_from_record, records))

    def digest(self) -> str:
        """A hash of which label (scan, teacher step) the bank holds for each scan."""
        keys = sorted((scan_id, r.teacher_step) for scan_id, r in self._labels.items())
        return hashlib.sha256(repr(keys).encode()).hexdigest()[:16]

    def __contains__(self, scan_id: object) -> bool:
        return scan_id in self._labels
