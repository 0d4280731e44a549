"""Checkpoints: exact round trip, atomic replacement, clear errors for bad files."""

from __future__ import annotations

import os
import random
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from omnipq.config import JobConfig, ModelConfig, SemiConfig, TrainConfig, model_preset
from omnipq.training.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_model_for_inference,
    save_checkpoint,
)
from omnipq.training.state import build_train_state


def tiny_config(method: str = "qmt", d_model: int = 32) -> JobConfig:
    model = ModelConfig(preset="tiny", **{**model_preset("tiny"), "d_model": d_model})
    return JobConfig(model=model, semi=SemiConfig(method=method), train=TrainConfig(num_steps=10))


def _perturb(state) -> None:
    """Take a real optimizer step so the optimizer and scheduler have non-trivial state."""
    params = [p for p in state.student.parameters() if p.requires_grad]
    loss = sum((p.float() ** 2).sum() for p in params)
    loss.backward()
    state.optimizer.step()
    state.scheduler.step()
    state.step += 1
    if state.teacher is not None:
        with torch.no_grad():
            for p in state.teacher.parameters():
                p.add_(0.5)


def _assert_state_dicts_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    config = tiny_config("qmt")
    state = build_train_state(config, "cpu")
    _perturb(state)
    state.skipped_in_a_row = 3  # inside a stretch of NaN gradients
    random.seed(123)
    np.random.seed(456)  # noqa: NPY002  (the legacy global generator is what is saved)
    torch.manual_seed(789)
    path = tmp_path / "ck.pt"
    save_checkpoint(path, state, {"data_step": 7, "note": "x"})
    expected_draws = (random.random(), np.random.rand(), torch.rand(3))  # noqa: NPY002

    torch.manual_seed(1)  # a different init
    other = build_train_state(config, "cpu")
    extra = load_checkpoint(path, other)
    assert extra == {"data_step": 7, "note": "x"}
    assert other.step == state.step == 1
    assert other.skipped_in_a_row == 3
    _assert_state_dicts_equal(state.student.state_dict(), other.student.state_dict())
    _assert_state_dicts_equal(state.teacher.state_dict(), other.teacher.state_dict())
    assert other.scheduler.state_dict() == state.scheduler.state_dict()
    a, b = state.optimizer.state_dict(), other.optimizer.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for k in a["state"]:
        for name, value in a["state"][k].items():
            torch.testing.assert_close(value, b["state"][k][name], rtol=0, atol=0)
    # the global generators continue exactly where they were when saved
    draws = (random.random(), np.random.rand(), torch.rand(3))  # noqa: NPY002
    assert draws[0] == expected_draws[0] and draws[1] == expected_draws[1]
    torch.testing.assert_close(draws[2], expected_draws[2], rtol=0, atol=0)


def test_loads_with_weights_only(tmp_path):
    state = build_train_state(tiny_config("supervised"), "cpu")
    path = tmp_path / "ck.pt"
    save_checkpoint(path, state, {})
    payload = torch.load(path, weights_only=True)  # raises if anything needs pickled code
    assert payload["teacher"] is None and payload["step"] == 0


def test_crash_mid_write_leaves_old_file(tmp_path, monkeypatch):
    state = build_train_state(tiny_config("supervised"), "cpu")
    path = tmp_path / "ck.pt"
    save_checkpoint(path, state, {"data_step": 1})
    before = path.read_bytes()
    state.step = 99

    def crash(*args, **kwargs):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated"):
        save_checkpoint(path, state, {"data_step": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]  # temp file cleaned up
    fresh = build_train_state(tiny_config("supervised"), "cpu")
    assert load_checkpoint(path, fresh) == {"data_step": 1}
    assert fresh.step == 0


def test_truncated_file_is_a_checkpoint_error(tmp_path):
    state = build_train_state(tiny_config("supervised"), "cpu")
    path = tmp_path / "ck.pt"
    save_checkpoint(path, state, {})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="ck.pt.*corrupt or truncated"):
        load_checkpoint(path, state)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="ck.pt"):
        load_model_for_inference(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", state)
    # A file with pickled objects: refused in one line, with no advice to load it unsafely.
    torch.save({"format": "omnipq-checkpoint-1", "hook": Path("x")}, path)
    with pytest.raises(CheckpointError) as refused:
        load_checkpoint(path, state)
    message = str(refused.value)
    assert "weights-only load refuses" in message and "weights_only=False" not in message
    assert "\n" not in message


def test_other_model_config_is_a_checkpoint_error(tmp_path):
    path = tmp_path / "ck.pt"
    save_checkpoint(path, build_train_state(tiny_config("supervised", d_model=32), "cpu"), {})
    other = build_train_state(tiny_config("supervised", d_model=64), "cpu")
    with pytest.raises(
        CheckpointError, match=r"ck.pt.*another model config.*d_model: checkpoint 32 vs job 64"
    ):
        load_checkpoint(path, other)
    with_teacher = build_train_state(tiny_config("qmt", d_model=32), "cpu")
    with pytest.raises(CheckpointError, match="teacher"):
        load_checkpoint(path, with_teacher)


def test_load_model_for_inference(tmp_path):
    torch.manual_seed(3)
    config = tiny_config("qmt")
    state = build_train_state(config, "cpu")
    _perturb(state)
    path = tmp_path / "ck.pt"
    save_checkpoint(path, state, {})
    model, loaded = load_model_for_inference(path, "cpu")
    assert loaded == replace(config)
    assert not model.training
    _assert_state_dicts_equal(model.state_dict(), state.student.state_dict())
    teacher, _ = load_model_for_inference(path, "cpu", weights="teacher")
    _assert_state_dicts_equal(teacher.state_dict(), state.teacher.state_dict())


def test_initialize_from_checkpoint_copies_student_into_student_and_teacher(tmp_path):
    from omnipq.training.checkpoint import initialize_from_checkpoint

    supervised = build_train_state(tiny_config("supervised"), "cpu")
    _perturb(supervised)
    path = tmp_path / "supervised.pt"
    save_checkpoint(path, supervised)
    semi = build_train_state(tiny_config("qmt_gmf"), "cpu")
    initialize_from_checkpoint(path, semi)
    _assert_state_dicts_equal(
        semi.student_module.state_dict(), supervised.student_module.state_dict()
    )
    _assert_state_dicts_equal(semi.teacher.state_dict(), supervised.student_module.state_dict())
    assert semi.step == 0  # a new run: fresh optimizer and schedule
    with pytest.raises(CheckpointError, match="d_model"):
        initialize_from_checkpoint(path, build_train_state(tiny_config("qmt", d_model=16), "cpu"))


def test_exported_weights_start_and_score_a_run_like_the_checkpoint_but_cannot_resume(tmp_path):
    from omnipq.training.checkpoint import export_weights, initialize_from_checkpoint

    supervised = build_train_state(tiny_config("supervised"), "cpu")
    _perturb(supervised)
    checkpoint, weights = tmp_path / "checkpoint.pt", tmp_path / "weights.pt"
    save_checkpoint(checkpoint, supervised)
    export_weights(checkpoint, weights)
    assert weights.stat().st_size < 0.6 * checkpoint.stat().st_size  # no Adam moments
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "weights.pt"]
    from_checkpoint = build_train_state(tiny_config("qmt_gmf"), "cpu")
    from_weights = build_train_state(tiny_config("qmt_gmf"), "cpu")
    initialize_from_checkpoint(checkpoint, from_checkpoint)
    initialize_from_checkpoint(weights, from_weights)
    for a, b in (
        (from_checkpoint.student_module, from_weights.student_module),
        (from_checkpoint.teacher, from_weights.teacher),
    ):
        _assert_state_dicts_equal(a.state_dict(), b.state_dict())
    model, _ = load_model_for_inference(weights, "cpu")
    _assert_state_dicts_equal(model.state_dict(), supervised.student_module.state_dict())
    with pytest.raises(CheckpointError, match="weights.pt: holds weights only"):
        load_checkpoint(weights, build_train_state(tiny_config("supervised"), "cpu"))
