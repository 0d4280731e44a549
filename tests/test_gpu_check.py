"""The prepared GPU check runs end to end here with ``--device cpu``, so it cannot rot while
no GPU is at hand; on the CPU its parity check is a determinism check."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.slow
def test_gpu_check_runs_on_the_cpu_and_two_identical_runs_agree_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import gpu_check

    report = gpu_check.main(["--device", "cpu", "--quick", "--out", str(tmp_path)])
    # The same seed, weights and inputs twice on one device: every term and weight agrees.
    differences = {k: v for k, v in report["parity"].items() if isinstance(v, float)}
    assert differences and all(v == 0.0 for v in differences.values()), differences
    accepted = report["parity"]["accepted_cpu_device"]
    assert accepted[0] == accepted[1]
    # The DDP student drove the EMA teacher and the losses stayed finite.
    assert report["ddp"]["backend"] == "gloo"
    assert report["ddp"]["finite"] and report["ddp"]["teacher_moved"]
    # Resumed from its checkpoint, step 2 is the uninterrupted run's, bit for bit.
    assert report["resume"]["loss"] == 0.0 and report["resume"]["student_weights"] == 0.0
    assert report["resume"]["on_device"]
    assert {r["method"] for r in report["speed"]} == set(gpu_check.METHODS)
    assert all(r["step_s"] > 0 for r in report["speed"])
    assert json.loads((tmp_path / "gpu.json").read_text())["ddp"] == report["ddp"]
    assert "## Parity" in (tmp_path / "gpu.md").read_text()
