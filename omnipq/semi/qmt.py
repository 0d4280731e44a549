"""Quad Mean Teacher consistency (Sec. III-A, Eqs. (1)-(3)).

Pure tensor math on :class:`omnipq.model.output.QuadPrediction`; the teacher's predictions
are expected already mapped through the same flip/rotate/scale as the student's input.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from omnipq.model.output import QuadPrediction


class ConsistencyLoss(NamedTuple):
    """The QMT loss and its named terms, all scalars.

    Fields:
        total: center + normal + size, the confidence-weighted Eq. (3); carries the gradient.
        center: weighted mean of ||c_S - c_T||_2.
        normal: weighted mean of |1 - n_S . n_T|.
        size: weighted mean of ||s_S - s_T||_2^2.
        mean_distance: unweighted mean of Eq. (1) over teacher quads (detached, diagnostics).
    """

    total: torch.Tensor
    center: torch.Tensor
    normal: torch.Tensor
    size: torch.Tensor
    mean_distance: torch.Tensor


def _distance_terms(
    center_a: torch.Tensor,
    normal_a: torch.Tensor,
    size_a: torch.Tensor,
    center_b: torch.Tensor,
    normal_b: torch.Tensor,
    size_b: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The three terms of Eq. (1), each (...)."""
    # vector_norm's backward is 0 (not NaN) at coincident centres.
    center = torch.linalg.vector_norm(center_a - center_b, dim=-1)
    normal = (1.0 - (normal_a * normal_b).sum(-1)).abs()
    size = (size_a - size_b).square().sum(-1)
    return center, normal, size


def quad_distance(
    center_a: torch.Tensor,
    normal_a: torch.Tensor,
    size_a: torch.Tensor,
    center_b: torch.Tensor,
    normal_b: torch.Tensor,
    size_b: torch.Tensor,
) -> torch.Tensor:
    """Eq. (1): ``||c_a - c_b||_2 + |1 - n_a . n_b| + ||s_a - s_b||_2^2``.

    Args: centres (..., 3), unit normals (..., 3), sizes (..., 2); broadcastable.
    Returns: (...) distances.
    """
    center, normal, size = _distance_terms(center_a, normal_a, size_a, center_b, normal_b, size_b)
    return center + normal + size


def match_teacher_to_student(
    teacher_center: torch.Tensor, student_center: torch.Tensor
) -> torch.Tensor:
    """Eq. (2): for every teacher quad, the index of the student quad with the nearest centre.

    One-way on purpose (the paper's Remark): an unreliable student quad is never pulled
    towards a teacher quad it happens to be near; only teacher quads choose partners.

    Args:
        teacher_center: (B, Qt, 3).
        student_center: (B, Qs, 3).
    Returns:
        (B, Qt) long indices into the student's Qs axis.
    """
    # The matmul shortcut of cdist loses precision for nearby centres; the exact mode does not.
    distances = torch.cdist(
        teacher_center.detach(),
        student_center.detach(),
        compute_mode="donot_use_mm_for_euclid_dist",
    )  # (B, Qt, Qs)
    return distances.argmin(dim=-1)


def _gather_quads(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, Qs, C) values, (B, Qt) index -> (B, Qt, C)."""
    return values.gather(1, index[..., None].expand(-1, -1, values.shape[-1]))


def consistency_loss(
    student: QuadPrediction,
    teacher: QuadPrediction,
    plain: bool = False,
    sample_mask: torch.Tensor | None = None,
) -> ConsistencyLoss:
    """Eq. (3): ``1/|Y_T| sum_{y_T} d(P(y_T), y_T) * p_T``, averaged per scene then over scenes.

    Args:
        student: (B, Qs, ...) student predictions on the transformed input.
        teacher: (B, Qt, ...) teacher predictions, transformed the same way; detached here.
        plain: all confidences 1 instead of the teacher's quadness (the plain Mean Teacher
            ablation of Table 4).
        sample_mask: (B,) bool, the scenes that take part (e.g. only unlabelled ones);
            None = all. With no scene selected every term is a zero tied to the student graph.
    """
    teacher = teacher.detach()
    index = match_teacher_to_student(teacher.center, student.center)  # (B, Qt)
    center, normal, size = _distance_terms(
        _gather_quads(student.center, index),
        _gather_quads(student.normal, index),
        _gather_quads(student.size, index),
        teacher.center,
        teacher.normal,
        teacher.size,
    )  # (B, Qt) each
    if plain:
        confidence = torch.ones_like(center)
    else:
        confidence = teacher.quadness  # (B, Qt), already detached with the teacher
    batch = center.shape[0]
    if sample_mask is None:
        sample_mask = torch.ones(batch, dtype=torch.bool, device=center.device)
    scene_weight = sample_mask.to(center.dtype)  # (B,)
    num_scenes = scene_weight.sum()

    def scene_average(term: torch.Tensor) -> torch.Tensor:
        per_scene = (term * confidence).mean(dim=1)  # (B,) the 1/|Y_T| sum of Eq. (3)
        # Multiplying by the 0/1 mask (not indexing) keeps the graph shape fixed for DDP.
        return (per_scene * scene_weight).sum() / num_scenes.clamp(min=1.0)

    center_loss = scene_average(center)
    normal_loss = scene_average(normal)
    size_loss = scene_average(size)
    distance = (center + normal + size).detach().mean(dim=1)  # (B,)
    mean_distance = (distance * scene_weight).sum() / num_scenes.clamp(min=1.0)
    return ConsistencyLoss(
        total=center_loss + normal_loss + size_loss,
        center=center_loss,
        normal=normal_loss,
        size=size_loss,
        mean_distance=mean_distance,
    )


def sigmoid_rampup(step: int, rampup_steps: int) -> float:
    """SESS / Laine & Aila ramp-up ``exp(-5 (1 - t)^2)``, ``t = clip(step / rampup_steps, 0, 1)``.

    1.0 when ``rampup_steps == 0`` (no ramp-up).
    """
    if rampup_steps <= 0:
        return 1.0
    t = min(max(step / rampup_steps, 0.0), 1.0)
    return math.exp(-5.0 * (1.0 - t) ** 2)
