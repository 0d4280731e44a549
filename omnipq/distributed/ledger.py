"""The run ledger: one small Ray actor that outlives worker-group restarts.

Ray Train keeps only metrics reported with a checkpoint, and a crashed worker
group forgets everything else. The ledger keeps what the run summary needs
across restarts: bad files (seen by Ray Data tasks), the highest step each
attempt reached (to count redone steps), worker placement, and restores.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import ray


@dataclass(frozen=True)
class WorkerInfo:
    """Where one Train worker of one attempt ran."""

    attempt: int
    rank: int
    pid: int
    node_id: str


@dataclass(frozen=True)
class DataStart:
    """Where one rank's dataset of one pool started reading, each time a worker group's
    datasets were built: at ``step``'s slots of the seeded order (0: its start), ``skip``
    visits past them (the bad files the rank had met before that checkpoint)."""

    dataset: str
    step: int
    skip: int = 0


@dataclass(frozen=True)
class LedgerSummary:
    """What the ledger saw over the whole run.

    Fields:
        bad_files: ``(path, error)`` of every file skipped (each path once).
        num_attempts: worker groups started (1 + restarts).
        restored_from_steps: the checkpoint step each restart resumed from.
        steps_redone: steps that had been taken before a crash and were taken again
            after resuming from an older checkpoint.
        max_step: the highest step any attempt finished.
        workers: every worker that registered.
        data_starts: every :class:`DataStart` of a worker group's datasets (built at the
            first start and at each restart).
        diverged: why the training stopped on NaN gradients (``DivergedError``), or "".
    """

    bad_files: tuple[tuple[str, str], ...] = ()
    num_attempts: int = 0
    restored_from_steps: tuple[int, ...] = ()
    steps_redone: int = 0
    max_step: int = 0
    workers: tuple[WorkerInfo, ...] = field(default_factory=tuple)
    data_starts: tuple[DataStart, ...] = ()
    diverged: str = ""

    @property
    def num_bad_files(self) -> int:
        return len(self.bad_files)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["num_bad_files"] = self.num_bad_files
        return out


def count_redone_steps(max_step_seen: int, restored_step: int) -> int:
    """Steps finished before a crash that a resume from ``restored_step`` takes again."""
    return max(0, max_step_seen - restored_step)


@ray.remote(num_cpus=0, max_restarts=0)
class RunLedger:
    """Fire-and-forget calls from workers and data tasks; ``summary()`` for the driver."""

    def __init__(self):
        self._bad: dict[str, str] = {}
        self._attempts = 0
        self._restored: list[int] = []
        self._redone = 0
        self._max_step = 0
        self._workers: list[WorkerInfo] = []
        self._data_starts: list[DataStart] = []
        self._diverged = ""

    def record_divergence(self, message: str) -> None:
        self._diverged = message

    def record_bad(self, path: str, error: str) -> None:
        self._bad.setdefault(path, error)

    def start_attempt(self, restored_step: int | None) -> int:
        """Called by rank 0 when a worker group starts; returns the attempt number."""
        self._attempts += 1
        if restored_step is not None:
            self._restored.append(restored_step)
            self._redone += count_redone_steps(self._max_step, restored_step)
        return self._attempts

    def record_data_start(self, dataset: str, step: int, skip: int = 0) -> None:
        self._data_starts.append(DataStart(dataset, step, skip))

    def register_worker(self, attempt: int, rank: int, pid: int, node_id: str) -> None:
        self._workers.append(WorkerInfo(attempt, rank, pid, node_id))

    def mark_step(self, step: int) -> None:
        self._max_step = max(self._max_step, step)

    def max_step(self) -> int:
        return self._max_step

    def workers(self) -> list[WorkerInfo]:
        return list(self._workers)

    def summary(self) -> LedgerSummary:
        return LedgerSummary(
            bad_files=tuple(sorted(self._bad.items())),
            num_attempts=self._attempts,
            restored_from_steps=tuple(self._restored),
            steps_redone=self._redone,
            max_step=self._max_step,
            workers=tuple(self._workers),
            data_starts=tuple(self._data_starts),
            diverged=self._diverged,
        )
