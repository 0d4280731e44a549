"""The GPU path's tensor placement, checked without a GPU.

PyTorch's ``meta`` device carries shapes and dtypes but no values, and like CUDA it refuses
to mix its tensors with (non-scalar) CPU tensors. Running the model, the equivariant
transforms, the consistency loss and the EMA update on it therefore catches any tensor
made on the default device inside them (a ``torch.zeros(n)`` without ``device=``), which
would break ``train.device = "cuda"`` and the Ray workers' ``use_gpu``. The parts that need
values (Hungarian assignment, the mixture fit) run on the CPU by design and are not here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from omnipq.config import AugmentConfig, load_config
from omnipq.geometry.transforms import apply_to_prediction, sample_transform
from omnipq.model.pq_transformer import build_model
from omnipq.semi.ema import create_teacher, update_teacher
from omnipq.semi.qmt import consistency_loss

META = torch.device("meta")
JOB = Path(__file__).resolve().parents[1] / "jobs" / "experiment.toml"


def _fields(prediction) -> list[torch.Tensor]:
    return [prediction.score_logits, prediction.center, prediction.normal, prediction.size]


def test_model_transforms_consistency_and_ema_stay_on_the_input_device():
    config = load_config(JOB, {}).model
    student = build_model(config).to(META)
    teacher = create_teacher(student)
    points = torch.randn(2, config.num_points, 3, device=META)  # (B, N, 3)

    output = student(points)
    for head in output.heads:
        assert all(t.device == META for t in _fields(head))
    assert output.seed_xyz.device == META and output.proposal_xyz.device == META
    assert output.final.center.shape == (2, config.num_proposals, 3)

    rng = np.random.default_rng(0)
    transforms = [sample_transform(rng, AugmentConfig()) for _ in range(2)]
    with torch.no_grad():
        taught = apply_to_prediction(transforms, teacher(points).final)
    assert all(t.device == META for t in _fields(taught))

    loss = consistency_loss(output.final, taught)  # its default mask is made in the loss
    assert loss.total.device == META and loss.total.shape == ()
    loss.total.backward()
    grads = [p.grad for p in student.parameters() if p.grad is not None]
    assert grads and all(g.device == META for g in grads)

    update_teacher(teacher, student, momentum=0.99)
    assert all(p.device == META for p in teacher.parameters())
    assert all(b.device == META for b in teacher.buffers())
