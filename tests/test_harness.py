"""The benchmarks' shared harness: every result names how to make it again, and a result
file is replaced whole or not at all."""

from __future__ import annotations

import datetime
import os
import sys
from pathlib import Path

import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def harness(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import harness

    return harness


def test_a_result_opens_with_its_command_date_and_machine(harness, monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(BENCHMARKS / "bench_x.py"), "--quick"])
    monkeypatch.chdir(BENCHMARKS.parent)
    command, date, machine = harness.provenance("1 torch thread")
    assert command == "command: `.venv/bin/python benchmarks/bench_x.py --quick`  "
    written = datetime.datetime.fromisoformat(date.removeprefix("date: ").strip())
    assert abs((datetime.datetime.now() - written).total_seconds()) < 60
    # The CPU's model as the kernel names it, which platform.processor() leaves empty on
    # Linux: results from the project's AMD and Intel machines must say which they came from.
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        models = [
            line.split(":", 1)[1].strip()
            for line in cpuinfo.read_text().splitlines()
            if line.startswith("model name")
        ]
        assert models and f", {models[0]}, {os.cpu_count()} CPUs, " in machine
    # The versions of what the script imported, and the script's own details last.
    assert f"torch {torch.__version__}" in machine
    assert machine.rstrip().endswith(", 1 torch thread")


def test_publish_replaces_a_result_whole(harness, tmp_path):
    out = tmp_path / "results" / "x.md"
    harness.publish("old", out)
    harness.publish("| a | b |\n|---|---|", out)
    assert out.read_text() == "| a | b |\n|---|---|\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["x.md"]


def test_a_publish_that_fails_leaves_the_old_result_and_no_temporary_file(
    harness, tmp_path, monkeypatch
):
    out = tmp_path / "x.md"
    harness.publish("old result", out)

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        harness.publish("new result", out)
    assert out.read_text() == "old result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.md"]
