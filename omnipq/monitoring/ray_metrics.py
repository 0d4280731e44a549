"""The :class:`~omnipq.monitoring.sink.MetricsSink` used inside Ray workers.

``ray.util.metrics`` objects are exported by each node's metrics agent as
``ray_omnipq_*`` (Prometheus format; scrape config under
``/tmp/ray/session_latest/metrics/``). Every metric carries a ``rank`` tag.
"""

from __future__ import annotations

from collections.abc import Sequence

from ray.util.metrics import Counter, Gauge, Histogram

from omnipq.monitoring.values import LATENCY_BUCKETS, step_values
from omnipq.training.records import StepMetrics


class RayMetricsSink:
    """Same names and meanings as :class:`~omnipq.monitoring.prometheus.PrometheusSink`."""

    def __init__(self, rank: int = 0, run_name: str = "run"):
        tags = ("rank", "run")
        self.tags = {"rank": str(rank), "run": run_name}
        self.steps = Counter("omnipq_steps", "Optimizer steps taken", tag_keys=tags)
        self.scans = Counter("omnipq_scans", "Scans consumed", tag_keys=(*tags, "kind"))
        self.steps_per_s = Gauge("omnipq_steps_per_second", "Steps per second", tag_keys=tags)
        self.scans_per_s = Gauge(
            "omnipq_scans_per_second", "Scans per second", tag_keys=(*tags, "kind")
        )
        self.loss = Gauge("omnipq_loss", "Loss terms of the last step", tag_keys=(*tags, "term"))
        self.disagreement = Gauge(
            "omnipq_teacher_student_distance",
            "Mean matched teacher-student quad distance",
            tag_keys=tags,
        )
        self.pseudo = Counter(
            "omnipq_pseudo_labels", "Pseudo-labels by outcome", tag_keys=(*tags, "outcome")
        )
        self.acceptance = Gauge(
            "omnipq_pseudo_label_acceptance", "Accepted / requested", tag_keys=tags
        )
        self.gmf_queue = Gauge("omnipq_gmf_queue_depth", "GMF requests in flight", tag_keys=tags)
        self.gmf_latency = Histogram(
            "omnipq_gmf_latency_seconds",
            "GMF refit latency",
            boundaries=list(LATENCY_BUCKETS),
            tag_keys=tags,
        )
        self.data_wait = Histogram(
            "omnipq_data_wait_seconds",
            "Time the step waited for data",
            boundaries=list(LATENCY_BUCKETS),
            tag_keys=tags,
        )
        self.step_time = Histogram(
            "omnipq_step_seconds",
            "Compute time of a step",
            boundaries=list(LATENCY_BUCKETS),
            tag_keys=tags,
        )
        self.checkpoint_time = Histogram(
            "omnipq_checkpoint_seconds",
            "Checkpoint write time",
            boundaries=list(LATENCY_BUCKETS),
            tag_keys=tags,
        )

    def _tags(self, **extra: str) -> dict[str, str]:
        return {**self.tags, **extra}

    def observe_step(
        self, metrics: StepMetrics, step_seconds: float, data_wait_seconds: float
    ) -> None:
        values = step_values(metrics, step_seconds, data_wait_seconds)
        t = self.tags
        self.steps.inc(1, tags=t)
        if metrics.num_labelled:
            self.scans.inc(metrics.num_labelled, tags=self._tags(kind="labelled"))
        if metrics.num_unlabelled:
            self.scans.inc(metrics.num_unlabelled, tags=self._tags(kind="unlabelled"))
        self.steps_per_s.set(values.steps_per_s, tags=t)
        self.scans_per_s.set(values.labelled_scans_per_s, tags=self._tags(kind="labelled"))
        self.scans_per_s.set(values.unlabelled_scans_per_s, tags=self._tags(kind="unlabelled"))
        for term, value in values.losses:
            self.loss.set(value, tags=self._tags(term=term))
        self.disagreement.set(values.disagreement, tags=t)
        self.acceptance.set(values.acceptance, tags=t)
        for outcome, count in (
            ("requested", metrics.pseudo_labels_requested),
            ("accepted", metrics.pseudo_labels_accepted),
            ("missed", metrics.pseudo_labels_missed),
        ):
            if count:  # Ray counters refuse non-positive increments
                self.pseudo.inc(count, tags=self._tags(outcome=outcome))
        self.data_wait.observe(data_wait_seconds, tags=t)
        self.step_time.observe(step_seconds, tags=t)

    def observe_checkpoint(self, seconds: float) -> None:
        self.checkpoint_time.observe(seconds, tags=self.tags)

    def observe_gmf(self, queue_depth: int, latencies_seconds: Sequence[float]) -> None:
        self.gmf_queue.set(queue_depth, tags=self.tags)
        for latency in latencies_seconds:
            self.gmf_latency.observe(latency, tags=self.tags)
