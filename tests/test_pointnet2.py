"""PointNet++ ops against brute-force float64 numpy references (and open3d for FPS)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omnipq.config import SetAbstractionConfig
from omnipq.model.pointnet2 import (
    FeaturePropagation,
    SetAbstraction,
    ball_query,
    farthest_point_sample,
    gather_points,
    three_nn_interpolate,
)


def numpy_fps(xyz: np.ndarray, num_samples: int, start: int = 0) -> np.ndarray:
    """(N, 3) float64 -> (S,) indices, the textbook algorithm."""
    chosen = [start]
    min_dist = np.full(len(xyz), np.inf)
    for _ in range(num_samples - 1):
        min_dist = np.minimum(min_dist, ((xyz - xyz[chosen[-1]]) ** 2).sum(-1))
        chosen.append(int(np.argmax(min_dist)))
    return np.array(chosen)


def numpy_ball_query(xyz: np.ndarray, centers: np.ndarray, radius: float, k: int) -> np.ndarray:
    """(N, 3), (S, 3) -> (S, k): first k indices with d^2 < r^2, padded with the first."""
    out = np.zeros((len(centers), k), np.int64)
    for s, center in enumerate(centers):
        inside = np.flatnonzero(((xyz - center) ** 2).sum(-1) < radius**2)[:k]
        out[s] = inside[0] if len(inside) else 0
        out[s, : len(inside)] = inside
    return out


def _points(batch: int, num: int, seed: int, scale=(6.0, 5.0, 3.0)) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy((rng.random((batch, num, 3)) * np.array(scale)).astype(np.float32))


def test_fps_matches_numpy_reference():
    xyz = _points(3, 700, seed=0)
    start = torch.tensor([0, 5, 699])
    idx = farthest_point_sample(xyz, 64, start)
    assert idx.shape == (3, 64) and idx.dtype == torch.long
    for b in range(3):
        ref = numpy_fps(xyz[b].double().numpy(), 64, int(start[b]))
        np.testing.assert_array_equal(idx[b].numpy(), ref)


def test_fps_default_start_is_zero_and_indices_unique():
    xyz = _points(2, 300, seed=1)
    idx = farthest_point_sample(xyz, 300)
    assert torch.all(idx[:, 0] == 0)
    for b in range(2):  # sampling all points visits each exactly once
        assert torch.equal(idx[b].sort().values, torch.arange(300))


def test_fps_matches_open3d():
    o3d = pytest.importorskip("open3d")
    xyz = _points(1, 2000, seed=2)[0]
    for start in (0, 123):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.double().numpy()))
        down = np.asarray(cloud.farthest_point_down_sample(128, start_index=start).points)
        # open3d returns points, not indices: map back by exact coordinate match.
        lookup = {tuple(p): i for i, p in enumerate(xyz.double().numpy())}
        ref = {lookup[tuple(p)] for p in down}
        ours = set(farthest_point_sample(xyz[None], 128, torch.tensor([start]))[0].tolist())
        assert ours == ref


def _safe_radius(xyz: np.ndarray, centers: np.ndarray, radius: float) -> float:
    """Nudge the radius until no squared distance lies within 1e-4 of r^2 (float32 ties)."""
    sq = ((centers[:, None] - xyz[None]) ** 2).sum(-1)
    while np.abs(sq - radius**2).min() < 1e-4:
        radius += 1e-3
    return radius


@pytest.mark.parametrize("k", [1, 8, 32])
def test_ball_query_matches_numpy_reference(k):
    xyz = _points(2, 600, seed=3, scale=(2.0, 2.0, 1.0))
    center_idx = farthest_point_sample(xyz, 50)
    centers = gather_points(xyz, center_idx)
    for b in range(2):
        radius = _safe_radius(xyz[b].double().numpy(), centers[b].double().numpy(), 0.3)
        idx = ball_query(xyz[b : b + 1], centers[b : b + 1], radius, k)
        assert idx.shape == (1, 50, k)
        ref = numpy_ball_query(xyz[b].double().numpy(), centers[b].double().numpy(), radius, k)
        np.testing.assert_array_equal(idx[0].numpy(), ref)


def test_ball_query_pads_with_first_found_and_handles_k_above_n():
    xyz = torch.tensor([[[0.0, 0, 0], [5.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0]]])
    idx = ball_query(xyz, xyz[:, :2], radius=0.5, num_neighbors=6)  # k > N
    assert idx[0, 0].tolist() == [0, 2, 0, 0, 0, 0]
    assert idx[0, 1].tolist() == [1] * 6


def test_ball_query_chunked_equals_unchunked(monkeypatch):
    import omnipq.model.pointnet2 as ops

    xyz = _points(2, 500, seed=4, scale=(2.0, 2.0, 1.0))
    centers = gather_points(xyz, farthest_point_sample(xyz, 40))
    full = ball_query(xyz, centers, 0.4, 16)
    monkeypatch.setattr(ops, "_BALL_QUERY_BLOCK", 2 * 500 * 3)  # 3 centres per block
    assert torch.equal(ops.ball_query(xyz, centers, 0.4, 16), full)


def test_ball_query_neighbour_sets_are_permutation_invariant():
    xyz = _points(1, 400, seed=5, scale=(2.0, 2.0, 1.0))
    perm = torch.randperm(400, generator=torch.Generator().manual_seed(0))
    centers = xyz[:, :20]
    # k = N: nothing is truncated, so the neighbour *set* must not depend on point order.
    a = ball_query(xyz, centers, 0.35, 400)[0]
    b = perm[ball_query(xyz[:, perm], centers, 0.35, 400)[0]]
    for s in range(20):
        assert set(a[s].tolist()) == set(b[s].tolist())


def test_gather_points_values_and_gradient():
    rng = np.random.default_rng(6)
    feats = torch.tensor(rng.normal(size=(2, 10, 4)), requires_grad=True)
    idx = torch.from_numpy(rng.integers(0, 10, size=(2, 5, 3)))
    out = gather_points(feats, idx)
    assert out.shape == (2, 5, 3, 4)
    ref = np.stack([feats.detach().numpy()[b][idx[b].numpy()] for b in range(2)])
    np.testing.assert_array_equal(out.detach().numpy(), ref)
    out.sum().backward()
    counts = np.stack([np.bincount(idx[b].reshape(-1).numpy(), minlength=10) for b in range(2)])
    np.testing.assert_array_equal(feats.grad.numpy(), np.repeat(counts[..., None], 4, axis=-1))


def test_gather_points_gradient_repeats_bit_for_bit_on_two_threads():
    """A grouping-sized gather of one scan (every row picked ~16 times) backpropagated on two
    threads: the same bits on every repeat and the one-thread bits, within float32 rounding
    of the float64 sum. One scan, so that both threads add into every row at once: advanced
    indexing's backward (the former gather) failed here every time, on an idle machine too,
    its atomic adds ordering the repeated rows' gradients by thread timing."""
    rng = np.random.default_rng(8)
    feats = torch.tensor(rng.normal(size=(1, 1024, 64)), dtype=torch.float32, requires_grad=True)
    idx = torch.from_numpy(rng.integers(0, 1024, size=(1, 256, 64)))
    weight = torch.from_numpy(rng.normal(size=(1, 256, 64, 64)).astype(np.float32))

    def gradient(threads: int) -> torch.Tensor:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            feats.grad = None
            (gather_points(feats, idx) * weight).sum().backward()
            return feats.grad.clone()
        finally:
            torch.set_num_threads(before)

    one_thread = gradient(1)
    for _ in range(10):
        torch.testing.assert_close(gradient(2), one_thread, rtol=0, atol=0)
    expected = np.zeros((1024, 64))
    np.add.at(expected, idx.reshape(-1).numpy(), weight.double().numpy().reshape(-1, 64))
    np.testing.assert_allclose(one_thread[0].numpy(), expected, rtol=1e-5, atol=1e-5)


def test_three_nn_interpolate_matches_numpy_reference_and_permutation():
    rng = np.random.default_rng(7)
    unknown = torch.from_numpy(rng.random((2, 30, 3)).astype(np.float32))
    known = torch.from_numpy(rng.random((2, 12, 3)).astype(np.float32))
    feats = torch.from_numpy(rng.normal(size=(2, 12, 5)).astype(np.float32))
    out = three_nn_interpolate(unknown, known, feats)
    for b in range(2):
        u, k, f = (t[b].double().numpy() for t in (unknown, known, feats))
        dist = np.linalg.norm(u[:, None] - k[None], axis=-1)
        nn3 = np.argsort(dist, axis=1)[:, :3]
        w = 1.0 / (np.take_along_axis(dist, nn3, 1) + 1e-8)
        w /= w.sum(1, keepdims=True)
        ref = (f[nn3] * w[..., None]).sum(1)
        np.testing.assert_allclose(out[b].numpy(), ref, rtol=1e-4, atol=1e-5)
    perm = torch.randperm(12)
    torch.testing.assert_close(three_nn_interpolate(unknown, known[:, perm], feats[:, perm]), out)


def test_three_nn_interpolate_reproduces_known_values_at_known_points():
    known = _points(1, 20, seed=8)
    feats = torch.randn(1, 20, 3)
    torch.testing.assert_close(
        three_nn_interpolate(known, known, feats), feats, rtol=1e-5, atol=1e-5
    )


def test_set_abstraction_and_feature_propagation_shapes():
    torch.manual_seed(0)
    xyz = _points(2, 256, seed=9, scale=(2.0, 2.0, 1.0))
    sa = SetAbstraction(0, SetAbstractionConfig(64, 0.4, 8, (16, 32)))
    new_xyz, feats = sa(xyz, None)
    assert new_xyz.shape == (2, 64, 3) and feats.shape == (2, 64, 32)
    # The centres are the FPS points of the input.
    torch.testing.assert_close(new_xyz, gather_points(xyz, farthest_point_sample(xyz, 64)))
    # Precomputed sampling gives the same result as sampling inside.
    center_idx, group_idx = sa.sample(xyz)
    torch.testing.assert_close(sa(xyz, None, center_idx, group_idx)[1], feats)
    fp = FeaturePropagation(32, 0, (24,))
    up = fp(xyz, new_xyz, None, feats)
    assert up.shape == (2, 256, 24)
    (up.sum() + feats.sum()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in sa.parameters())
