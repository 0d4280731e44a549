"""The benchmarks' shared harness: every result names how to make it again, and a result
file is replaced whole or not at all."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_a_result_opens_with_its_command_date_and_machine(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import harness

    monkeypatch.setattr(sys, "argv", [str(BENCHMARKS / "bench_x.py"), "--quick"])
    monkeypatch.chdir(BENCHMARKS.parent)
    command, date, machine = harness.provenance("1 torch thread")
    assert command == "command: `.venv/bin/python benchmarks/bench_x.py --quick`  "
    assert date.startswith("date: 20")
    # The versions of what the script imported, and the script's own details last.
    assert f"torch {torch.__version__}" in machine
    assert machine.rstrip().endswith(", 1 torch thread")


def test_publish_replaces_a_result_whole_and_leaves_no_temporary_file(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import harness

    out = tmp_path / "results" / "x.md"
    harness.publish("old", out)
    harness.publish("| a | b |\n|---|---|", out)
    assert out.read_text() == "| a | b |\n|---|---|\n"
    assert sorted(p.name for p in out.parent.iterdir()) == ["x.md"]
