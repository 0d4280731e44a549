"""Everything that changes during training, in one record, and how to build it.

The optimizer follows the reference recipe (AdamW, backbone lr 2e-3, decoder and
heads lr 1e-4, weight decay 5e-4) with a per-iteration cosine schedule.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from omnipq.config import JobConfig, OptimConfig, has_teacher
from omnipq.model.pq_transformer import build_model
from omnipq.semi.ema import create_teacher

# Parameter-name prefixes of the PointNet++ backbone and its seed projections (the lr group);
# everything else (the proposal head, the decoder, the per-layer heads) gets ``optim.decoder_lr``.
BACKBONE_PREFIXES = ("set_abstraction.", "feature_propagation.", "seed_proj.", "feature_proj.")


@dataclass
class TrainState:
    """The mutable state of one training run.

    Fields:
        student: the trained model; may be wrapped (DDP), forward/backward go through it.
        teacher: the EMA teacher (never wrapped, no grad), None for supervised training.
        optimizer: AdamW over the student's parameters.
        scheduler: per-iteration LambdaLR (warmup + cosine).
        step: optimizer steps taken so far.
        config: the job the state was built from (stored in checkpoints).
        skipped_in_a_row: the latest steps whose gradients were not finite, so their update
            was skipped (``train_step``); checkpointed, so a restart in such a stretch stops
            where the uninterrupted run would.
    """

    student: nn.Module
    teacher: nn.Module | None
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    step: int
    config: JobConfig
    skipped_in_a_row: int = 0

    @property
    def student_module(self) -> nn.Module:
        """The student without a DDP wrapper (for the EMA and for checkpoints)."""
        return unwrap_model(self.student)


def unwrap_model(model: nn.Module) -> nn.Module:
    """DDP (and similar wrappers) hold the real model in ``.module``."""
    return getattr(model, "module", model)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Python, numpy (legacy global) and torch generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002  (libraries may still use the legacy global)
    torch.manual_seed(seed)


def cosine_lr_factor(step: int, num_steps: int, warmup_steps: int, min_lr_ratio: float) -> float:
    """The base-lr multiplier at ``step``: linear warmup, then cosine from 1 to ``min_lr_ratio``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    decay_steps = max(1, num_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def parameter_groups(model: nn.Module, config: OptimConfig) -> list[dict]:
    """Two AdamW groups: backbone at ``lr``, decoder and heads at ``decoder_lr``."""
    backbone, rest = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        (backbone if name.startswith(BACKBONE_PREFIXES) else rest).append(param)
    groups = [
        {"params": backbone, "lr": config.lr, "name": "backbone"},
        {"params": rest, "lr": config.decoder_lr, "name": "decoder"},
    ]
    return [g for g in groups if g["params"]]


def build_optimizer(
    model: nn.Module, config: OptimConfig, num_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    optimizer = torch.optim.AdamW(parameter_groups(model, config), weight_decay=config.weight_decay)

    def factor(step: int) -> float:
        return cosine_lr_factor(step, num_steps, config.warmup_steps, config.min_lr_ratio)

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def build_train_state(config: JobConfig, device: torch.device | str) -> TrainState:
    """A fresh student (and EMA teacher unless ``semi.method == 'supervised'``) on ``device``."""
    student = build_model(config.model).to(device)
    teacher = create_teacher(student) if has_teacher(config.semi.method) else None
    optimizer, scheduler = build_optimizer(student, config.optim, config.train.num_steps)
    return TrainState(student, teacher, optimizer, scheduler, step=0, config=config)


# --- RNG state as tensors and primitives (so checkpoints load with weights_only=True) ---


def capture_rng_state() -> dict:
    """The global python, numpy and torch (and cuda) generator states."""
    version, mt_state, gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()  # noqa: NPY002
    state = {
        "python_version": int(version),
        "python_state": torch.tensor(mt_state, dtype=torch.int64),
        "python_gauss": gauss,
        "numpy_name": str(np_name),
        "numpy_keys": torch.from_numpy(np_keys.astype(np.int64)),
        "numpy_pos": int(np_pos),
        "numpy_has_gauss": int(np_has_gauss),
        "numpy_gauss": float(np_gauss),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    """Inverse of :func:`capture_rng_state`."""
    mt_state = tuple(int(v) for v in state["python_state"].tolist())
    random.setstate((state["python_version"], mt_state, state["python_gauss"]))
    np.random.set_state(  # noqa: NPY002
        (
            state["numpy_name"],
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_gauss"],
        )
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def step_generator(seed: int, step: int) -> np.random.Generator:
    """The numpy generator of one train step (transforms, GMF quad choice).

    A pure function of (seed, step), so a resumed run draws exactly what an
    uninterrupted one would without storing generator state.
    """
    return np.random.default_rng([seed, step, 0x5EED])
