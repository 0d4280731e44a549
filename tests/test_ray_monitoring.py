"""The Prometheus sink exports the closed-form values of a step (read back over HTTP)."""

from __future__ import annotations

import re
import socket
import urllib.request
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry
from prometheus_client.parser import text_string_to_metric_families

from omnipq.monitoring.prometheus import PrometheusSink
from omnipq.monitoring.sink import MetricsSink
from omnipq.monitoring.values import LOSS_TERMS, step_values
from omnipq.training.records import StepMetrics

METRICS = StepMetrics(
    step=3,
    loss=1.5,
    supervised=1.2,
    score=0.3,
    center=0.4,
    normal=0.2,
    size=0.3,
    qmt=0.25,
    gmf=0.05,
    teacher_student_distance=0.7,
    pseudo_labels_requested=4,
    pseudo_labels_accepted=3,
    pseudo_labels_missed=1,
    num_labelled=2,
    num_unlabelled=6,
)


def test_step_values_closed_form():
    values = step_values(METRICS, step_seconds=0.3, data_wait_seconds=0.2)
    assert values.steps_per_s == pytest.approx(2.0)
    assert values.labelled_scans_per_s == pytest.approx(4.0)
    assert values.unlabelled_scans_per_s == pytest.approx(12.0)
    assert values.acceptance == pytest.approx(0.75)
    assert dict(values.losses) == {t: getattr(METRICS, t) for t in LOSS_TERMS}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_prometheus_sink_serves_what_it_observed():
    port = _free_port()
    sink = PrometheusSink(CollectorRegistry(), port=port)
    assert all(
        callable(getattr(sink, name)) for name in vars(MetricsSink) if name.startswith("observe_")
    )
    try:
        sink.observe_step(METRICS, 0.3, 0.2)
        sink.observe_step(METRICS, 0.3, 0.2)
        sink.observe_gmf(queue_depth=5, latencies_seconds=[0.4])
        sink.observe_checkpoint(1.25)
        text = (
            urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
        )
    finally:
        sink.close()
    samples = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }
    assert samples[("omnipq_steps_total", ())] == 2
    assert samples[("omnipq_scans_total", (("kind", "unlabelled"),))] == 12
    assert samples[("omnipq_steps_per_second", ())] == pytest.approx(2.0)
    assert samples[("omnipq_loss", (("term", "qmt"),))] == pytest.approx(0.25)
    assert samples[("omnipq_pseudo_labels_total", (("outcome", "accepted"),))] == 6
    assert samples[("omnipq_pseudo_label_acceptance", ())] == pytest.approx(0.75)
    assert samples[("omnipq_gmf_queue_depth", ())] == 5
    assert samples[("omnipq_gmf_latency_seconds_sum", ())] == pytest.approx(0.4)
    assert samples[("omnipq_data_wait_seconds_count", ())] == 2
    assert samples[("omnipq_checkpoint_seconds_sum", ())] == pytest.approx(1.25)
    # The Grafana dashboard plots the local mode too: each query names the Ray metric and
    # this sink's, and every local series it names is served.
    dashboard = (Path(__file__).parents[1] / "cluster" / "grafana_dashboard.json").read_text()
    plotted = set(re.findall(r"\|(omnipq_[a-z0-9_]*[a-z0-9])", dashboard))
    assert len(plotted) >= 10 and plotted <= {name for name, _ in samples}
