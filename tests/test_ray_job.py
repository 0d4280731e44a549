"""`ray start --head` on loopback + `jobs/submit.sh`: the smoke job succeeds, locally and
with its pools read from and its checkpoints written to a moto S3 server; while it runs,
the head's metrics port (token auth on) serves every metric the Grafana dashboard plots."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("ray")

pytestmark = [pytest.mark.ray, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def head(s3_server, tmp_path_factory):
    """A head node started by this test (stopped by its process group, not `ray stop`)."""
    env = dict(
        os.environ,
        AWS_ENDPOINT_URL=s3_server,
        RAY_DISABLE_USAGE_STATS="1",
        PATH=f"{BIN}:{os.environ['PATH']}",
    )
    # Ray 2.61: `ray start --head` refuses to start without a token (what a user runs once).
    subprocess.run(
        [str(BIN / "ray"), "get-auth-token", "--generate"],
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    dash, metrics = _free_port(), _free_port()
    tmp = tmp_path_factory.mktemp("ray-head")
    proc = subprocess.Popen(
        [
            str(BIN / "ray"),
            "start",
            "--head",
            "--block",
            "--node-ip-address=127.0.0.1",
            f"--port={_free_port()}",
            "--num-cpus=2",
            "--dashboard-host=127.0.0.1",
            f"--dashboard-port={dash}",
            f"--metrics-export-port={metrics}",
            "--disable-usage-stats",
            f"--temp-dir={tmp}",
        ],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    address = f"http://127.0.0.1:{dash}"
    env["RAY_ADDRESS"] = address
    env["OMNIPQ_TEST_METRICS_URL"] = f"http://127.0.0.1:{metrics}/metrics"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        ok = (
            subprocess.run(
                [str(BIN / "ray"), "job", "list", "--address", address],
                env=env,
                capture_output=True,
            ).returncode
            == 0
        )
        if ok:
            break
        time.sleep(2)
    else:
        os.killpg(proc.pid, signal.SIGTERM)
        pytest.fail("the Ray head did not come up")
    yield env
    os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=60)


def run_submit(env: dict, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(REPO / "jobs" / "submit.sh"), "jobs/smoke.toml", *args],
        env=dict(env, PYTHON=str(BIN / "python"), RAY=str(BIN / "ray")),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )


def local_pools(tmp_path: Path, val: str = "") -> list[str]:
    """The smoke job's run folder and synthesized train pool under ``tmp_path``."""
    return [
        "--set",
        f'run.out_dir="{tmp_path}"',
        "--set",
        f'data.train="{tmp_path / "data" / "train"}"',
        "--set",
        f'data.val="{val}"',
    ]


def submit(env: dict, *args: str) -> dict:
    run = run_submit(env, "--no-eval", *args)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    line = next(x for x in run.stdout.splitlines() if x.startswith("OMNIPQ_SUMMARY "))
    return json.loads(line.removeprefix("OMNIPQ_SUMMARY "))


class MetricNames(threading.Thread):
    """Scrapes a Prometheus endpoint with the Ray token every second; keeps the names seen."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        token = (Path.home() / ".ray" / "auth_token").read_text().strip()
        self.request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
        self.names: set[str] = set()
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(1.0):
            try:
                text = urllib.request.urlopen(self.request, timeout=5).read().decode()
            except OSError:
                continue
            self.names |= {
                re.split(r"[{ ]", line)[0] for line in text.splitlines() if line[:1].isalpha()
            }


def test_submitted_smoke_job_succeeds(head, tmp_path):
    scraper = MetricNames(head["OMNIPQ_TEST_METRICS_URL"])
    scraper.start()
    summary = submit(head, *local_pools(tmp_path))
    assert summary["steps"] == 6 and summary["gmf_mode"] == "async-actor-pool"
    assert summary["metrics"]["teacher_identical"]
    assert summary["metrics"]["totals"]["steps"] == 12
    assert (Path(summary["checkpoint"]) / "state.pt").is_file()
    assert (tmp_path / "smoke" / "summary.json").is_file()
    # Every series the dashboard queries was exported by the workers: Ray 2.61 names them
    # ray_<name> (opentelemetry-exporter-prometheus 0.67b1, pinned in pyproject.toml).
    time.sleep(12)  # one more export interval after the last step
    scraper.done.set()
    scraper.join(timeout=10)
    dashboard = (REPO / "cluster" / "grafana_dashboard.json").read_text()
    plotted = set(re.findall(r"ray_omnipq_[a-z0-9_]*[a-z0-9]", dashboard))
    exported = sorted(n for n in scraper.names if n.startswith("ray_omnipq"))
    assert len(plotted) >= 10 and plotted <= scraper.names, (
        f"plotted, not exported: {sorted(plotted - scraper.names)}; exported: {exported}"
    )


@pytest.mark.s3
def test_a_missing_val_folder_fails_the_job_before_it_trains(head, tmp_path, s3_bucket):
    # On S3, so that the job file's [synthesize] table does not generate it.
    missing = f"s3://{s3_bucket}/no-such-val"
    run = run_submit(head, *local_pools(tmp_path, val=missing))
    assert run.returncode != 0
    assert f"error: {missing}: folder does not exist" in run.stdout, run.stdout[-4000:]
    assert "OMNIPQ_SUMMARY" not in run.stdout
    assert not (tmp_path / "smoke" / "summary.json").exists()


@pytest.mark.s3
def test_smoke_job_on_s3(head, tmp_path, s3fs_factory, s3_bucket):
    from omnipq.data.synth import synthesize_dataset

    local = tmp_path / "train"
    synthesize_dataset("scannet", 12, 0, str(local))
    fs = s3fs_factory()
    for path in sorted(local.iterdir()):
        fs.put_file(str(path), f"{s3_bucket}/train/{path.name}")
    fs.pipe_file(f"{s3_bucket}/train/broken.npz", b"not a scan")
    summary = submit(
        head,
        "--set",
        f'run.out_dir="{tmp_path / "out"}"',
        "--set",
        f'data.train="s3://{s3_bucket}/train"',
        "--set",
        'data.val=""',
        "--set",
        f'ray.storage_path="s3://{s3_bucket}/runs"',
    )
    assert summary["steps"] == 6
    assert summary["num_bad_files"] == 1 and summary["ledger"]["bad_files"][0][0].endswith(
        "broken.npz"
    )
    assert summary["num_labelled_files"] + summary["num_unlabelled_files"] == 13
    checkpoint = summary["checkpoint"].removeprefix("s3://")
    assert fs.exists(f"{checkpoint}/state.pt") and checkpoint.startswith(f"{s3_bucket}/runs/smoke/")
