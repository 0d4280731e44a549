"""benchmarks/equivariance.py measures what QMT trains for; its plumbing is checked here:
it reproduces the evaluation, and with no transform and one FPS seed it finds a model in
perfect agreement with itself."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_train_step import box_room, tiny_config  # noqa: E402

from omnipq.config import AugmentConfig, EvalConfig
from omnipq.data.synth import generate_room, scan_rng
from omnipq.model.pq_transformer import build_model
from omnipq.training.checkpoint import load_model_for_inference
from omnipq.training.data import presample
from omnipq.training.predict import PREDICT_SEED, evaluate_model

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
PRETRAINED = BENCHMARKS / "results/long10_1000_m99/cells/pretrain-supervised-p0.1-s0/weights.pt"


@pytest.fixture
def equivariance(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import equivariance

    return equivariance


def scored_setup():
    """A random tiny model, five box rooms, every proposal kept and a loose corner tolerance:
    an untrained model then has true positives and false ones to count."""
    torch.manual_seed(0)
    config = tiny_config()
    config = replace(config, eval=EvalConfig(score_threshold=0.0, corner_tolerance=2.5))
    rng = np.random.default_rng(3)
    scans = [box_room(rng, f"room{i}", num_points=1536) for i in range(5)]
    return build_model(config.model).eval(), config, scans


def test_view_a_is_the_evaluation_itself(equivariance):
    """With a committed pretrained model on generated scannet-like rooms: it keeps 35-40
    walls per room with duplicates, so the transformed frame's NMS keeps other walls than
    the scan's own (its boxes are 0.1 m thick at any scale), which the F1 on A must not use."""
    model, config = load_model_for_inference(PRETRAINED)
    scans = [
        presample(
            generate_room("scannet", scan_rng(5, i), f"room{i}"), config.data.presample_points
        )
        for i in range(4)
    ]
    measured = equivariance.agreement(model, config, scans, num_transforms=1)
    reference = evaluate_model(model, scans, config.model, config.eval)
    assert 0 < reference.tp < reference.num_pred
    assert measured.f1_a == pytest.approx(100 * reference.f1, abs=1e-9)
    assert measured.kept_a != pytest.approx(reference.num_pred / len(scans))


def test_without_a_transform_and_with_one_fps_seed_a_model_agrees_with_itself(equivariance):
    model, config, scans = scored_setup()
    still = AugmentConfig(flip=False, rotate=False, scale=False)
    config = replace(config, data=replace(config.data, augment=still))
    measured = equivariance.agreement(model, config, scans, 1, other_seed=PREDICT_SEED)
    # Zero up to the float32 rounding of the identity's matrices and of unit normals.
    assert measured.eq1 == pytest.approx(0.0, abs=1e-6)
    assert measured.eq3 == pytest.approx(0.0, abs=1e-6)
    assert measured.self_f1 == 100.0 and measured.self_strict_f1 == 100.0
    assert measured.f1 == pytest.approx(measured.f1_a, abs=1e-9)
    # A different FPS seed is already a different view: the agreement drops below perfect.
    resampled = equivariance.agreement(model, config, scans, 1)
    assert resampled.eq1 > 1e-3
