"""What each monitoring backend exports, computed once from the typed step records.

Pure: no client library, so both sinks (Prometheus locally, Ray metrics in
workers) export exactly the same numbers under the same names.
"""

from __future__ import annotations

from typing import NamedTuple

from omnipq.training.records import StepMetrics

# Loss terms exported as ``omnipq_loss{term=...}``.
LOSS_TERMS = (
    "loss",
    "supervised",
    "score",
    "center",
    "normal",
    "size",
    "corner",
    "qmt",
    "gmf",
    "support",
)

# Buckets (seconds) shared by the latency histograms: data wait, GMF refit, checkpoint.
LATENCY_BUCKETS = (0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class StepValues(NamedTuple):
    """One step, as exported.

    Fields:
        steps_per_s: 1 / wall time of the step (data wait included).
        labelled_scans_per_s, unlabelled_scans_per_s: scans consumed per second.
        losses: ``(term, value)`` for every name in LOSS_TERMS.
        disagreement: mean matched teacher-student quad distance (Eq. 1).
        acceptance: accepted / requested pseudo-labels of the step (0 when none requested).
    """

    steps_per_s: float
    labelled_scans_per_s: float
    unlabelled_scans_per_s: float
    losses: tuple[tuple[str, float], ...]
    disagreement: float
    acceptance: float


def step_values(metrics: StepMetrics, step_seconds: float, data_wait_seconds: float) -> StepValues:
    """The exported values of one step; ``step_seconds`` excludes ``data_wait_seconds``."""
    wall = max(step_seconds + data_wait_seconds, 1e-9)
    requested = metrics.pseudo_labels_requested
    return StepValues(
        steps_per_s=1.0 / wall,
        labelled_scans_per_s=metrics.num_labelled / wall,
        unlabelled_scans_per_s=metrics.num_unlabelled / wall,
        losses=tuple((term, float(getattr(metrics, term))) for term in LOSS_TERMS),
        disagreement=float(metrics.teacher_student_distance),
        acceptance=metrics.pseudo_labels_accepted / requested if requested else 0.0,
    )
