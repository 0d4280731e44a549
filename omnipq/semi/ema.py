"""The Mean Teacher's exponential moving average (Sec. III-A, Tarvainen & Valpola 2017).

The teacher's weights follow ``phi_T <- m phi_T + (1 - m) phi_S`` after every student step,
with the ramped momentum ``m = min(1 - 1 / (step + 1), max_momentum)`` of the released code,
so early teachers are close to a plain running average of the student.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def ema_momentum(step: int, max_momentum: float = 0.999) -> float:
    """``min(1 - 1 / (step + 1), max_momentum)``; step 0 gives 0 (the teacher copies)."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return min(1.0 - 1.0 / (step + 1), max_momentum)


def _unwrap(model: nn.Module) -> nn.Module:
    # A DistributedDataParallel (or DataParallel) student holds the real model in ``.module``.
    return getattr(model, "module", model)


def create_teacher(student: nn.Module) -> nn.Module:
    """A frozen deep copy of ``student`` (unwrapped from DDP) in eval mode.

    Eval mode switches dropout off in the teacher, whose predictions are the targets.
    """
    teacher = copy.deepcopy(_unwrap(student))
    for parameter in teacher.parameters():
        parameter.requires_grad_(False)
    return teacher.eval()


@torch.no_grad()
def update_teacher(teacher: nn.Module, student: nn.Module, momentum: float) -> None:
    """In place: teacher parameters <- momentum * teacher + (1 - momentum) * student.

    The released code averages parameters only. Buffers (e.g. batch-norm statistics) are
    copied from the student here: the teacher never runs in train mode, so its own
    running statistics would stay those of the step it was copied at. Parameters are matched by
    position; the two modules must have the same architecture.
    """
    if not 0.0 <= momentum <= 1.0:
        raise ValueError(f"momentum must be in [0, 1], got {momentum}")
    student = _unwrap(student)
    teacher_params = list(teacher.parameters())
    student_params = [p.detach() for p in student.parameters()]
    if len(teacher_params) != len(student_params):
        raise ValueError(
            f"teacher has {len(teacher_params)} parameters, student {len(student_params)}"
        )
    if teacher_params:
        # One fused kernel per op over all parameters instead of a Python loop (Pointcept).
        torch._foreach_mul_(teacher_params, momentum)
        torch._foreach_add_(teacher_params, student_params, alpha=1.0 - momentum)
    for teacher_buffer, student_buffer in zip(teacher.buffers(), student.buffers(), strict=True):
        teacher_buffer.copy_(student_buffer)
