"""What the training loops tell a monitoring backend.

Prometheus in the local mode, Ray metrics in the workers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from omnipq.training.records import StepMetrics


class MetricsSink(Protocol):
    def observe_step(
        self, metrics: StepMetrics, step_seconds: float, data_wait_seconds: float
    ) -> None:
        """After every optimizer step."""

    def observe_checkpoint(self, seconds: float) -> None:
        """After a checkpoint was written."""

    def observe_gmf(self, queue_depth: int, latencies_seconds: Sequence[float]) -> None:
        """After the pseudo-label pool was polled: its depth, and the submit-to-result time
        of each refit that came back since the last call (each observed once)."""


class NullSink:
    """The sink used when monitoring is off."""

    def observe_step(
        self, metrics: StepMetrics, step_seconds: float, data_wait_seconds: float
    ) -> None:
        pass

    def observe_checkpoint(self, seconds: float) -> None:
        pass

    def observe_gmf(self, queue_depth: int, latencies_seconds: Sequence[float]) -> None:
        pass
