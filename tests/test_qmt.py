"""Quad Mean Teacher: Eqs. (1)-(3) against float64 numpy and brute force, and their properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from omnipq.model.output import QuadPrediction
from omnipq.semi.qmt import (
    consistency_loss,
    match_teacher_to_student,
    quad_distance,
    sigmoid_rampup,
)


def _random_prediction(generator: torch.Generator, batch: int, num: int, dtype=torch.float64):
    center = torch.randn(batch, num, 3, generator=generator, dtype=dtype) * 3
    angle = torch.rand(batch, num, generator=generator, dtype=dtype) * 2 * math.pi
    normal = torch.stack([angle.cos(), angle.sin(), torch.zeros_like(angle)], dim=-1)
    size = torch.rand(batch, num, 2, generator=generator, dtype=dtype) * 4 + 0.2
    logits = torch.randn(batch, num, 2, generator=generator, dtype=dtype)
    return QuadPrediction(logits, center, normal, size)


def _numpy_distance(ca, na, sa, cb, nb, sb):
    return (
        np.sqrt(((ca - cb) ** 2).sum(-1))
        + np.abs(1.0 - (na * nb).sum(-1))
        + ((sa - sb) ** 2).sum(-1)
    )


def test_quad_distance_matches_numpy_float64():
    g = torch.Generator().manual_seed(0)
    a = _random_prediction(g, 4, 9, torch.float32)
    b = _random_prediction(g, 4, 9, torch.float32)
    got = quad_distance(a.center, a.normal, a.size, b.center, b.normal, b.size)
    want = _numpy_distance(
        *(t.double().numpy() for t in (a.center, a.normal, a.size, b.center, b.normal, b.size))
    )
    np.testing.assert_allclose(got.double().numpy(), want, rtol=1e-5, atol=1e-5)
    assert torch.all(
        quad_distance(a.center, a.normal, a.size, a.center, a.normal, a.size).abs() < 1e-5
    )


def test_matching_equals_brute_force():
    g = torch.Generator().manual_seed(1)
    teacher = torch.randn(3, 17, 3, generator=g, dtype=torch.float64)
    student = torch.randn(3, 23, 3, generator=g, dtype=torch.float64)
    index = match_teacher_to_student(teacher, student)
    assert index.shape == (3, 17) and index.dtype == torch.long
    t, s = teacher.numpy(), student.numpy()
    for b in range(3):
        for i in range(17):
            d = [np.linalg.norm(t[b, i] - s[b, j]) for j in range(23)]
            assert index[b, i].item() == int(np.argmin(d))


def _loss_reference(student: QuadPrediction, teacher: QuadPrediction, plain=False, scenes=None):
    """Eq. (3) written out with loops in float64 numpy."""
    sc, sn, ss = (
        t.detach().double().numpy() for t in (student.center, student.normal, student.size)
    )
    tc, tn, ts = (
        t.detach().double().numpy() for t in (teacher.center, teacher.normal, teacher.size)
    )
    logits = teacher.score_logits.detach().double().numpy()
    p = np.exp(logits[..., 1]) / np.exp(logits).sum(-1)
    per_scene = []
    for b in range(sc.shape[0]) if scenes is None else scenes:
        total = 0.0
        for i in range(tc.shape[1]):
            j = int(np.argmin(np.linalg.norm(sc[b] - tc[b, i], axis=-1)))
            d = _numpy_distance(sc[b, j], sn[b, j], ss[b, j], tc[b, i], tn[b, i], ts[b, i])
            total += d * (1.0 if plain else p[b, i])
        per_scene.append(total / tc.shape[1])
    return float(np.mean(per_scene))


@pytest.mark.parametrize("plain", [False, True])
def test_loss_matches_loop_reference(plain):
    g = torch.Generator().manual_seed(2)
    student = _random_prediction(g, 3, 12)
    teacher = _random_prediction(g, 3, 10)
    loss = consistency_loss(student, teacher, plain=plain)
    assert loss.total.item() == pytest.approx(_loss_reference(student, teacher, plain), rel=1e-10)
    assert loss.total.item() == pytest.approx(
        (loss.center + loss.normal + loss.size).item(), rel=1e-12
    )
    mask = torch.tensor([True, False, True])
    masked = consistency_loss(student, teacher, plain=plain, sample_mask=mask)
    assert masked.total.item() == pytest.approx(
        _loss_reference(student, teacher, plain, scenes=[0, 2]), rel=1e-10
    )


def test_identical_sets_give_zero_loss():
    g = torch.Generator().manual_seed(3)
    pred = _random_prediction(g, 2, 8)
    loss = consistency_loss(pred, pred)
    for term in loss:
        assert term.abs().item() < 1e-12


def test_zero_confidence_teacher_quad_contributes_nothing():
    g = torch.Generator().manual_seed(4)
    student = _random_prediction(g, 1, 6)
    teacher = _random_prediction(g, 1, 5)
    logits = teacher.score_logits.clone()
    logits[0, 2] = torch.tensor([60.0, -60.0], dtype=logits.dtype)  # quadness ~ 1e-52
    teacher = teacher._replace(score_logits=logits)
    base = consistency_loss(student, teacher).total
    moved = teacher._replace(center=teacher.center.clone(), size=teacher.size.clone())
    moved.center[0, 2] += 100.0
    moved.size[0, 2] += 50.0
    assert consistency_loss(student, moved).total.item() == pytest.approx(base.item(), rel=1e-12)
    # The plain Mean Teacher ablation does count it.
    assert (
        consistency_loss(student, moved, plain=True).total
        > consistency_loss(student, teacher, plain=True).total
    )


def test_one_way_matching_ignores_far_student_quads():
    g = torch.Generator().manual_seed(5)
    student = _random_prediction(g, 2, 7)
    teacher = _random_prediction(g, 2, 4)
    base = consistency_loss(student, teacher)
    extra = _random_prediction(g, 2, 1)
    far = QuadPrediction(
        torch.cat([student.score_logits, extra.score_logits], 1),
        torch.cat([student.center, extra.center + 1e3], 1),
        torch.cat([student.normal, extra.normal], 1),
        torch.cat([student.size, extra.size], 1),
    )
    grown = consistency_loss(far, teacher)
    for a, b in zip(base, grown, strict=True):
        assert a.item() == pytest.approx(b.item(), rel=1e-12)


def test_gradient_reaches_only_the_student():
    g = torch.Generator().manual_seed(6)
    student = QuadPrediction(*(t.requires_grad_() for t in _random_prediction(g, 2, 6)))
    teacher = QuadPrediction(*(t.requires_grad_() for t in _random_prediction(g, 2, 5)))
    loss = consistency_loss(student, teacher)
    loss.total.backward()
    assert all(t.grad is None for t in teacher)
    assert student.center.grad is not None and student.center.grad.abs().sum() > 0
    assert student.size.grad.abs().sum() > 0
    assert torch.isfinite(student.center.grad).all()
    # Scores are not part of Eq. (3) on the student side.
    assert student.score_logits.grad is None
    assert not loss.mean_distance.requires_grad


def test_gradient_is_zero_for_identical_sets():
    # Identical sets are Eq. (3)'s minimum: the centre and size gradients are 0 (the norm at
    # coincident centres takes the subgradient 0, not NaN). The normal's |1 - n.n'| term may
    # push along n itself (its subgradient at 0), which a unit normal cannot follow: the
    # gradient has no component along the unit circle.
    g = torch.Generator().manual_seed(7)
    pred = _random_prediction(g, 1, 4)
    student = QuadPrediction(*(t.clone().requires_grad_() for t in pred))
    consistency_loss(student, pred).total.backward()
    for name in ("center", "size"):
        grad = getattr(student, name).grad
        assert torch.equal(grad, torch.zeros_like(grad)), name
    n, grad = pred.normal, student.normal.grad
    tangential = grad - (grad * n).sum(-1, keepdim=True) * n
    assert tangential.abs().max() < 1e-12


def test_empty_scene_mask_is_zero_with_graph():
    g = torch.Generator().manual_seed(8)
    student = QuadPrediction(*(t.requires_grad_() for t in _random_prediction(g, 2, 3)))
    teacher = _random_prediction(g, 2, 3)
    loss = consistency_loss(student, teacher, sample_mask=torch.zeros(2, dtype=torch.bool))
    assert loss.total.item() == 0.0
    loss.total.backward()
    assert torch.equal(student.center.grad, torch.zeros_like(student.center))


def test_sigmoid_rampup_closed_form():
    assert sigmoid_rampup(0, 0) == 1.0
    assert sigmoid_rampup(0, 100) == pytest.approx(math.exp(-5))
    assert sigmoid_rampup(50, 100) == pytest.approx(math.exp(-5 * 0.25))
    assert sigmoid_rampup(100, 100) == 1.0
    assert sigmoid_rampup(500, 100) == 1.0
    assert sigmoid_rampup(-5, 100) == pytest.approx(math.exp(-5))
