"""Gamma Mixture Filtering: metric vs float64 numpy, EM vs scipy, refinement properties,
and the pseudo-label refiner interface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import optimize, special, stats

from omnipq.config import SemiConfig
from omnipq.evaluation.metric import corner_distance_matrix
from omnipq.semi.gmf import (
    GammaMixtureFit,
    extent_quads_from_points,
    filter_quad_points,
    fit_gamma_mixture,
    fixed_epsilon_keep_mask,
    hybrid_point_quad_metric,
    mixture_keep_mask,
    mixture_threshold,
    refine_quads,
    refine_quads_from_points,
    refine_walls_iteratively,
    select_quad_to_refine,
    weighted_gamma_mle,
)
from omnipq.semi.refiner import (
    InProcessRefiner,
    PseudoLabelBank,
    PseudoLabelRefiner,
    RefinedQuad,
    RefineRequest,
    refine_request,
    refine_requests,
    request_generator,
)

TRUE_WALL = np.array([0.0, 0.0, 1.25, 1.0, 0.0, 0.0, 4.0, 2.5])  # x = 0 plane, y in [-2, 2]


def _room_points(rng: np.random.Generator, num_wall=3000, num_clutter=5000, noise=0.01):
    """The wall TRUE_WALL (points with normals of random sign) plus a perpendicular wall,
    a floor and box-shaped clutter, all in float64."""
    y = rng.uniform(-2, 2, num_wall)
    z = rng.uniform(0, 2.5, num_wall)
    wall = np.stack([rng.normal(0, noise, num_wall), y, z], 1)
    wall_n = np.tile([1.0, 0.0, 0.0], (num_wall, 1)) * rng.choice([-1.0, 1.0], (num_wall, 1))
    k = num_clutter // 3
    side = np.stack([rng.uniform(0, 4, k), np.full(k, 2.0), rng.uniform(0, 2.5, k)], 1)
    side_n = np.tile([0.0, -1.0, 0.0], (k, 1))
    floor = np.stack([rng.uniform(0, 4, k), rng.uniform(-2, 2, k), np.zeros(k)], 1)
    floor_n = np.tile([0.0, 0.0, 1.0], (k, 1))
    m = num_clutter - 2 * k
    boxes = rng.uniform([0.3, -1.8, 0.0], [3.5, 1.8, 1.0], (m, 3))
    boxes_n = rng.normal(size=(m, 3))
    boxes_n /= np.linalg.norm(boxes_n, axis=1, keepdims=True)
    points = np.concatenate([wall, side, floor, boxes])
    normals = np.concatenate([wall_n, side_n, floor_n, boxes_n])
    return points, normals


def _numpy_metric(points, normals, quad):
    """Eqs. (4)-(7) per point with np.cross, float64."""
    c, n, s = quad[:3], quad[3:6] / np.linalg.norm(quad[3:6]), quad[6:8]
    z = np.array([0.0, 0.0, 1.0])
    x_hat = np.cross(n, z) / np.linalg.norm(np.cross(n, z))
    out = []
    for p, n_p in zip(points, normals, strict=True):
        perpendicular = abs(np.dot(p - c, n))
        orientation = abs(1 - np.dot(n_p, n))
        wh = np.array([abs(np.dot(p - c, x_hat)), abs(np.dot(p - c, z))])
        out_of_quad = np.maximum(wh - s / 2, 0).sum()
        out.append((perpendicular, orientation, out_of_quad))
    return np.array(out)


def _angle_deg(a, b):
    return np.degrees(
        np.arccos(np.clip(abs(np.dot(a, b)) / np.linalg.norm(a) / np.linalg.norm(b), 0, 1))
    )


def test_hybrid_metric_matches_numpy():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3, 50, 3)) * 2
    normals = rng.normal(size=(3, 50, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    angle = rng.uniform(0, 2 * np.pi, 3)
    quads = np.concatenate(
        [
            rng.normal(size=(3, 3)),
            np.stack([np.cos(angle), np.sin(angle), 0 * angle], 1),
            rng.uniform(0.5, 3, (3, 2)),
        ],
        1,
    )
    metric = hybrid_point_quad_metric(
        torch.tensor(points, dtype=torch.float32),
        torch.tensor(normals, dtype=torch.float32),
        torch.tensor(quads, dtype=torch.float32),
    )
    for m in range(3):
        want = _numpy_metric(points[m], normals[m], quads[m])
        np.testing.assert_allclose(metric.perpendicular[m].numpy(), want[:, 0], atol=1e-5)
        np.testing.assert_allclose(metric.orientation[m].numpy(), want[:, 1], atol=1e-5)
        np.testing.assert_allclose(metric.out_of_quad[m].numpy(), want[:, 2], atol=1e-5)
        np.testing.assert_allclose(metric.total[m].numpy(), want.sum(1), atol=2e-5)
    # A point at the quad's centre with the quad's normal has metric 0.
    zero = hybrid_point_quad_metric(
        torch.tensor(quads[:, None, :3]), torch.tensor(quads[:, None, 3:6]), torch.tensor(quads)
    )
    assert torch.all(zero.total.abs() < 1e-12)


def test_weighted_mle_equals_scipy_with_binary_weights():
    rng = np.random.default_rng(1)
    x = rng.gamma(
        shape=rng.uniform(0.5, 8, (5, 1)), scale=rng.uniform(0.1, 3, (5, 1)), size=(5, 400)
    )
    w = rng.random((5, 400)) < 0.6
    shape, rate = weighted_gamma_mle(torch.tensor(x), torch.tensor(w, dtype=torch.float64))
    for i in range(5):
        a, _, scale = stats.gamma.fit(x[i][w[i]], floc=0)
        assert shape[i].item() == pytest.approx(a, rel=1e-5)
        assert rate[i].item() == pytest.approx(1 / scale, rel=1e-5)


def _gamma_mle_brentq(x: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted gamma MLE in float64: ``log a - digamma(a) = log(mean) - mean(log x)`` solved
    by scipy's bracketing root finder (independent of the Newton iteration under test)."""
    mean = (w * x).sum() / w.sum()
    s = np.log(mean) - (w * np.log(x)).sum() / w.sum()
    shape = optimize.brentq(lambda a: np.log(a) - special.digamma(a) - s, 1e-4, 1e5, xtol=1e-14)
    return shape, shape / mean


def test_weighted_mle_equals_a_root_finder_with_fractional_weights():
    # EM's M-step weighs every value by a responsibility in (0, 1), not by 0 or 1.
    rng = np.random.default_rng(4)
    x = rng.gamma(
        shape=rng.uniform(0.3, 8, (5, 1)), scale=rng.uniform(0.1, 3, (5, 1)), size=(5, 400)
    )
    w = rng.beta(0.5, 0.5, (5, 400))
    shape, rate = weighted_gamma_mle(torch.tensor(x), torch.tensor(w))
    for i in range(5):
        a, b = _gamma_mle_brentq(x[i], w[i])
        assert shape[i].item() == pytest.approx(a, rel=1e-9)
        assert rate[i].item() == pytest.approx(b, rel=1e-9)


@pytest.mark.parametrize(
    "a0, b0, a1, b1",
    [(2.0, 30.0, 4.0, 2.5), (2.0, 10.0, 1.5, 1.0), (3.0, 20.0, 0.7, 0.5)],
    ids=["separated", "overlapping", "background-shape-below-1"],
)
def test_em_converges_to_a_fixed_point_of_the_em_map(a0, b0, a1, b1):
    # One EM step computed independently (scipy densities, brentq M-step) from the returned
    # parameters gives them back: the fit is a stationary point of the mixture likelihood.
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.gamma(a0, 1 / b0, 2000), rng.gamma(a1, 1 / b1, 3000)])
    fit = fit_gamma_mixture(torch.tensor(x)[None], max_iter=5000, tol=1e-14)
    assert fit.valid.item() and fit.converged.item()
    a, b, w = (t[0].numpy() for t in (fit.shape, fit.rate, fit.weight))
    density = np.stack([w[k] * stats.gamma.pdf(x, a[k], scale=1 / b[k]) for k in range(2)])
    responsibility = density / density.sum(0)
    for k in range(2):
        shape, rate = _gamma_mle_brentq(x, responsibility[k])
        assert shape == pytest.approx(a[k], rel=1e-6)
        assert rate == pytest.approx(b[k], rel=1e-6)
        assert responsibility[k].mean() == pytest.approx(w[k], abs=1e-6)


def _two_gamma_sample(rng, n0=3000, n1=7000, a0=2.0, b0=30.0, a1=4.0, b1=2.5):
    x0 = rng.gamma(a0, 1 / b0, n0)
    x1 = rng.gamma(a1, 1 / b1, n1)
    return x0, x1


def _scipy_mixture_log_likelihood(x, fit: GammaMixtureFit, row=0):
    a, b, w = (t[row].numpy() for t in (fit.shape, fit.rate, fit.weight))
    density = sum(w[k] * stats.gamma.pdf(x, a[k], scale=1 / b[k]) for k in range(2))
    return float(np.log(density).sum())


def test_em_recovers_a_known_two_gamma_mixture():
    rng = np.random.default_rng(2)
    x0, x1 = _two_gamma_sample(rng)
    values = np.concatenate([x0, x1])
    rng.shuffle(values)
    fit = fit_gamma_mixture(torch.tensor(values)[None], max_iter=500, tol=1e-9)
    assert fit.valid.item() and fit.converged.item()
    # Each component against scipy's MLE on that component's own samples.
    for k, samples in enumerate((x0, x1)):
        a, _, scale = stats.gamma.fit(samples, floc=0)
        assert fit.shape[0, k].item() == pytest.approx(a, rel=0.1)
        assert fit.rate[0, k].item() == pytest.approx(1 / scale, rel=0.1)
    assert fit.weight[0, 0].item() == pytest.approx(0.3, abs=0.02)
    # The reported log-likelihood is the mixture's, evaluated independently by scipy ...
    ll = _scipy_mixture_log_likelihood(values, fit)
    assert fit.log_likelihood.item() == pytest.approx(ll, rel=1e-9)
    # ... and (as an MLE) at least that of the generating parameters.
    truth = np.log(
        0.3 * stats.gamma.pdf(values, 2.0, scale=1 / 30)
        + 0.7 * stats.gamma.pdf(values, 4.0, scale=1 / 2.5)
    ).sum()
    assert fit.log_likelihood.item() >= truth - 1e-6


def test_em_is_batched_independently_and_masks_work():
    rng = np.random.default_rng(3)
    rows, masks = [], []
    for i in range(4):
        x0, x1 = _two_gamma_sample(rng, 200 + 50 * i, 500, a0=1.5 + i, b0=20.0)
        row = np.concatenate([x0, x1, np.zeros(1000 - len(x0) - len(x1))])
        rows.append(row)
        masks.append(np.arange(1000) < len(x0) + len(x1))
    values = torch.tensor(np.stack(rows))
    mask = torch.tensor(np.stack(masks))
    batched = fit_gamma_mixture(values, mask)
    for i in range(4):
        alone = fit_gamma_mixture(values[i : i + 1, : int(mask[i].sum())])
        for a, b in zip(batched, alone, strict=True):
            torch.testing.assert_close(a[i : i + 1].double(), b.double(), rtol=1e-9, atol=1e-9)


def test_threshold_lies_between_the_modes_where_densities_cross():
    rng = np.random.default_rng(4)
    x0, x1 = _two_gamma_sample(rng)
    values = torch.tensor(np.concatenate([x0, x1]))[None]
    fit = fit_gamma_mixture(values)
    threshold = mixture_threshold(fit).item()
    a, b, w = (t[0].numpy() for t in (fit.shape, fit.rate, fit.weight))
    modes = (a - 1) / b
    assert modes[0] < threshold < modes[1]
    d0 = w[0] * stats.gamma.pdf(threshold, a[0], scale=1 / b[0])
    d1 = w[1] * stats.gamma.pdf(threshold, a[1], scale=1 / b[1])
    assert d0 == pytest.approx(d1, rel=1e-6)
    keep = mixture_keep_mask(fit, values)
    v = values[0].numpy()
    between = (v > a[0] / b[0]) & (v < a[1] / b[1])
    literal = w[0] * stats.gamma.pdf(v, a[0], scale=1 / b[0]) >= w[1] * stats.gamma.pdf(
        v, a[1], scale=1 / b[1]
    )
    np.testing.assert_array_equal(keep[0].numpy()[between], literal[between])
    # Most of the belongs component is kept, most of the background is not.
    assert keep[0, : len(x0)].float().mean() > 0.95
    assert keep[0, len(x0) :].float().mean() < 0.05


def _row(*values: float) -> torch.Tensor:
    return torch.tensor([values], dtype=torch.float64)


def _fit(a0, b0, w0, a1, b1) -> GammaMixtureFit:
    """A hand-set mixture (component 0 the quad's) as :func:`fit_gamma_mixture` returns one."""
    return GammaMixtureFit(
        shape=_row(a0, a1),
        rate=_row(b0, b1),
        weight=_row(w0, 1 - w0),
        log_likelihood=torch.zeros(1, dtype=torch.float64),
        num_iter=torch.zeros(1, dtype=torch.long),
        converged=torch.ones(1, dtype=torch.bool),
        valid=torch.ones(1, dtype=torch.bool),
    )


def _weighted_densities(fit: GammaMixtureFit, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b, w = (t[0].numpy() for t in (fit.shape, fit.rate, fit.weight))
    return tuple(w[k] * stats.gamma.pdf(x, a[k], scale=1 / b[k]) for k in range(2))


def test_threshold_is_clamped_to_a_mean_where_the_densities_do_not_cross_between_them():
    # A rare quad component that loses even at its own mean (0.1): the threshold is mean_0.
    losing = _fit(2.0, 20.0, 0.01, 1.0, 2.0)
    d0, d1 = _weighted_densities(losing, np.array([0.1]))
    assert d0[0] < d1[0]
    assert mixture_threshold(losing).item() == pytest.approx(0.1, rel=1e-12)
    # A rare, narrow background that the quad component still beats at its mean (2.0): the
    # threshold is mean_1.
    winning = _fit(1.0, 1.0, 0.99, 50.0, 25.0)
    d0, d1 = _weighted_densities(winning, np.array([2.0]))
    assert d0[0] > d1[0]
    assert mixture_threshold(winning).item() == pytest.approx(2.0, rel=1e-12)


def test_keep_rule_keeps_the_closest_points_when_the_background_density_diverges_at_zero():
    # Background shape 0.5: its density grows without bound towards 0, so the literal
    # per-point rule would drop the points nearest the quad; the crossing threshold keeps
    # every value up to it, and agrees with the literal rule between the two means.
    fit = _fit(3.0, 100.0, 0.3, 0.5, 1.0)  # means 0.03 and 0.5
    x = np.geomspace(1e-7, 3.0, 2000)
    keep = mixture_keep_mask(fit, torch.tensor(x)[None])[0].numpy()
    d0, d1 = _weighted_densities(fit, x)
    literal = d0 >= d1
    threshold = mixture_threshold(fit).item()
    assert 0.03 < threshold < 0.5
    np.testing.assert_array_equal(keep, x <= threshold)
    assert not literal[0] and keep[x <= 0.03].all()  # the literal rule drops 1e-7
    between = (x > 0.03) & (x < 0.5)
    np.testing.assert_array_equal(keep[between], literal[between])


def test_degenerate_inputs_never_nan():
    rng = np.random.default_rng(5)
    n = 500
    good = np.concatenate(_two_gamma_sample(rng, 150, 350))
    rows = np.stack(
        [
            good,
            np.full(n, 0.3),  # all equal
            rng.gamma(2.0, 0.1, n),  # only a few of them masked in, below
            np.zeros(n),  # zeros everywhere
            np.where(rng.random(n) < 0.5, 0.0, rng.gamma(3.0, 0.5, n)),  # half exact zeros
            rng.gamma(2.0, 0.1, n),  # fully masked
        ]
    )
    mask = np.ones_like(rows, dtype=bool)
    mask[2, 5:] = False
    mask[5] = False
    values, mask_t = torch.tensor(rows), torch.tensor(mask)
    fit = fit_gamma_mixture(values, mask_t)
    for field in fit:
        assert not torch.isnan(field.double()).any()
    assert torch.isfinite(
        torch.cat([fit.shape, fit.rate, fit.weight, fit.log_likelihood[:, None]], 1)
    ).all()
    assert fit.valid.tolist()[:4] == [True, False, False, False]
    assert not fit.valid[5]
    assert not (fit.converged & ~fit.valid).any()
    keep = mixture_keep_mask(fit, values, mask_t)
    assert not keep[5].any()
    threshold = mixture_threshold(fit)
    assert not torch.isnan(threshold).any()
    # float32 input works too and gives the same result.
    fit32 = fit_gamma_mixture(values[:1].float())
    assert fit32.valid.item()
    torch.testing.assert_close(fit32.shape, fit.shape[:1], rtol=1e-4, atol=1e-6)


def test_size_from_uniform_rectangle():
    rng = np.random.default_rng(6)
    w, h, n = 4.0, 2.5, 3000
    angle = 0.7
    normal = np.array([np.cos(angle), np.sin(angle), 0.0])
    tangent = np.array([normal[1], -normal[0], 0.0])
    center = np.array([1.0, -2.0, 1.4])
    rows = 32
    u = rng.uniform(-w / 2, w / 2, (rows, n))
    v = rng.uniform(-h / 2, h / 2, (rows, n))
    points = center + u[..., None] * tangent + v[..., None] * np.array([0, 0, 1.0])
    normals = np.broadcast_to(normal, points.shape)
    quad = np.concatenate([center + 0.3, normal, [1.0, 1.0]])
    quads = torch.tensor(np.tile(quad, (rows, 1)))
    refined = refine_quads_from_points(
        torch.tensor(points),
        torch.tensor(normals.copy()),
        torch.ones(rows, n, dtype=torch.bool),
        quads,
        16,
        torch.Generator().manual_seed(0),
    ).numpy()
    # mean_i q(tau_i) / tau_i is unbiased for the uniform model (so the factor 2 is right) but
    # heavy-tailed through small tau_i: check the mean tightly and the spread loosely.
    for column, truth in ((6, w), (7, h)):
        error = refined[:, column] / truth - 1
        assert abs(error.mean()) < 0.01
        assert np.median(np.abs(error)) < 0.03
        assert np.abs(error).max() < 0.2
    np.testing.assert_allclose(refined[:, :3], np.broadcast_to(center, (rows, 3)), atol=0.05)
    np.testing.assert_allclose(np.abs(refined[:, 3:6] @ normal), 1.0, atol=1e-9)
    # Nothing kept: the teacher quad comes back unchanged.
    none = refine_quads_from_points(
        torch.tensor(points[:1]),
        torch.tensor(normals[:1].copy()),
        torch.zeros(1, n, dtype=torch.bool),
        quads[:1],
        4,
    )
    torch.testing.assert_close(none, quads[:1])


PERTURBED_WALL = np.array([0.08, 0.25, 1.1, np.cos(0.1), np.sin(0.1), 0.0, 3.4, 2.1])


def _refine_room(gmf_filter: str):
    rng = np.random.default_rng(7)
    points, normals = _room_points(rng)
    config = SemiConfig(gmf_filter=gmf_filter)
    return config, refine_quads(
        torch.tensor(points[None], dtype=torch.float32),
        torch.tensor(normals[None], dtype=torch.float32),
        None,
        torch.tensor(PERTURBED_WALL[None], dtype=torch.float32),
        config,
        torch.Generator().manual_seed(0),
    )


def test_mixture_refinement_moves_a_perturbed_wall_towards_the_truth():
    config, result = _refine_room("mixture")
    perturbed = PERTURBED_WALL
    assert result.valid.item()
    assert result.num_kept.item() >= config.gmf_min_points
    refined = result.quads[0].double().numpy()
    assert np.linalg.norm(refined[:3] - TRUE_WALL[:3]) < 0.5 * np.linalg.norm(
        perturbed[:3] - TRUE_WALL[:3]
    )
    assert _angle_deg(refined[3:6], TRUE_WALL[3:6]) < 0.5 * _angle_deg(
        perturbed[3:6], TRUE_WALL[3:6]
    )
    assert (
        np.abs(refined[6:] - TRUE_WALL[6:]).sum()
        < 0.5 * np.abs(perturbed[6:] - TRUE_WALL[6:]).sum()
    )
    assert np.isfinite(result.threshold.item())


def test_mixture_filter_beats_the_fixed_epsilon_on_a_cluttered_room():
    # Table 5's claim on one synthetic room: a plane-distance epsilon also keeps the floor and
    # the adjacent wall's strips near the (infinite) plane, the hybrid metric + mixture does not.
    _, mixture = _refine_room("mixture")
    _, fixed = _refine_room("fixed")
    assert fixed.valid.item() and fixed.threshold.item() == pytest.approx(0.2)
    errors = [
        np.linalg.norm(r.quads[0, :3].double().numpy() - TRUE_WALL[:3]) for r in (mixture, fixed)
    ]
    assert errors[0] < errors[1]


def test_refine_quads_flags_an_empty_neighbourhood():
    rng = np.random.default_rng(8)
    points = rng.uniform(-5, 5, (1, 400, 3))
    normals = rng.normal(size=(1, 400, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    quad = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0]])
    result = refine_quads(
        torch.tensor(points, dtype=torch.float32),
        torch.tensor(normals, dtype=torch.float32),
        None,
        quad,
        SemiConfig(),
    )
    # Invalid for the reason it should be: fewer than gmf_min_points kept.
    assert result.num_kept.item() < SemiConfig().gmf_min_points
    assert not result.valid.item()
    assert torch.isfinite(result.quads).all()


@pytest.mark.parametrize("rule", ["quantile", "extent"])
def test_refit_follows_a_rigid_motion_of_the_scene_and_ignores_the_quads_normal_sign(rule):
    # A turn about z plus a shift applied to points, normals and the teacher quad moves the
    # refined quad the same way (the metric and both size rules are rigid-motion
    # invariant); the teacher quad's normal reversed gives the same quad, reversed.
    rng = np.random.default_rng(11)
    points, normals = _room_points(rng)
    quad = TRUE_WALL.copy()
    quad[[0, 1, 6]] = 0.08, 0.3, 3.0
    quad[3:5] = np.cos(0.1), np.sin(0.1)
    turn, shift = 0.7, np.array([1.5, -2.0, 0.3])
    rotation = np.array(
        [[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]]
    )

    def moved(q):
        return np.concatenate([rotation @ q[:3] + shift, rotation @ q[3:6], q[6:]])

    config = SemiConfig(gmf_size_rule=rule)

    def refit(p, n, q):
        result = refine_quads(
            torch.tensor(p)[None],
            torch.tensor(n)[None],
            None,
            torch.tensor(q)[None],
            config,
            torch.Generator().manual_seed(0),
        )
        assert result.valid.item()
        return result.quads[0].numpy(), result.num_kept.item()

    base, kept = refit(points, normals, quad)
    after, kept_after = refit(points @ rotation.T + shift, normals @ rotation.T, moved(quad))
    assert kept_after == kept > 1000
    np.testing.assert_allclose(after, moved(base), atol=1e-9)
    reversed_quad = quad.copy()
    reversed_quad[3:6] *= -1
    flipped, kept_flipped = refit(points, normals, reversed_quad)
    assert kept_flipped == kept
    np.testing.assert_allclose(flipped[3:6], -base[3:6], atol=1e-12)
    np.testing.assert_allclose(flipped[[0, 1, 2, 6, 7]], base[[0, 1, 2, 6, 7]], atol=1e-12)


def _hemisphere_metric_total(points, normals, quad):
    """Eqs. (4)-(7) summed, with each normal first turned into the quad normal's hemisphere."""
    flipped = normals * np.where(normals @ quad[3:6] < 0, -1.0, 1.0)[:, None]
    return _numpy_metric(points, flipped, quad).sum(1)


@pytest.mark.parametrize("num_candidates, expected", [(1000, 1000), (10000, 4000)])
def test_mixture_sees_the_nearest_candidates_by_the_hybrid_metric(num_candidates, expected):
    rng = np.random.default_rng(9)
    points, normals = _room_points(rng, 2000, 2000)
    kept = filter_quad_points(
        torch.tensor(points[None]),
        torch.tensor(normals[None]),
        None,
        torch.tensor(TRUE_WALL[None]),
        SemiConfig(gmf_num_candidates=num_candidates),  # 10000: all 4000 points
    )
    assert kept.points.shape == (1, expected, 3) and kept.keep.shape == (1, expected)
    # The candidates are the `expected` smallest float64 metric values (rows keep no order).
    reference = np.sort(_hemisphere_metric_total(points, normals, TRUE_WALL))[:expected]
    chosen = _hemisphere_metric_total(kept.points[0].numpy(), kept.normals[0].numpy(), TRUE_WALL)
    np.testing.assert_allclose(np.sort(chosen), reference, atol=1e-9)
    assert kept.fit_ok.item() and 0 < int(kept.keep.sum()) < expected


def test_filter_ignores_the_sign_of_point_normals():
    # Estimated normals have no sign: flipping any of them changes neither the candidates
    # nor the verdict, and the normals handed on all face the quad normal's way.
    rng = np.random.default_rng(10)
    points, normals = _room_points(rng, 2000, 2000)
    signs = rng.choice([-1.0, 1.0], (len(points), 1))
    config = SemiConfig(gmf_num_candidates=1000)
    runs = [
        filter_quad_points(
            torch.tensor(points[None]),
            torch.tensor(n[None]),
            None,
            torch.tensor(TRUE_WALL[None]),
            config,
        )
        for n in (normals, normals * signs)
    ]
    torch.testing.assert_close(runs[0].points, runs[1].points)
    torch.testing.assert_close(runs[0].normals, runs[1].normals)
    assert torch.equal(runs[0].keep, runs[1].keep) and runs[0].keep.any()
    facing = runs[1].normals[0].numpy() @ TRUE_WALL[3:6]
    assert (facing >= 0).all()


def test_candidate_cap_and_fixed_mask():
    rng = np.random.default_rng(9)
    points, normals = _room_points(rng, 2000, 2000)
    perpendicular = torch.tensor([[0.1, 0.2, 0.3]])
    assert fixed_epsilon_keep_mask(perpendicular, 0.2).tolist() == [[True, True, False]]
    # The fixed filter ignores the cap: it keeps every point within epsilon of the plane.
    fixed = filter_quad_points(
        torch.tensor(points[None]),
        torch.tensor(normals[None]),
        None,
        torch.tensor(TRUE_WALL[None]),
        SemiConfig(gmf_filter="fixed", gmf_num_candidates=1000),
    )
    distance = np.abs((points - TRUE_WALL[:3]) @ TRUE_WALL[3:6])  # float64 numpy
    assert fixed.keep.shape == (1, len(points))
    assert int(fixed.keep.sum()) == int((distance <= 0.2).sum()) > 1000


def test_pseudo_label_refit_steps_with_reach_grow_a_short_teacher_quad():
    # A teacher quad on TRUE_WALL covering 2 of its 4 m: the single refit (the paper's) can
    # only keep points inside it; three steps with a 0.5 m reach find the wall's far end.
    rng = np.random.default_rng(5)
    points, normals = _room_points(rng)
    short = TRUE_WALL.copy()
    short[1], short[6] = 0.6, 2.0
    request = RefineRequest(
        "scan", 0, short.astype(np.float32), points.astype(np.float32), normals.astype(np.float32)
    )
    single = refine_request(request, SemiConfig(gmf_size_rule="extent"))
    grown = refine_request(
        request, SemiConfig(gmf_size_rule="extent", gmf_refit_steps=3, gmf_reach=0.5)
    )
    assert single.quad is not None and grown.quad is not None
    assert _worst_corner(single.quad) > 0.8  # still ~1 m short
    assert _worst_corner(grown.quad) < 0.5 * _worst_corner(single.quad)
    assert grown.num_kept > single.num_kept  # the wall points past the short quad's end


def test_select_quad_to_refine():
    scores = torch.tensor([0.05, 0.5, 0.02, 0.9, 0.1])
    g = torch.Generator().manual_seed(0)
    picks = {select_quad_to_refine(scores, 0.1, g) for _ in range(50)}
    assert picks == {1, 3}
    assert select_quad_to_refine(torch.tensor([0.01, 0.1]), 0.1) is None


def test_quad_pick_rules_draw_from_the_quads_above_the_threshold_as_they_say():
    scores = torch.tensor([0.05, 0.2, 0.02, 0.6, 0.1, 0.2])
    above = np.array([1, 3, 5])
    assert select_quad_to_refine(scores, 0.1, rule="best") == 3
    assert select_quad_to_refine(torch.tensor([0.01, 0.1]), 0.1, rule="weighted") is None
    n = 6000
    for rule, expected in (("uniform", np.full(3, 1 / 3)), ("weighted", np.array([0.2, 0.6, 0.2]))):
        g = torch.Generator().manual_seed(1)
        picks = np.array([select_quad_to_refine(scores, 0.1, g, rule) for _ in range(n)])
        assert set(picks) == set(above)
        counts = np.array([(picks == q).sum() for q in above])
        # Pearson's chi-square against the rule's own probabilities: 2 degrees of freedom,
        # p = 1e-4 at 18.4.
        chi2 = float(((counts - n * expected) ** 2 / (n * expected)).sum())
        assert chi2 < 18.4, (rule, counts)
    with pytest.raises(ValueError, match="pick rule"):
        select_quad_to_refine(scores, 0.1, rule="top")


def test_refiner_protocol_and_bank():
    rng = np.random.default_rng(10)
    points, normals = _room_points(rng, 1500, 2000)
    quad = np.array([0.05, 0.1, 1.2, 1.0, 0.0, 0.0, 3.6, 2.3], dtype=np.float32)
    config = SemiConfig()
    refiner = InProcessRefiner(config, seed=0)
    assert isinstance(refiner, PseudoLabelRefiner)
    requests = [
        RefineRequest("scan_a", 10, quad, points.astype(np.float32), normals.astype(np.float32)),
        RefineRequest(
            "scan_b", 10, quad, points[:100].astype(np.float32), normals[:100].astype(np.float32)
        ),
    ]
    refiner.submit(requests)
    assert refiner.queue_depth == 0
    results = refiner.poll()
    assert [r.scan_id for r in results] == ["scan_a", "scan_b"]
    assert refiner.poll() == []
    good, bad = results
    assert good.quad is not None and good.quad.shape == (8,) and good.num_kept >= 300
    assert np.linalg.norm(good.quad[:3] - TRUE_WALL[:3]) < np.linalg.norm(quad[:3] - TRUE_WALL[:3])
    assert bad.quad is None and good.seconds > 0
    assert all(np.array_equal(r.teacher_quad, quad) for r in results)  # y_T travels with y_TR
    # The pure function behind both refiners gives the same answer from the same generator.
    again = refine_request(requests[0], config, torch.Generator().manual_seed(0))
    np.testing.assert_array_equal(again.quad, good.quad)
    refiner.close()

    bank = PseudoLabelBank()
    assert bank.update(results) == 1
    assert bank.lookup("scan_b") is None
    newer = RefinedQuad("scan_a", 20, good.quad + 1, 400, 0.1, quad)
    older = RefinedQuad("scan_a", 5, good.quad - 1, 400, 0.1, quad)
    failed = RefinedQuad("scan_a", 30, None, 3, 0.1, quad)
    before = bank.digest()
    bank.update([newer, older, failed])
    assert bank.lookup("scan_a") is newer
    other = PseudoLabelBank()
    other.update([older, newer])  # same labels in another order: same digest
    assert other.digest() == bank.digest() != before
    assert bank.lookup("scan_a", min_teacher_step=25) is None
    assert len(bank) == 1 and "scan_a" in bank


@pytest.mark.parametrize("refit_steps", [1, 2])
def test_batched_refits_are_the_one_by_one_refits_bit_for_bit(refit_steps):
    rng = np.random.default_rng(12)
    points, normals = _room_points(rng, 1500, 2000)
    points, normals = points.astype(np.float32), normals.astype(np.float32)
    requests = []
    # Three scenes of one size (a training step's), then one of another size, one too small
    # to give a label, and two more of the first size: four batches of the loop's order.
    for i, size in enumerate([3500, 3500, 3500, 2000, 60, 3500, 3500]):
        quad = np.array([0.05, 0.1, 1.2, 1.0, 0.0, 0.0, 3.6, 2.3], dtype=np.float32)
        quad[:3] += rng.normal(0, 0.05, 3).astype(np.float32)
        pick = rng.permutation(len(points))[:size]
        requests.append(RefineRequest(f"scan_{i}", 7, quad, points[pick], normals[pick]))
    # The quantile size rule draws K_s taus per refit: their order matters.
    config = SemiConfig(gmf_num_candidates=1024, gmf_refit_steps=refit_steps, gmf_reach=0.2)
    loop_generator = torch.Generator().manual_seed(5)
    one_by_one = [refine_request(r, config, loop_generator) for r in requests]
    batched_generator = torch.Generator().manual_seed(5)
    batched = refine_requests(requests, config, batched_generator)
    assert [r.scan_id for r in batched] == [r.scan_id for r in requests]
    for alone, together in zip(one_by_one, batched, strict=True):
        assert alone.num_kept == together.num_kept
        if alone.quad is None:
            assert together.quad is None
        else:
            np.testing.assert_array_equal(together.quad, alone.quad)
    assert one_by_one[4].quad is None and sum(r.quad is not None for r in one_by_one) == 6
    # Both drew the same taus, no more: the refits after these stay the same too.
    assert torch.equal(batched_generator.get_state(), loop_generator.get_state())
    # And each is the refit of its scan alone, through the (N, 3) one-scan path.
    alone_generator = torch.Generator().manual_seed(5)
    for r, together in zip(requests, batched, strict=True):
        refit = refine_walls_iteratively(
            torch.from_numpy(r.points),
            torch.from_numpy(r.normals),
            torch.from_numpy(r.quad)[None],
            config,
            refit_steps,
            config.gmf_reach,
            alone_generator,
        )
        if together.quad is not None:
            np.testing.assert_array_equal(refit.quads[0].numpy(), together.quad)


def test_request_generator_keys_a_refits_draws_by_seed_scan_and_step():
    rng = np.random.default_rng(11)
    points, normals = _room_points(rng, 1500, 2000)
    quad = np.array([0.05, 0.1, 1.2, 1.0, 0.0, 0.0, 3.6, 2.3], dtype=np.float32)
    config = SemiConfig()  # the quantile size rule: sizes depend on the draws of tau

    def request(scan_id: str, step: int) -> RefineRequest:
        return RefineRequest(
            scan_id, step, quad, points.astype(np.float32), normals.astype(np.float32)
        )

    def sizes(seed: int, scan_id: str, step: int) -> np.ndarray:
        r = request(scan_id, step)
        return refine_request(r, config, request_generator(seed, r)).quad[6:8]

    first = sizes(3, "scan_a", 10)
    # A fresh generator for the same request (another process, order or retry) draws alike.
    np.testing.assert_array_equal(sizes(3, "scan_a", 10), first)
    np.testing.assert_array_equal(
        request_generator(3, request("scan_a", 10)).get_state(),
        request_generator(3, request("scan_a", 10)).get_state(),
    )
    # Each key moves the draws: another seed, scan or step gives other size quantiles.
    for other in [sizes(4, "scan_a", 10), sizes(3, "scan_b", 10), sizes(3, "scan_a", 11)]:
        assert not np.array_equal(other, first)
        np.testing.assert_allclose(other, first, rtol=0.1)  # the same wall, other tau


SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REAL_SCAN = SHARED_DATA / "scannet_sample" / "scene0000_00"


def _plane_quad(wall_points: np.ndarray) -> np.ndarray:
    """Least-squares wall quad of one labelled wall instance (numpy SVD, float64)."""
    center = wall_points.mean(0)
    normal = np.linalg.svd(wall_points - center, full_matrices=False)[2][2].copy()
    normal[2] = 0.0
    normal /= np.linalg.norm(normal)
    tangent = np.array([normal[1], -normal[0], 0.0])
    width = np.ptp((wall_points - center) @ tangent)
    return np.concatenate([center, normal, [width, np.ptp(wall_points[:, 2])]])


@pytest.mark.slow
@pytest.mark.skipif(not REAL_SCAN.with_name("scene0000_00_vert.npy").exists(), reason="no data")
def test_refinement_on_real_scannet_walls():
    """Perturbed quads of the four largest human-labelled walls of a real scan (open3d
    normals) come back closer to the labelled wall points' plane."""
    o3d = pytest.importorskip("open3d")
    folder = REAL_SCAN.parent
    points = np.load(folder / "scene0000_00_vert.npy")[:, :3].astype(np.float64)
    semantic = np.load(folder / "scene0000_00_sem_label.npy")
    instance = np.load(folder / "scene0000_00_ins_label.npy")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    normals = np.asarray(cloud.normals)
    ids, counts = np.unique(instance[semantic == 1], return_counts=True)  # NYU40 wall = 1
    yaw = np.radians(5.0)
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    config = SemiConfig(gmf_num_candidates=5000)
    plane_errors = []
    for wall_id in ids[np.argsort(-counts)][:4]:
        wall = points[(instance == wall_id) & (semantic == 1)]
        truth = _plane_quad(wall)
        perturbed = truth.copy()
        perturbed[3:6] = rotation @ truth[3:6]
        perturbed[:3] += 0.1 * truth[3:6] + np.array([0.0, 0.0, 0.1])
        perturbed[6:] *= np.array([0.8, 1.15])
        result = refine_quads(
            torch.tensor(points[None], dtype=torch.float32),
            torch.tensor(normals[None], dtype=torch.float32),
            None,
            torch.tensor(perturbed[None], dtype=torch.float32),
            config,
            torch.Generator().manual_seed(0),
        )
        assert result.valid.item()
        refined = result.quads[0].double().numpy()

        before = np.median(np.abs((wall - perturbed[:3]) @ perturbed[3:6]))
        after = np.median(np.abs((wall - refined[:3]) @ refined[3:6]))
        plane_errors.append((before, after))
        angle = _angle_deg(refined[3:6], truth[3:6])
        assert angle < 0.5 * _angle_deg(perturbed[3:6], truth[3:6]), (wall_id, angle)
    # Furniture against a wall can pull one centre off the plane; on average the plane improves.
    before, after = np.mean(plane_errors, axis=0)
    assert after < 0.8 * before, plane_errors


def _numpy_extent(points, normals, trim):
    """The extent rule in float64 numpy: mean horizontal normal, trimmed ends, median depth."""
    n = normals.sum(0)
    n[2] = 0
    n /= np.linalg.norm(n)
    t = np.array([n[1], -n[0], 0.0])
    along, across, z = points @ t, points @ n, points[:, 2]
    q = lambda v, p: np.quantile(v, p, method="nearest")  # noqa: E731
    start, end, bottom, top = q(along, trim), q(along, 1 - trim), q(z, trim), q(z, 1 - trim)
    center = n * q(across, 0.5) + t * (start + end) / 2
    center[2] = (bottom + top) / 2
    return np.concatenate([center, n, [end - start, top - bottom]])


def test_extent_rule_matches_numpy_and_ignores_the_rest():
    rng = np.random.default_rng(11)
    points = rng.uniform([-1, -3, 0], [1, 3, 3], (2, 501, 3))
    normals = rng.normal([0.6, 0.8, 0], 0.2, (2, 501, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    keep = rng.random((2, 501)) < 0.7
    quads = torch.tensor(rng.normal(size=(2, 8)), dtype=torch.float32)
    got = extent_quads_from_points(
        torch.tensor(points), torch.tensor(normals), torch.tensor(keep), quads, trim=0.05
    )
    for i in range(2):
        expected = _numpy_extent(points[i][keep[i]], normals[i][keep[i]], 0.05)
        np.testing.assert_allclose(got[i].numpy(), expected, atol=1e-5)
    # Nothing kept: the input quad comes back.
    none = extent_quads_from_points(
        torch.tensor(points[:1]), torch.tensor(normals[:1]), torch.zeros(1, 501).bool(), quads[:1]
    )
    torch.testing.assert_close(none, quads[:1])


def test_extent_rule_is_not_biased_by_uneven_coverage():
    # A 4 m wall whose left half holds 4x the points of its right half (a wall half hidden
    # behind furniture looks like this): the extent rule still spans it, Sec. III-B's mean
    # centre and quantile width do not.
    rng = np.random.default_rng(5)
    y = np.concatenate([rng.uniform(-2, 0, 4000), rng.uniform(0, 2, 1000)])
    points = np.stack([np.zeros_like(y), y, rng.uniform(0, 2.5, y.size)], 1)[None]
    normals = np.tile([1.0, 0.0, 0.0], (1, y.size, 1))
    keep = torch.ones(1, y.size, dtype=torch.bool)
    quad = torch.tensor(TRUE_WALL[None], dtype=torch.float64)
    args = torch.tensor(points), torch.tensor(normals), keep, quad
    extent = extent_quads_from_points(*args)[0].numpy()
    paper = refine_quads_from_points(*args, 16, torch.Generator().manual_seed(0))[0].numpy()
    # The 2 % trimmed at each end: 100 of the 5000 points, 0.05 m of the dense end (2000 per
    # m) and 0.2 m of the sparse one (500 per m), so it spans y in [-1.95, 1.8]. Tolerances:
    # about 3 s.d. of the 2 % order statistics (0.005 m dense, 0.02 m sparse).
    assert extent[6] == pytest.approx(3.75, abs=0.07)
    assert extent[1] == pytest.approx(-0.075, abs=0.035)
    assert abs(paper[1]) > 0.5  # the mean is pulled 0.6 m to the dense half


def _worst_corner(quad, wall=TRUE_WALL) -> float:
    return float(corner_distance_matrix(np.asarray(quad)[None], wall[None])[0, 0])


def test_iterative_refit_grows_a_short_quad_to_its_wall():
    # A prediction on TRUE_WALL that covers only half of it, shifted along it: its corners
    # are ~1 m off. Each refit takes in the wall points just past its edges.
    rng = np.random.default_rng(3)
    points, normals = _room_points(rng)
    short = TRUE_WALL.copy()
    short[1], short[6] = 0.6, 2.0
    config = SemiConfig(gmf_size_rule="extent")

    def refit(steps: int) -> np.ndarray:
        return (
            refine_walls_iteratively(
                torch.tensor(points, dtype=torch.float32),
                torch.tensor(normals, dtype=torch.float32),
                torch.tensor(short[None], dtype=torch.float32),
                config,
                steps,
            )
            .quads[0]
            .numpy()
        )

    # The quad's far end is 1.6 m short of the wall's: it grows by the 0.5 m reach per step.
    errors = [_worst_corner(refit(steps)) for steps in (0, 1, 2, 5)]
    assert errors[0] > errors[1] > errors[2] > errors[3]
    assert errors[3] < 0.2  # within the metric's 0.4 m with room to spare
    # A quad overshooting the wall shrinks back to its points in one step.
    long = TRUE_WALL.copy()
    long[6] = 5.5
    config_long = (
        refine_walls_iteratively(
            torch.tensor(points, dtype=torch.float32),
            torch.tensor(normals, dtype=torch.float32),
            torch.tensor(long[None], dtype=torch.float32),
            config,
            1,
        )
        .quads[0]
        .numpy()
    )
    assert _worst_corner(long) > 0.7 and _worst_corner(config_long) < 0.2


def test_iterative_refit_of_one_step_without_reach_is_the_single_refit():
    rng = np.random.default_rng(4)
    points, normals = _room_points(rng)
    quads = np.stack([TRUE_WALL, TRUE_WALL + np.array([0, 0.3, 0, 0, 0, 0, -1.0, 0])])
    args = (
        torch.tensor(points, dtype=torch.float32)[None].expand(2, -1, -1),
        torch.tensor(normals, dtype=torch.float32)[None].expand(2, -1, -1),
        None,
        torch.tensor(quads, dtype=torch.float32),
        SemiConfig(gmf_size_rule="extent"),
    )
    single = refine_quads(*args)
    iterated = refine_walls_iteratively(
        args[0][0], args[1][0], args[3], args[4], steps=1, reach=0.0
    )
    for a, b in zip(single, iterated, strict=True):
        assert torch.equal(a, b)
    assert iterated.valid.all()
    # No step: nothing is a pseudo-label, the input comes back unchanged.
    none = refine_walls_iteratively(args[0][0], args[1][0], args[3], args[4], steps=0)
    assert not none.valid.any() and torch.equal(none.quads, args[3])


def test_the_bank_goes_through_a_weights_only_checkpoint_unchanged(tmp_path):
    quad = np.arange(8, dtype=np.float32)
    labels = [
        RefinedQuad("scan_b", 7, quad + 1, 120, 0.5, quad),
        RefinedQuad("scan_a", 9, quad + 2, 300, 0.25, quad - 1),
    ]
    bank = PseudoLabelBank()
    bank.update(labels)
    path = tmp_path / "bank.pt"
    torch.save({"bank": bank.state()}, path)
    restored = PseudoLabelBank()
    restored.update([RefinedQuad("scan_c", 1, quad, 50, 0.1, quad)])  # replaced, not merged
    restored.restore(torch.load(path, weights_only=True)["bank"])
    assert restored.digest() == bank.digest() and len(restored) == 2
    for label in labels:
        back = restored.lookup(label.scan_id)
        assert (back.scan_id, back.teacher_step, back.num_kept, back.seconds) == (
            label.scan_id,
            label.teacher_step,
            label.num_kept,
            label.seconds,
        )
        np.testing.assert_array_equal(back.quad, label.quad)
        np.testing.assert_array_equal(back.teacher_quad, label.teacher_quad)
        assert back.quad.dtype == np.float32
