"""Equivariance of the scene transform (Sec. III-A / IV-A) on rooms with known walls."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from matplotlib.path import Path as PlanPath

from omnipq.config import AugmentConfig
from omnipq.data.batch import collate_scans
from omnipq.data.scan import Scan
from omnipq.geometry.quads import MIRRORED_CORNER_ORDER, quad_corners, quads_from_segment
from omnipq.geometry.transforms import (
    IDENTITY,
    SceneTransform,
    apply_to_batch,
    apply_to_prediction,
    sample_transform,
)
from omnipq.model.output import QuadPrediction

# An L-shaped room (counter-clockwise), asymmetric so that a wrong flip or angle shows.
L_PLAN = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 2.0], [2.5, 2.0], [2.5, 4.0], [0.0, 4.0]])
HEIGHT = 2.7
ALL_FLIPS = list(itertools.product([False, True], repeat=2))


def label_plan(plan: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    """The labeller: walls of a polygonal room, normals into the room whatever the polygon's
    orientation (from the shoelace signed area), float64 (G, 8)."""
    x, y = plan[:, 0], plan[:, 1]
    signed_area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    side = 1.0 if signed_area > 0 else -1.0  # interior is left of CCW edges
    walls = [
        quads_from_segment(plan[i], plan[(i + 1) % len(plan)], z_min, z_max, side).astype(
            np.float64
        )
        for i in range(len(plan))
    ]
    return np.stack(walls)


def wall_points(walls: np.ndarray, per_wall: int, rng: np.random.Generator) -> np.ndarray:
    """(G, per_wall, 3) points uniformly on each wall."""
    u = rng.uniform(-0.5, 0.5, size=(len(walls), per_wall, 2))
    tangent = np.stack([walls[:, 4], -walls[:, 3], np.zeros(len(walls))], axis=1)
    return (
        walls[:, None, 0:3]
        + u[..., 0:1] * walls[:, None, 6:7] * tangent[:, None, :]
        + u[..., 1:2] * walls[:, None, 7:8] * np.array([0.0, 0.0, 1.0])
    )


def random_transform(rng: np.random.Generator, flip_x: bool, flip_y: bool) -> SceneTransform:
    return SceneTransform(
        flip_x, flip_y, float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.7, 1.4))
    )


def transform_plan(t: SceneTransform, plan: np.ndarray) -> np.ndarray:
    """The floor plan's vertices moved by the transform (z = 0 stays 0)."""
    xyz = np.concatenate([plan, np.zeros((len(plan), 1))], axis=1)
    return t.apply_points(xyz)[:, :2]


@pytest.mark.parametrize("flips", ALL_FLIPS)
@pytest.mark.parametrize("seed", range(5))
def test_label_then_transform_equals_transform_then_label(flips, seed):
    rng = np.random.default_rng(seed)
    t = random_transform(rng, *flips)
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    moved = t.apply_quads(walls)
    relabelled = label_plan(transform_plan(t, L_PLAN), 0.0, t.scale * HEIGHT)
    np.testing.assert_allclose(moved, relabelled, atol=1e-9)

    # Transformed corners are the moved quad's corners, mirrored when orientation flips.
    order = list(MIRRORED_CORNER_ORDER) if t.reverses_orientation else [0, 1, 2, 3]
    moved_corners = t.apply_points(quad_corners(walls))  # (G, 4, 3)
    np.testing.assert_allclose(quad_corners(moved)[:, order], moved_corners, atol=1e-9)

    # Normals still point into the (transformed) room.
    room = PlanPath(transform_plan(t, L_PLAN))
    probes = moved[:, 0:2] + 0.05 * moved[:, 3:5]
    assert room.contains_points(probes).all()
    outside = moved[:, 0:2] - 0.05 * moved[:, 3:5]
    assert not room.contains_points(outside).any()


@pytest.mark.parametrize("flips", ALL_FLIPS)
def test_transformed_points_lie_on_transformed_walls(flips):
    rng = np.random.default_rng(7)
    t = random_transform(rng, *flips)
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    points = wall_points(walls, 200, rng)  # (G, P, 3)
    moved_points = t.apply_points(points)
    moved = t.apply_quads(walls)
    # Point-to-plane distance 0, and the in-plane coordinates stay within the wall extent.
    offset = moved_points - moved[:, None, 0:3]
    assert np.abs(np.einsum("gpc,gc->gp", offset, moved[:, 3:6])).max() < 1e-9
    tangent = np.stack([moved[:, 4], -moved[:, 3], np.zeros(len(moved))], axis=1)
    along = np.abs(np.einsum("gpc,gc->gp", offset, tangent))
    assert (along <= moved[:, None, 6] / 2 + 1e-9).all()
    assert (np.abs(offset[..., 2]) <= moved[:, None, 7] / 2 + 1e-9).all()


@pytest.mark.parametrize(
    "transform, point, expected",
    [
        # The flip first, then the turn: (1,0,0) -> (-1,0,0) -> (0,-1,0). Turning first
        # would give (0,1,0) -> (0,1,0).
        (SceneTransform(flip_x=True, angle=math.pi / 2), (1, 0, 0), (0, -1, 0)),
        (SceneTransform(flip_y=True, angle=math.pi / 2), (0, 1, 0), (1, 0, 0)),
        # The scale (which commutes with both) acts on z too: 2 * R(90) (1, 2, 3) = (-4, 2, 6).
        (SceneTransform(angle=math.pi / 2, scale=2.0), (1, 2, 3), (-4, 2, 6)),
    ],
)
def test_the_composition_order_is_flip_then_turn(transform, point, expected):
    moved = transform.apply_points(np.array([point], dtype=np.float64))[0]
    np.testing.assert_allclose(moved, expected, atol=1e-12)


@pytest.mark.parametrize("flips", ALL_FLIPS)
def test_inverse_undoes_points_normals_quads(flips):
    rng = np.random.default_rng(3)
    t = random_transform(rng, *flips)
    inv = t.inverse()
    np.testing.assert_allclose(inv.linear_matrix() @ t.linear_matrix(), np.eye(3), atol=1e-12)
    x = rng.normal(size=(4, 10, 3))
    np.testing.assert_allclose(inv.apply_points(t.apply_points(x)), x, atol=1e-12)
    np.testing.assert_allclose(t.apply_points(inv.apply_points(x)), x, atol=1e-12)
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    np.testing.assert_allclose(inv.apply_quads(t.apply_quads(walls)), walls, atol=1e-12)
    np.testing.assert_allclose(inv.inverse().linear_matrix(), t.linear_matrix(), atol=1e-12)


def test_normals_unit_horizontal_and_sizes_scale():
    rng = np.random.default_rng(11)
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for flips in ALL_FLIPS:
        t = random_transform(rng, *flips)
        moved = t.apply_quads(walls)
        np.testing.assert_allclose(np.linalg.norm(moved[:, 3:6], axis=1), 1.0, atol=1e-12)
        assert np.abs(moved[:, 5]).max() < 1e-12
        np.testing.assert_allclose(moved[:, 6:8], t.scale * walls[:, 6:8], rtol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(t.apply_normals(n), axis=1), 1.0, atol=1e-12)
        # Normals keep their angle to z (rotation about z and x/y flips only).
        np.testing.assert_allclose(t.apply_normals(n)[:, 2], n[:, 2], atol=1e-12)
        assert np.isclose(
            np.linalg.det(t.linear_matrix()), (-1) ** t.reverses_orientation * t.scale**3
        )


def test_numpy_and_torch_paths_agree_and_keep_dtype_device():
    rng = np.random.default_rng(5)
    t = random_transform(rng, True, False)
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    x = rng.normal(size=(2, 3, 7, 3))
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        got = t.apply_points(torch.as_tensor(x, dtype=dtype))
        assert got.dtype == dtype
        np.testing.assert_allclose(got.numpy(), t.apply_points(x), atol=tol)
        got = t.apply_quads(torch.as_tensor(walls, dtype=dtype))
        np.testing.assert_allclose(got.numpy(), t.apply_quads(walls), atol=tol)
        got = t.apply_normals(torch.as_tensor(x, dtype=dtype))
        np.testing.assert_allclose(got.numpy(), t.apply_normals(x), atol=tol)
    assert t.apply_points(x.astype(np.float32)).dtype == np.float32
    # Device-agnostic: the result lives where the input does (meta tensors need no memory).
    meta = torch.empty(4, 5, 8, device="meta")
    assert t.apply_quads(meta).device.type == "meta"


def test_apply_to_prediction_matches_per_element_quads():
    rng = np.random.default_rng(9)
    transforms = [random_transform(rng, fx, fy) for fx, fy in ALL_FLIPS]
    walls = label_plan(L_PLAN, 0.0, HEIGHT)
    quads = np.stack([walls] * len(transforms)) + rng.normal(scale=0.1, size=(4, len(walls), 8))
    quads[..., 5] = 0.0
    quads[..., 3:6] /= np.linalg.norm(quads[..., 3:6], axis=-1, keepdims=True)
    q = torch.as_tensor(quads)
    pred = QuadPrediction(
        torch.randn(4, len(walls), 2, dtype=torch.float64), q[..., 0:3], q[..., 3:6], q[..., 6:8]
    )
    out = apply_to_prediction(transforms, pred)
    assert torch.equal(out.score_logits, pred.score_logits)
    for b, t in enumerate(transforms):
        expected = t.apply_quads(quads[b])
        got = torch.cat([out.center[b], out.normal[b], out.size[b]], dim=-1).numpy()
        np.testing.assert_allclose(got, expected, atol=1e-12)


def test_apply_to_batch_transforms_real_walls_only():
    rng = np.random.default_rng(13)
    walls = label_plan(L_PLAN, 0.0, HEIGHT).astype(np.float32)
    points = wall_points(walls.astype(np.float64), 20, rng).reshape(-1, 3).astype(np.float32)
    normals = np.repeat(walls[:, 3:6], 20, axis=0)
    scans = [
        Scan("a", points, normals=normals, walls=walls),
        Scan("b", points[::-1].copy(), normals=normals[::-1].copy(), walls=walls[:2]),
    ]
    batch = collate_scans(scans)
    transforms = [random_transform(rng, True, False), random_transform(rng, False, False)]
    out = apply_to_batch(transforms, batch)
    for b, (scan, t) in enumerate(zip(scans, transforms, strict=True)):
        g = len(scan.walls)
        np.testing.assert_allclose(out.points[b].numpy(), t.apply_points(scan.points), atol=1e-5)
        np.testing.assert_allclose(out.normals[b].numpy(), t.apply_normals(scan.normals), atol=1e-5)
        np.testing.assert_allclose(out.walls[b, :g].numpy(), t.apply_quads(scan.walls), atol=1e-5)
        assert (out.walls[b, g:] == 0).all()
    assert torch.equal(out.wall_mask, batch.wall_mask)


def test_sample_transform_ranges_and_switches():
    config = AugmentConfig()
    rng = np.random.default_rng(0)
    draws = [sample_transform(rng, config) for _ in range(2000)]
    angles = np.array([d.angle for d in draws])
    jitter = (angles + math.pi / 4) % (math.pi / 2) - math.pi / 4  # offset from nearest 90 deg
    assert np.abs(jitter).max() <= math.radians(config.max_jitter_deg) + 1e-12
    quarter = np.round((angles - jitter) / (math.pi / 2)).astype(int) % 4
    assert set(quarter) == {0, 1, 2, 3}
    scales = np.array([d.scale for d in draws])
    assert scales.min() >= config.scale_min and scales.max() <= config.scale_max
    flip_rate = np.mean([[d.flip_x, d.flip_y] for d in draws], axis=0)
    assert np.all(np.abs(flip_rate - 0.5) < 0.05)
    off = AugmentConfig(flip=False, rotate=False, scale=False)
    assert all(sample_transform(rng, off) == IDENTITY for _ in range(50))
    # Seeded, and one switch does not change the other parts' draws.
    a = sample_transform(np.random.default_rng(42), config)
    b = sample_transform(np.random.default_rng(42), AugmentConfig(flip=False))
    assert (a.angle, a.scale) == (b.angle, b.scale) and not (b.flip_x or b.flip_y)
