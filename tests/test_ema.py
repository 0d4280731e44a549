"""EMA teacher: the foreach update against a per-parameter float64 loop."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from omnipq.semi.ema import create_teacher, ema_momentum, update_teacher


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(5, 7), nn.BatchNorm1d(7), nn.ReLU(), nn.Linear(7, 3))


class _Wrapped(nn.Module):
    """Stands in for DistributedDataParallel's ``.module`` attribute."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module


def test_momentum_schedule_closed_form():
    assert ema_momentum(0) == 0.0
    assert ema_momentum(1) == pytest.approx(0.5)
    assert ema_momentum(9) == pytest.approx(0.9)
    assert ema_momentum(10_000) == 0.999
    assert ema_momentum(10_000, max_momentum=0.99) == 0.99
    values = [ema_momentum(s) for s in range(2000)]
    assert all(a <= b for a, b in zip(values, values[1:], strict=False))


def test_create_teacher_is_frozen_independent_copy():
    student = _model().train()
    teacher = create_teacher(student)
    assert not teacher.training
    assert all(not p.requires_grad for p in teacher.parameters())
    assert all(p.requires_grad for p in student.parameters())
    for t, s in zip(teacher.parameters(), student.parameters(), strict=True):
        assert torch.equal(t, s)
        assert t.data_ptr() != s.data_ptr()


@pytest.mark.parametrize("wrap", [False, True])
def test_update_matches_float64_loop(wrap):
    student = _model()
    teacher = create_teacher(student)
    generator = torch.Generator().manual_seed(1)
    reference = [p.detach().double().clone() for p in teacher.parameters()]
    student_in = _Wrapped(student) if wrap else student
    for step in range(1, 6):
        with torch.no_grad():
            for p in student.parameters():
                p.add_(torch.randn(p.shape, generator=generator))
        # Make buffers differ so that the copy is observable.
        student.train()(torch.randn(16, 5, generator=generator))
        m = ema_momentum(step, 0.7)
        update_teacher(teacher, student_in, m)
        for i, s in enumerate(student.parameters()):
            reference[i] = m * reference[i] + (1 - m) * s.detach().double()
        for t, r in zip(teacher.parameters(), reference, strict=True):
            torch.testing.assert_close(t.double(), r, rtol=1e-5, atol=1e-6)
        for tb, sb in zip(teacher.buffers(), student.buffers(), strict=True):
            assert torch.equal(tb, sb)
    assert all(not p.requires_grad for p in teacher.parameters())


def test_momentum_extremes():
    student = _model()
    teacher = create_teacher(student)
    before = copy.deepcopy(teacher)
    with torch.no_grad():
        for p in student.parameters():
            p.mul_(3.0)
    update_teacher(teacher, student, 1.0)
    for t, b in zip(teacher.parameters(), before.parameters(), strict=True):
        assert torch.equal(t, b)
    update_teacher(teacher, student, 0.0)
    for t, s in zip(teacher.parameters(), student.parameters(), strict=True):
        assert torch.equal(t, s)
    with pytest.raises(ValueError):
        update_teacher(teacher, student, 1.5)
