"""The local-mode :class:`~omnipq.monitoring.sink.MetricsSink` on ``prometheus_client``.

Scrape ``http://HOST:PORT/metrics`` when ``port`` is given; tests read the registry.
"""

from __future__ import annotations

from collections.abc import Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

from omnipq.monitoring.values import LATENCY_BUCKETS, step_values
from omnipq.training.records import StepMetrics


class PrometheusSink:
    """Counters, gauges and histograms named ``omnipq_*`` (see ``cluster/grafana_dashboard.json``).

    Args:
        registry: where the metrics live (a fresh one by default, so two sinks never clash).
        port: serve ``/metrics`` on this port (0: do not serve).
        addr: the interface to serve on (loopback unless asked otherwise).
    """

    def __init__(
        self, registry: CollectorRegistry | None = None, port: int = 0, addr: str = "127.0.0.1"
    ):
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.steps = Counter("omnipq_steps", "Optimizer steps taken", registry=r)
        self.scans = Counter("omnipq_scans", "Scans consumed", ["kind"], registry=r)
        self.steps_per_s = Gauge(
            "omnipq_steps_per_second", "Steps per second (last step)", registry=r
        )
        self.scans_per_s = Gauge(
            "omnipq_scans_per_second", "Scans per second (last step)", ["kind"], registry=r
        )
        self.loss = Gauge("omnipq_loss", "Loss terms of the last step", ["term"], registry=r)
        self.disagreement = Gauge(
            "omnipq_teacher_student_distance",
            "Mean matched teacher-student quad distance",
            registry=r,
        )
        self.pseudo = Counter(
            "omnipq_pseudo_labels", "Pseudo-labels by outcome", ["outcome"], registry=r
        )
        self.acceptance = Gauge(
            "omnipq_pseudo_label_acceptance", "Accepted / requested (last step)", registry=r
        )
        self.gmf_queue = Gauge("omnipq_gmf_queue_depth", "GMF requests in flight", registry=r)
        self.gmf_latency = Histogram(
            "omnipq_gmf_latency_seconds", "GMF refit latency", buckets=LATENCY_BUCKETS, registry=r
        )
        self.data_wait = Histogram(
            "omnipq_data_wait_seconds",
            "Time the step waited for data",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.step_time = Histogram(
            "omnipq_step_seconds", "Compute time of a step", buckets=LATENCY_BUCKETS, registry=r
        )
        self.checkpoint_time = Histogram(
            "omnipq_checkpoint_seconds",
            "Checkpoint write time",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.server = None
        if port:
            self.server = start_http_server(port, addr=addr, registry=r)

    def observe_step(
        self, metrics: StepMetrics, step_seconds: float, data_wait_seconds: float
    ) -> None:
        values = step_values(metrics, step_seconds, data_wait_seconds)
        self.steps.inc()
        self.scans.labels("labelled").inc(metrics.num_labelled)
        self.scans.labels("unlabelled").inc(metrics.num_unlabelled)
        self.steps_per_s.set(values.steps_per_s)
        self.scans_per_s.labels("labelled").set(values.labelled_scans_per_s)
        self.scans_per_s.labels("unlabelled").set(values.unlabelled_scans_per_s)
        for term, value in values.losses:
            self.loss.labels(term).set(value)
        self.disagreement.set(values.disagreement)
        self.acceptance.set(values.acceptance)
        self.pseudo.labels("requested").inc(metrics.pseudo_labels_requested)
        self.pseudo.labels("accepted").inc(metrics.pseudo_labels_accepted)
        self.pseudo.labels("missed").inc(metrics.pseudo_labels_missed)
        self.data_wait.observe(data_wait_seconds)
        self.step_time.observe(step_seconds)

    def observe_checkpoint(self, seconds: float) -> None:
        self.checkpoint_time.observe(seconds)

    def observe_gmf(self, queue_depth: int, latencies_seconds: Sequence[float]) -> None:
        self.gmf_queue.set(queue_depth)
        for latency in latencies_seconds:
            self.gmf_latency.observe(latency)

    def close(self) -> None:
        if self.server is not None:
            server, thread = self.server
            server.shutdown()
            thread.join(timeout=5)
            self.server = None
