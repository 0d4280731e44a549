"""The supervised layout loss, term by term, on cases computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from omnipq.config import LossConfig
from omnipq.losses.supervised import (
    assign_targets,
    center_loss,
    corner_errors,
    layout_loss,
    normal_loss,
    one_to_one_positives,
    quad_quality,
    score_loss,
    size_loss,
)
from omnipq.model.output import LayoutOutput, QuadPrediction

CONFIG = LossConfig()


def wall(cx, cy, cz, nx, ny, w, h):
    return [cx, cy, cz, nx, ny, 0.0, w, h]


def test_assign_targets_radii_mask_and_labelled():
    proposals = torch.tensor(
        [[[0.0, 0, 0], [0.2, 0, 0], [0.45, 0, 0], [5.0, 0, 0], [0.0, 0.29, 1.0]]]
    )
    walls = torch.tensor(
        [[wall(0, 0, 0, 1, 0, 2, 3), wall(0.45, 0, 0, 0, 1, 9, 9), wall(0, 0.3, 1.0, 0, 1, 4, 2)]]
    )
    mask = torch.tensor([[True, False, True]])  # the wall at x = 0.45 is padding
    a = assign_targets(proposals, walls, mask, torch.tensor([True]), CONFIG)
    # Distances to the real centres: 0, 0.2, 0.45 (ignored band), 5, 0.01.
    torch.testing.assert_close(a.distance[0], torch.tensor([0.0, 0.2, 0.45, 5.0, 0.01]))
    assert a.positive[0].tolist() == [True, True, False, False, True]
    assert a.negative[0].tolist() == [False, False, False, True, False]
    torch.testing.assert_close(a.target[0, 0], walls[0, 0])
    torch.testing.assert_close(a.target[0, 4], walls[0, 2])
    unlabelled = assign_targets(proposals, walls, mask, torch.tensor([False]), CONFIG)
    assert not unlabelled.positive.any() and not unlabelled.negative.any()


def test_assign_targets_without_any_wall_makes_everything_negative():
    proposals = torch.zeros(1, 3, 3)
    a = assign_targets(
        proposals,
        torch.zeros(1, 1, 8),
        torch.zeros(1, 1, dtype=torch.bool),
        torch.tensor([True]),
        CONFIG,
    )
    assert a.negative.all() and not a.positive.any()


def test_score_loss_by_hand():
    # Zero logits: CE = log 2 for either class. 2 positives (w 0.6), 1 negative (w 0.4),
    # one ignored; the reference divides by the count (3), not by the weight sum.
    logits = torch.zeros(1, 4, 2)
    positive = torch.tensor([[True, True, False, False]])
    negative = torch.tensor([[False, False, True, False]])
    expected = (0.6 * 2 + 0.4) * math.log(2) / 3
    assert score_loss(logits, positive, negative, (0.4, 0.6)).item() == pytest.approx(
        expected, rel=1e-5
    )
    # A confident correct negative costs ~0, a confident wrong one ~ 0.4 * 10 / count.
    logits = torch.tensor([[[10.0, 0.0], [0.0, 10.0]]])
    neg = torch.tensor([[True, True]])
    pos = torch.tensor([[False, False]])
    assert score_loss(logits, pos, neg, (0.4, 0.6)).item() == pytest.approx(
        0.4 * (10 + 2 * math.log1p(math.exp(-10))) / 2, rel=1e-4
    )


def test_center_loss_by_hand():
    # Quad 0: |dx| = 0.5 -> 0.5 * 0.25 = 0.125; |dy| = 2 -> 2 - 0.5 = 1.5; sum 1.625.
    # Quad 1: exact. Quad 2: not positive, its error is ignored. Mean over 2 positives.
    pred = torch.tensor([[[0.5, 2.0, 0.0], [1.0, 1.0, 1.0], [100.0, 0.0, 0.0]]])
    target = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]])
    positive = torch.tensor([[True, True, False]])
    assert center_loss(pred, target, positive).item() == pytest.approx(1.625 / 2)


def test_normal_loss_is_signed_by_hand():
    pred = torch.tensor([[[1.0, 0, 0], [-1.0, 0, 0], [0.6, 0.8, 0]]])
    target = torch.tensor([[[0.0, 1, 0], [1.0, 0, 0], [0.6, 0.8, 0]]])
    positive = torch.ones(1, 3, dtype=torch.bool)
    # 1 - cos: orthogonal 1, flipped 2 (the sign matters), equal 0.
    assert normal_loss(pred, target, positive).item() == pytest.approx((1 + 2 + 0) / 3)


def test_size_loss_by_hand():
    pred = torch.tensor([[[2.0, 3.0], [1.0, 1.0]]])
    target = torch.tensor([[[1.8, 1.0], [0.0, 0.0]]])
    positive = torch.tensor([[True, False]])
    # 0.5 * 0.2^2 = 0.02 and 2 - 0.5 = 1.5.
    assert size_loss(pred, target, positive).item() == pytest.approx(1.52, rel=1e-5)


def _head(center, normal, size, logits) -> QuadPrediction:
    return QuadPrediction(
        score_logits=torch.tensor(logits, requires_grad=True),
        center=torch.tensor(center, requires_grad=True),
        normal=torch.tensor(normal),
        size=torch.tensor(size, requires_grad=True),
    )


def test_layout_loss_averages_heads_by_hand():
    walls = torch.tensor([[wall(0, 0, 1, 1, 0, 2, 2)]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    proposal_xyz = torch.tensor([[[0.1, 0, 1], [3.0, 0, 1]]])  # one positive, one negative
    # Head A: perfect geometry, zero logits -> score = (0.6 + 0.4) log 2 / 2.
    head_a = _head(
        [[[0.0, 0, 1], [3.0, 0, 1]]],
        [[[1.0, 0, 0], [1.0, 0, 0]]],
        [[[2.0, 2], [1.0, 1]]],
        [[[0.0, 0], [0.0, 0]]],
    )
    # Head B: centre off by 0.2 in x (0.02), normal flipped (2), w off by 2 (1.5), same score.
    head_b = _head(
        [[[0.2, 0, 1], [3.0, 0, 1]]],
        [[[-1.0, 0, 0], [1.0, 0, 0]]],
        [[[4.0, 2], [1.0, 1]]],
        [[[0.0, 0], [0.0, 0]]],
    )
    output = LayoutOutput(heads=(head_a, head_b), seed_xyz=proposal_xyz, proposal_xyz=proposal_xyz)
    loss = layout_loss(output, walls, mask, torch.tensor([True]), CONFIG)
    score = math.log(2) / 2
    assert loss.score.item() == pytest.approx(score, rel=1e-5)
    assert loss.center.item() == pytest.approx(0.02 / 2, rel=1e-4)
    assert loss.normal.item() == pytest.approx(1.0, rel=1e-5)
    assert loss.size.item() == pytest.approx(1.5 / 2, rel=1e-5)
    expected = ((0.5 * score) + (0.02 + 2 + 1.5 + 0.5 * score)) / 2
    assert loss.total.item() == pytest.approx(expected, rel=1e-4)


def test_unlabelled_scans_contribute_nothing():
    torch.manual_seed(0)
    walls = torch.tensor([[wall(0, 0, 1, 1, 0, 2, 2)], [wall(1, 1, 1, 0, 1, 3, 2)]])
    mask = torch.ones(2, 1, dtype=torch.bool)
    proposal_xyz = torch.tensor([[[0.1, 0, 1], [3.0, 0, 1]], [[1.0, 1.1, 1], [9.0, 0, 1]]])

    def heads():
        return (
            QuadPrediction(
                score_logits=torch.randn(2, 2, 2, requires_grad=True),
                center=proposal_xyz.clone().requires_grad_(),
                normal=torch.tensor([[[1.0, 0, 0]] * 2] * 2),
                size=torch.rand(2, 2, 2, requires_grad=True),
            ),
        )

    hs = heads()
    out = LayoutOutput(heads=hs, seed_xyz=proposal_xyz, proposal_xyz=proposal_xyz)
    both = layout_loss(out, walls, mask, torch.tensor([True, False]), CONFIG)
    only_first = LayoutOutput(
        heads=tuple(QuadPrediction(*(t[:1] for t in h)) for h in hs),
        seed_xyz=proposal_xyz[:1],
        proposal_xyz=proposal_xyz[:1],
    )
    alone = layout_loss(only_first, walls[:1], mask[:1], torch.tensor([True]), CONFIG)
    for a, b in zip(both, alone, strict=True):
        torch.testing.assert_close(a, b)
    none = layout_loss(out, walls, mask, torch.tensor([False, False]), CONFIG)
    assert all(t.item() == 0 for t in none)
    none.total.backward()  # still a graph, with zero (not NaN) gradients
    assert torch.equal(hs[0].center.grad, torch.zeros_like(hs[0].center))


def test_seed_to_wall_distance_matches_dense_rectangle_sampling():
    from omnipq.losses.supervised import seed_to_wall_distance

    rng = np.random.default_rng(3)
    angle = rng.uniform(0, 2 * np.pi, size=3)
    walls = np.stack(
        [
            rng.uniform(-2, 2, 3),
            rng.uniform(-2, 2, 3),
            rng.uniform(0.5, 1.5, 3),
            np.cos(angle),
            np.sin(angle),
            np.zeros(3),
            rng.uniform(1, 4, 3),
            rng.uniform(2, 3, 3),
        ],
        1,
    )
    points = rng.uniform(-3, 3, size=(50, 3))
    got = seed_to_wall_distance(torch.tensor(points)[None], torch.tensor(walls)[None])[0].numpy()
    # Independent reference: the closest of a dense grid of points on each rectangle.
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, 201), np.linspace(-0.5, 0.5, 201))
    for g, (cx, cy, cz, nx, ny, _, w, h) in enumerate(walls):
        tangent = np.array([ny, -nx, 0.0])
        grid = (
            np.array([cx, cy, cz])
            + (u.ravel() * w)[:, None] * tangent
            + (v.ravel() * h)[:, None] * np.array([0, 0, 1.0])
        )
        reference = np.linalg.norm(points[:, None, :] - grid[None], axis=-1).min(1)
        np.testing.assert_allclose(got[:, g], reference, atol=max(w, h) / 200)


def test_corner_errors_match_the_metric_corner_distance():
    # The worst corner distance is the metric's own quantity (numpy float64, either order).
    from omnipq.evaluation.metric import corner_distance_matrix

    rng = np.random.default_rng(3)
    angle_p, angle_t = rng.uniform(0, 2 * np.pi, (2, 1, 50))
    center_p, center_t = rng.normal(0, 1, (2, 1, 50, 3))
    size_p, size_t = rng.uniform(0.5, 4, (2, 1, 50, 2))
    normal_p = np.stack([np.cos(angle_p), np.sin(angle_p), 0 * angle_p], -1)
    normal_t = np.stack([np.cos(angle_t), np.sin(angle_t), 0 * angle_t], -1)
    pred = np.concatenate([center_p, normal_p, size_p], -1)
    target = np.concatenate([center_t, normal_t, size_t], -1)
    head = _head(pred[..., 0:3], pred[..., 3:6], pred[..., 6:8], np.zeros((1, 50, 2)))
    mean, worst = corner_errors(head, torch.tensor(target, dtype=torch.float32))
    expected = np.array(
        [corner_distance_matrix(pred[0, i : i + 1], target[0, i : i + 1])[0, 0] for i in range(50)]
    )
    np.testing.assert_allclose(worst[0].detach().numpy(), expected, rtol=1e-5, atol=1e-5)
    assert (mean <= worst + 1e-6).all()


def test_corner_errors_by_hand_and_normal_sign_free():
    target = torch.tensor([[wall(0, 0, 1, 1, 0, 2, 2)] * 3])
    # Shifted 0.3 along the normal: every corner 0.3 off. Width 2 too wide: corners 1 off
    # along the tangent. The same quad with the normal flipped: exact.
    head = _head(
        [[[0.3, 0, 1], [0.0, 0, 1], [0.0, 0, 1]]],
        [[[1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]]],
        [[[2.0, 2], [4.0, 2], [2.0, 2]]],
        [[[0.0, 0]] * 3],
    )
    mean, worst = corner_errors(head, target)
    np.testing.assert_allclose(mean[0].detach().numpy(), [0.3, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(worst[0].detach().numpy(), [0.3, 1.0, 0.0], atol=1e-6)


def test_quad_quality_is_one_half_at_the_tolerance():
    worst = torch.tensor([0.0, 0.2, 0.4, 0.8, 3.0])
    np.testing.assert_allclose(quad_quality(worst, 0.4).numpy(), [1.0, 0.75, 0.5, 0.0, 0.0])


def test_score_loss_with_a_soft_target_by_hand():
    # Zero logits: CE against (1 - q, q) is log 2 for every q. Positive q = 0.5 weighs
    # 0.5 * 0.4 + 0.5 * 0.6 = 0.5, a negative 0.4, the ignored one nothing; divide by 2.
    logits = torch.zeros(1, 3, 2)
    positive = torch.tensor([[True, False, False]])
    negative = torch.tensor([[False, True, False]])
    target = torch.tensor([[0.5, 0.9, 0.9]])  # the targets of non-positives are ignored
    loss = score_loss(logits, positive, negative, (0.4, 0.6), target)
    assert loss.item() == pytest.approx((0.5 + 0.4) * math.log(2) / 2, rel=1e-5)
    # Target 1 reduces to the hard-label loss.
    hard = score_loss(logits, positive, negative, (0.4, 0.6))
    soft = score_loss(logits, positive, negative, (0.4, 0.6), torch.ones(1, 3))
    assert soft.item() == pytest.approx(hard.item(), rel=1e-6)


def test_layout_loss_corner_weight_adds_the_mean_corner_distance():
    walls = torch.tensor([[wall(0, 0, 1, 1, 0, 2, 2)]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    proposal_xyz = torch.tensor([[[0.1, 0, 1]]])
    head = _head([[[0.0, 0, 1]]], [[[1.0, 0, 0]]], [[[4.0, 2]]], [[[0.0, 0]]])
    output = LayoutOutput(heads=(head,), seed_xyz=proposal_xyz, proposal_xyz=proposal_xyz)
    labelled = torch.tensor([True])
    plain = layout_loss(output, walls, mask, labelled, CONFIG)
    weighted = layout_loss(output, walls, mask, labelled, LossConfig(corner_weight=2.0))
    assert plain.corner.item() == pytest.approx(1.0, rel=1e-5)
    assert weighted.total.item() == pytest.approx(plain.total.item() + 2.0, rel=1e-5)
    # Quality target: the worst corner is 1 m > 2 x 0.4 m, so the target is 0 (a negative).
    quality = layout_loss(output, walls, mask, labelled, LossConfig(score_target="quality"))
    assert quality.score.item() == pytest.approx(0.4 * math.log(2), rel=1e-5)


def test_one_to_one_positives_match_a_per_wall_loop():
    # Independent reference: for every (scan, wall) a Python loop over the proposals.
    gen = torch.Generator().manual_seed(3)
    worst = torch.rand(3, 40, generator=gen).round(decimals=1)  # many exact ties
    positive = torch.rand(3, 40, generator=gen) < 0.6
    wall_index = torch.randint(0, 5, (3, 40), generator=gen)
    got = one_to_one_positives(worst, positive, wall_index, 5)
    expected = torch.zeros_like(positive)
    for b in range(3):
        for g in range(5):
            candidates = [q for q in range(40) if positive[b, q] and wall_index[b, q] == g]
            if candidates:
                best = min(candidates, key=lambda q: (worst[b, q].item(), q))
                expected[b, best] = True
    assert torch.equal(got, expected)


def test_matched_score_target_by_hand():
    # Two proposals on one wall: the first quad is exact, the second 1 m off along x.
    # Matched: the first is the score positive, the second a score negative; with zero
    # logits each CE is log 2, weighted 0.6 and 0.4, over 2 proposals.
    walls = torch.tensor([[wall(0, 0, 1, 1, 0, 2, 2)]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    proposal_xyz = torch.tensor([[[0.0, 0, 1], [0.1, 0, 1]]])
    head = _head(
        [[[0.0, 0, 1], [1.0, 0, 1]]],
        [[[1.0, 0, 0], [1.0, 0, 0]]],
        [[[2.0, 2], [2.0, 2]]],
        [[[0.0, 0], [0.0, 0]]],
    )
    output = LayoutOutput(heads=(head,), seed_xyz=proposal_xyz, proposal_xyz=proposal_xyz)
    labelled = torch.tensor([True])
    matched = layout_loss(output, walls, mask, labelled, LossConfig(score_target="matched"))
    assert matched.score.item() == pytest.approx((0.6 + 0.4) * math.log(2) / 2, rel=1e-5)
    plain = layout_loss(output, walls, mask, labelled, CONFIG)
    assert plain.score.item() == pytest.approx(0.6 * math.log(2), rel=1e-5)
    # The geometry terms do not depend on the score target.
    assert matched.center.item() == pytest.approx(plain.center.item(), rel=1e-6)
