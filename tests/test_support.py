"""Point support of quads and the unsupported-quad score term (an extension, semi.support)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from omnipq.semi.support import (
    SUPPORT_CELL,
    SUPPORT_NORMAL_ANGLE_DEG,
    SUPPORT_PLANE_DISTANCE,
    quad_point_coverage,
    unsupported_score_loss,
)


def wall_points(quad: np.ndarray, u_range, v_range, count: int, rng, offset: float = 0.0):
    """Points on a quad's face, u (along the wall) and v (up) as shares of its width/height,
    ``offset`` metres off its plane, with the quad's normal."""
    normal = quad[3:6] / np.linalg.norm(quad[3:6])
    axis = np.array([normal[1], -normal[0], 0.0]) / np.linalg.norm(normal[:2])
    u = (rng.uniform(*u_range, count) - 0.5) * quad[6]
    v = (rng.uniform(*v_range, count) - 0.5) * quad[7]
    points = quad[:3] + u[:, None] * axis + v[:, None] * [0, 0, 1] + offset * normal
    return points, np.tile(normal, (count, 1))


def coverage_of(points, normals, quads) -> np.ndarray:
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
    return quad_point_coverage(as_t(points), as_t(normals), as_t(quads))[0].numpy()


def reference_coverage(points, normals, quad) -> float:
    """Float64 numpy, one quad, an explicit set of occupied (column, row) cells."""
    normal = quad[3:6] / np.linalg.norm(quad[3:6])
    axis = np.array([normal[1], -normal[0], 0.0]) / np.linalg.norm(normal[:2])
    cells = set()
    columns = max(1, math.ceil(quad[6] / SUPPORT_CELL))
    rows = max(1, math.ceil(quad[7] / SUPPORT_CELL))
    for p, n in zip(points, normals, strict=True):
        d = p - quad[:3]
        u, v = d @ axis + quad[6] / 2, d[2] + quad[7] / 2
        in_plane = abs(d @ normal) < SUPPORT_PLANE_DISTANCE
        aligned = abs(n @ normal) > math.cos(math.radians(SUPPORT_NORMAL_ANGLE_DEG))
        if in_plane and aligned and 0 <= u <= quad[6] and 0 <= v <= quad[7]:
            cells.add(
                (min(int(u // SUPPORT_CELL), columns - 1), min(int(v // SUPPORT_CELL), rows - 1))
            )
    return len(cells) / (columns * rows)


WALL = np.array([1.0, 2.0, 1.2, 0.6, 0.8, 0.0, 3.2, 2.4])  # 8 x 6 cells of 0.4 m


def test_a_densely_sampled_wall_is_fully_covered_and_its_left_half_half():
    rng = np.random.default_rng(0)
    points, normals = wall_points(WALL, (0, 1), (0, 1), 4000, rng)
    assert coverage_of(points, normals, WALL[None]) == pytest.approx([1.0])
    half, half_normals = wall_points(WALL, (0, 0.5), (0, 1), 4000, rng)
    assert coverage_of(half, half_normals, WALL[None]) == pytest.approx([0.5])


def test_points_off_the_plane_or_turned_away_do_not_support():
    rng = np.random.default_rng(1)
    off, normals = wall_points(WALL, (0, 1), (0, 1), 2000, rng, offset=2 * SUPPORT_PLANE_DISTANCE)
    assert coverage_of(off, normals, WALL[None]) == pytest.approx([0.0])
    on, _ = wall_points(WALL, (0, 1), (0, 1), 2000, rng)
    sideways = np.tile([0.0, 0.0, 1.0], (len(on), 1))  # floor-like normals
    assert coverage_of(on, sideways, WALL[None]) == pytest.approx([0.0])
    # Either sign of a normal is the same orientation.
    assert coverage_of(on, -normals, WALL[None]) == pytest.approx([1.0])


def test_coverage_matches_a_float64_reference_on_random_quads():
    rng = np.random.default_rng(2)
    walls = []
    for _ in range(6):
        angle = rng.uniform(0, 2 * np.pi)
        walls.append(
            [
                *rng.uniform(-2, 2, 2),
                rng.uniform(0.5, 1.5),
                np.cos(angle),
                np.sin(angle),
                0.0,
                *rng.uniform(0.3, 5.0, 2),
            ]
        )
    walls = np.array(walls)
    clouds = [wall_points(w, (-0.2, 1.2), (-0.2, 1.2), 150, rng) for w in walls]
    points = np.concatenate([c[0] for c in clouds]) + rng.normal(0, 0.05, (900, 3))
    normals = np.concatenate([c[1] for c in clouds]) + rng.normal(0, 0.3, (900, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    got = coverage_of(points, normals, walls)
    want = [reference_coverage(points, normals, w) for w in walls]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert 0 < got.min() and got.max() < 1


def test_coverage_is_invariant_to_a_rotation_about_z_and_a_shift():
    rng = np.random.default_rng(3)
    points, normals = wall_points(WALL, (0.1, 0.7), (0, 0.8), 500, rng)
    points = points + rng.normal(0, 0.03, points.shape)
    c, s = np.cos(0.7), np.sin(0.7)
    rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    shift = np.array([0.3, -1.1, 0.2])
    moved = WALL.copy()
    moved[:3] = rotation @ WALL[:3] + shift
    moved[3:6] = rotation @ WALL[3:6]
    before = coverage_of(points, normals, WALL[None])
    after = coverage_of(points @ rotation.T + shift, normals @ rotation.T, moved[None])
    np.testing.assert_allclose(after, before, atol=1e-9)
    assert 0.2 < before[0] < 1


def test_the_score_term_is_the_mean_no_wall_cross_entropy_of_the_unsupported_proposals():
    torch.manual_seed(0)
    logits = torch.randn(3, 5, 2, dtype=torch.float64, requires_grad=True)
    coverage = torch.tensor(
        [[0.0, 0.6, 0.2, 1.0, 0.49], [0.0, 0.0, 0.0, 0.0, 0.0], [0.1, 0.9, 0.3, 0.7, 0.5]],
        dtype=torch.float64,
    )
    scenes = torch.tensor([True, False, True])
    loss = unsupported_score_loss(logits, coverage, scenes, min_coverage=0.5)
    chosen = [(0, 0), (0, 2), (0, 4), (2, 0), (2, 2)]
    gap = (logits[..., 1] - logits[..., 0]).detach()
    p_no_wall = [1 / (1 + math.exp(float(gap[b, q]))) for b, q in chosen]
    assert loss.num_unsupported == 5
    assert float(loss.total.detach()) == pytest.approx(np.mean([-math.log(p) for p in p_no_wall]))
    loss.total.backward()
    touched = logits.grad.abs().sum(-1) > 0
    expected = torch.zeros(3, 5, dtype=torch.bool)
    for b, q in chosen:
        expected[b, q] = True
    assert torch.equal(touched, expected)
    # Descending it lowers every chosen proposal's wall probability.
    stepped = (logits - 0.1 * logits.grad).detach()
    for b, q in chosen:
        assert torch.softmax(stepped[b, q], -1)[1] < torch.softmax(logits[b, q].detach(), -1)[1]


def test_the_keep_anchor_holds_kept_supported_proposals_at_wall_in_the_same_mean():
    """semi.support_keep_coverage: proposals with coverage >= keep and a wall probability
    above 0.5 add their "wall" cross-entropy to the mean; a supported proposal the student
    does not keep, one between the two thresholds and a labelled scene's are untouched."""
    logits = torch.tensor(
        [
            [[0.0, 2.0], [1.0, -1.0], [0.0, 3.0], [0.0, -4.0]],
            [[0.0, 5.0], [0.0, 5.0], [0, 0], [0, 0]],
        ],
        dtype=torch.float64,
        requires_grad=True,
    )
    coverage = torch.tensor([[0.9, 0.9, 0.55, 0.1], [0.9, 0.1, 0.9, 0.9]], dtype=torch.float64)
    scenes = torch.tensor([True, False])
    loss = unsupported_score_loss(logits, coverage, scenes, min_coverage=0.5, keep_coverage=0.8)
    # (0, 0): kept and covered -> "wall"; (0, 1): covered but not kept; (0, 2): between the
    # thresholds; (0, 3): unsupported -> "no wall"; scene 1 is labelled.
    expected = np.mean([math.log1p(math.exp(-2.0)), math.log1p(math.exp(-4.0))])
    assert (loss.num_unsupported, loss.num_supported) == (1, 1)
    assert float(loss.total.detach()) == pytest.approx(expected)
    loss.total.backward()
    touched = logits.grad.abs().sum(-1) > 0
    assert touched.tolist() == [[True, False, False, True], [False, False, False, False]]
    # Descending it raises the kept wall's probability and lowers the unsupported one's.
    stepped = torch.softmax((logits - logits.grad).detach(), -1)[..., 1]
    before = torch.softmax(logits.detach(), -1)[..., 1]
    assert stepped[0, 0] > before[0, 0] and stepped[0, 3] < before[0, 3]
    # Off (the default) it is the negatives alone.
    off = unsupported_score_loss(logits, coverage, scenes, min_coverage=0.5)
    assert off.num_supported == 0
    assert float(off.total.detach()) == pytest.approx(math.log1p(math.exp(-4.0)))


def test_the_balanced_anchor_adds_the_two_groups_means():
    """semi.support_keep_balanced: the held proposals' mean plus the pushed ones' mean, in
    closed form, whatever the two counts; a group that is empty adds nothing."""
    logits = torch.tensor(
        [[[0.0, 2.0], [0.0, -4.0], [0.0, -1.0], [0.0, 0.5]]], dtype=torch.float64
    ).requires_grad_()
    coverage = torch.tensor([[0.9, 0.1, 0.2, 0.3]], dtype=torch.float64)
    scenes = torch.tensor([True])
    loss = unsupported_score_loss(logits, coverage, scenes, 0.5, keep_coverage=0.8, balanced=True)
    # one held (0): -log sigmoid(2); three pushed (1-3): -log(1 - sigmoid(l)) = log1p(exp(l))
    pushed = np.mean([math.log1p(math.exp(v)) for v in (-4.0, -1.0, 0.5)])
    assert (loss.num_unsupported, loss.num_supported) == (3, 1)
    assert float(loss.total.detach()) == pytest.approx(math.log1p(math.exp(-2.0)) + pushed)
    # The held proposal weighs as much as the three pushed together.
    loss.total.backward()
    assert float(logits.grad[0, 0].abs().sum()) == pytest.approx(
        2 * torch.sigmoid(torch.tensor(-2.0)).item()
    )
    none_held = unsupported_score_loss(
        logits, torch.full((1, 4), 0.1, dtype=torch.float64), scenes, 0.5, 0.8, balanced=True
    )
    expected = np.mean([math.log1p(math.exp(v)) for v in (2.0, -4.0, -1.0, 0.5)])
    assert none_held.num_supported == 0
    assert float(none_held.total.detach()) == pytest.approx(expected)


def test_the_score_term_is_a_zero_tied_to_the_graph_without_unsupported_proposals():
    logits = torch.randn(2, 4, 2, requires_grad=True)
    loss = unsupported_score_loss(logits, torch.ones(2, 4), torch.tensor([True, True]), 0.5)
    assert loss.num_unsupported == 0 and float(loss.total.detach()) == 0.0
    loss.total.backward()
    assert torch.equal(logits.grad, torch.zeros_like(logits))


def test_the_eval_filter_drops_quads_off_the_walls_and_keeps_the_walls():
    """eval.min_coverage (beyond the protocol): on synthetic rooms, the GT walls pass and the
    same walls moved 1 m into the room, where no point lies, are dropped; 0 is a no-op."""
    from omnipq.config import EvalConfig
    from omnipq.data.preprocess import sample_scan
    from omnipq.data.synth import generate_room, scan_rng
    from omnipq.training.predict import PREDICT_SEED, drop_unsupported

    config = EvalConfig(min_coverage=0.3)
    kept_walls = total_walls = 0
    for i in range(3):
        scan = generate_room("scannet", scan_rng(7, i), f"room{i}")
        walls = scan.walls.astype(np.float64)
        moved = walls.copy()
        moved[:, 0:3] += 1.0 * walls[:, 3:6]  # the normals face the room's interior
        quads = np.concatenate(
            [np.concatenate([walls, moved]), np.full((2 * len(walls), 1), 0.9)], 1
        )
        quads = quads.astype(np.float32)
        view = sample_scan(scan, 4096, PREDICT_SEED)
        kept = drop_unsupported(view, quads, config)
        assert np.array_equal(drop_unsupported(view, quads, EvalConfig()), quads)
        # Row membership: each kept quad is one of the walls, all eight values at once.
        on_walls = (kept[:, None, :8] == quads[None, : len(walls), :8]).all(-1).any(1)
        assert on_walls.all(), "a quad 1 m off every wall passed"
        kept_walls += len(kept)
        total_walls += len(walls)
    assert kept_walls >= 0.9 * total_walls, (kept_walls, total_walls)
