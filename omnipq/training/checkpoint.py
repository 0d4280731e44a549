"""Atomic, weights-only checkpoints of a :class:`TrainState`.

A checkpoint holds only tensors and primitive containers, so it is read with
``torch.load(..., weights_only=True)``: loading one never runs pickled code.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from omnipq.atomic import write_atomically
from omnipq.config import ConfigError, JobConfig, config_from_dict, config_to_dict
from omnipq.training.state import TrainState, capture_rng_state, restore_rng_state

FORMAT = "omnipq-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


def save_checkpoint(path: str | Path, state: TrainState, extra: dict | None = None) -> None:
    """Write ``state`` (+ ``extra``: primitives/tensors only, e.g. the data position) atomically.

    The bytes go to a temporary file in the same folder, are fsynced, then
    ``os.replace``d over ``path``: a crash mid-write leaves the previous file intact.
    """
    path = Path(path)
    payload = {
        "format": FORMAT,
        "step": int(state.step),
        "skipped_in_a_row": int(state.skipped_in_a_row),
        "student": state.student_module.state_dict(),
        "teacher": None if state.teacher is None else state.teacher.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "rng": capture_rng_state(),
        "config": config_to_dict(state.config),
        "extra": dict(extra or {}),
    }
    write_atomically(path, lambda f: torch.save(payload, f))


def export_weights(checkpoint: str | Path, path: str | Path) -> None:
    """Write the weights of ``checkpoint`` (student, teacher, config, step) without the
    optimizer, schedule and RNG state, atomically: a third of the size, enough to start a
    run from (``train.init_checkpoint``) or to evaluate, not to resume one.

    The experiment grid keeps this beside each finished pretraining, so its continuations
    can start on a machine that has only the committed results (checkpoints are not kept).
    """
    payload = read_checkpoint(checkpoint)
    weights = {key: payload[key] for key in ("format", "step", "student", "teacher", "config")}
    weights["weights_only"] = True
    write_atomically(path, lambda f: torch.save(weights, f))


def read_checkpoint(path: str | Path, map_location: torch.device | str = "cpu") -> dict:
    """The raw payload, validated for format; raises :class:`CheckpointError`."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # truncated zip, not a torch file, unsafe pickle ...
        raise CheckpointError(
            path, f"not a readable checkpoint (corrupt or truncated?): {_load_failure(error)}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(path, f"not an omnipq checkpoint (expected format {FORMAT!r})")
    return payload


def _load_failure(error: Exception) -> str:
    """torch's reason in one line. Its weights-only refusal runs to a page that ends in the
    advice to load with ``weights_only=False``, which would run the file's pickled code."""
    text = str(error).strip()
    if text.startswith("Weights only load failed"):
        return (
            "it holds objects other than tensors and plain containers, which a weights-only "
            "load refuses to unpickle (omnipq never writes such a file)"
        )
    first = text.splitlines()[0] if text else type(error).__name__
    return first if len(first) <= 200 else first[:200] + " ..."


def _config_differences(stored: dict, current: dict, prefix: str = "") -> list[str]:
    keys = sorted(set(stored) | set(current))
    out = []
    for key in keys:
        a, b = stored.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: checkpoint {a!r} vs job {b!r}")
    return out


def _load_module(path: Path, module: nn.Module, weights: dict, what: str) -> None:
    try:
        module.load_state_dict(weights)
    except RuntimeError as error:
        raise CheckpointError(path, f"{what} weights do not fit the model: {error}") from None


def load_checkpoint(path: str | Path, state: TrainState) -> dict:
    """Restore ``state`` in place (weights, optimizer, schedule, step, global RNGs).

    Returns:
        the ``extra`` dict given to :func:`save_checkpoint`.
    Raises:
        CheckpointError when the file is missing, corrupt, or was written for another
        model config or method.
    """
    path = Path(path)
    # Read onto the CPU whatever the model's device: the RNG states and the GMF bank become
    # numpy arrays and CPU generator states, which a CUDA tensor cannot; load_state_dict
    # copies weights and optimizer moments onto the parameters' device.
    payload = read_checkpoint(path, map_location="cpu")
    if payload.get("weights_only"):
        raise CheckpointError(
            path,
            "holds weights only (no optimizer, schedule or RNG state): it can start a run "
            "(train.init_checkpoint) or be evaluated, not resume one",
        )
    current = config_to_dict(state.config)
    stored = payload.get("config", {})
    diffs = _config_differences({"model": stored.get("model", {})}, {"model": current["model"]})
    if diffs:
        raise CheckpointError(path, "written for another model config: " + "; ".join(diffs))
    if (payload["teacher"] is None) != (state.teacher is None):
        raise CheckpointError(
            path,
            f"teacher mismatch: checkpoint {'has no' if payload['teacher'] is None else 'has a'} "
            f"teacher, the job (semi.method = {state.config.semi.method!r}) "
            f"{'needs' if state.teacher is not None else 'has none'}",
        )
    _load_module(path, state.student_module, payload["student"], "student")
    if state.teacher is not None:
        _load_module(path, state.teacher, payload["teacher"], "teacher")
    try:
        state.optimizer.load_state_dict(payload["optimizer"])
        state.scheduler.load_state_dict(payload["scheduler"])
    except (ValueError, KeyError, RuntimeError) as error:
        raise CheckpointError(path, f"optimizer state does not fit: {error}") from None
    state.step = int(payload["step"])
    # A restart inside a stretch of NaN gradients keeps counting towards the stop
    # (checkpoints written before the count was kept hold none).
    state.skipped_in_a_row = int(payload.get("skipped_in_a_row", 0))
    restore_rng_state(payload["rng"])
    return dict(payload.get("extra", {}))


def checkpoint_has_teacher(path: str | Path) -> bool:
    """Whether the checkpoint holds EMA teacher weights (a semi-supervised run's)."""
    return read_checkpoint(Path(path), map_location="cpu").get("teacher") is not None


def load_model_for_inference(
    path: str | Path, device: torch.device | str = "cpu", weights: str = "student"
) -> tuple[nn.Module, JobConfig]:
    """The model of a checkpoint in eval mode, and the job it was trained with.

    Args:
        weights: ``student`` or ``teacher`` (the EMA weights, when the run had one).
    """
    from omnipq.model.pq_transformer import build_model

    path = Path(path)
    payload = read_checkpoint(path, map_location=device)
    try:
        config = config_from_dict(payload["config"])
    except (ConfigError, KeyError) as error:
        raise CheckpointError(path, f"stored config is not valid: {error}") from None
    if weights not in ("student", "teacher"):
        raise ValueError(f"weights must be 'student' or 'teacher', got {weights!r}")
    if payload.get(weights) is None:
        raise CheckpointError(path, f"has no {weights} weights")
    model = build_model(config.model).to(device)
    _load_module(path, model, payload[weights], weights)
    model.eval()
    return model, config


def initialize_from_checkpoint(
    path: str | Path, state: TrainState, weights: str = "student"
) -> None:
    """Copy the ``weights`` (student or teacher) of a finished run into a fresh state's student
    and teacher; the optimizer, schedule and step stay new (``train.init_checkpoint``).

    Raises:
        CheckpointError when the file is unreadable or was written for another model config.
    """
    path = Path(path)
    device = next(state.student_module.parameters()).device
    payload = read_checkpoint(path, map_location=device)
    diffs = _config_differences(
        {"model": payload.get("config", {}).get("model", {})},
        {"model": config_to_dict(state.config)["model"]},
    )
    if diffs:
        raise CheckpointError(path, "written for another model config: " + "; ".join(diffs))
    source = (
        payload["teacher"]
        if weights == "teacher" and payload["teacher"] is not None
        else payload["student"]
    )
    _load_module(path, state.student_module, source, "student")
    if state.teacher is not None:
        _load_module(path, state.teacher, source, "teacher")
