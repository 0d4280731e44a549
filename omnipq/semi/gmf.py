"""Gamma Mixture Filtering (Sec. III-B, Eqs. (4)-(8)): re-estimate a teacher quad from the
scan points that a two-component gamma mixture over the hybrid point-quad metric assigns
to it. Batched over M quads at once; the mixture fit runs in float64.

Components are gamma distributions with shape ``a`` and rate ``b``,
``P(x | a, b) = b^a x^(a-1) exp(-b x) / Gamma(a)``; the paper prints a Beta density by
mistake (reference notes), the cited pointly-supervised work fits gammas. Component 0
(smaller mean) is "belongs to the quad", component 1 the background.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from omnipq.config import QUAD_PICK_RULES, SemiConfig

# Values are clamped here before logs: a metric of exactly 0 has no gamma log-density.
VALUE_EPS = 1e-6
# Shape bounds keep lgamma/digamma finite when a component collapses onto equal values.
MIN_SHAPE = 1e-3
MAX_SHAPE = 1e6
# Fewer masked values than this cannot support five free parameters: the fit is flagged.
MIN_FIT_POINTS = 10
_NUM_NEWTON_STEPS = 5
_NUM_KMEANS_STEPS = 10
_NUM_BISECTION_STEPS = 60


class HybridMetric(NamedTuple):
    """Point-quad distances, each (M, N).

    Fields:
        perpendicular: Eq. (4) ``|(c_p - c_T) . n_T|``.
        orientation: Eq. (5) ``|1 - n_p . n_T|``.
        out_of_quad: Eq. (6) ``||ReLU((w_p, h_p) - s_T / 2)||_1``.
        total: Eq. (7) the sum of the three.
    """

    perpendicular: torch.Tensor
    orientation: torch.Tensor
    out_of_quad: torch.Tensor
    total: torch.Tensor


class GammaMixtureFit(NamedTuple):
    """A two-gamma mixture per quad (component 0 = smaller mean = belongs to the quad).

    Fields:
        shape: (M, 2) a > 0.
        rate: (M, 2) b > 0.
        weight: (M, 2) mixture weights, summing to 1.
        log_likelihood: (M,) sum over masked values of log P(x), at the returned parameters.
        num_iter: (M,) EM iterations run.
        converged: (M,) bool, the log-likelihood change per value fell below ``tol``.
        valid: (M,) bool; False for a degenerate input (too few values, all values equal,
            an empty component, anything non-finite). Invalid rows hold finite placeholder
            parameters (one exponential component, weights (1, 0)).
    """

    shape: torch.Tensor
    rate: torch.Tensor
    weight: torch.Tensor
    log_likelihood: torch.Tensor
    num_iter: torch.Tensor
    converged: torch.Tensor
    valid: torch.Tensor

    @property
    def mean(self) -> torch.Tensor:
        """(M, 2) component means a / b."""
        return self.shape / self.rate


class Refinement(NamedTuple):
    """GMF output for M teacher quads.

    Fields:
        quads: (M, 8) refined ``[c, n, w, h]`` (the input quad where nothing was kept).
        valid: (M,) bool, enough kept points and a non-degenerate fit; only valid rows are
            pseudo-labels.
        num_kept: (M,) long, points kept by the filter.
        threshold: (M,) the metric value where the two weighted component densities cross
            (mixture filter) or epsilon (fixed filter); +inf for a degenerate fit.
    """

    quads: torch.Tensor
    valid: torch.Tensor
    num_kept: torch.Tensor
    threshold: torch.Tensor


class KeptPoints(NamedTuple):
    """The filter's verdict on each quad's candidate points.

    Fields:
        points: (M, K, 3) the candidates (mixture: the K nearest points by the hybrid
            metric; fixed: every point).
        normals: (M, K, 3) their normals, turned into the quad normal's hemisphere.
        keep: (M, K) bool, the points the filter assigns to the quad.
        threshold: (M,) the metric threshold used (see :class:`Refinement`).
        fit_ok: (M,) bool, a non-degenerate mixture fit (always True for the fixed filter).
    """

    points: torch.Tensor
    normals: torch.Tensor
    keep: torch.Tensor
    threshold: torch.Tensor
    fit_ok: torch.Tensor


# --------------------------------------------------------------------------- metric


def _horizontal_axis(normal: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3) ``x_hat = n x z_hat / ||n x z_hat||``, ``(n_y, -n_x, 0)`` unit."""
    axis = torch.stack([normal[..., 1], -normal[..., 0], torch.zeros_like(normal[..., 0])], dim=-1)
    return axis / torch.linalg.vector_norm(axis, dim=-1, keepdim=True).clamp(min=1e-12)


def hybrid_point_quad_metric(
    points: torch.Tensor, normals: torch.Tensor, quads: torch.Tensor
) -> HybridMetric:
    """Eqs. (4)-(7) between every point and its quad.

    Args:
        points: (M, N, 3).
        normals: (M, N, 3) unit point normals (signs as given; see :func:`refine_quads`).
        quads: (M, 8) ``[c, n, w, h]``.
    Returns:
        :class:`HybridMetric` of (M, N) tensors.
    """
    center = quads[:, None, 0:3]  # (M, 1, 3)
    normal = quads[:, None, 3:6]
    normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True).clamp(min=1e-12)
    half_size = quads[:, None, 6:8] / 2  # (M, 1, 2)
    offset = points - center  # (M, N, 3)
    perpendicular = (offset * normal).sum(-1).abs()  # Eq. (4)
    orientation = (1.0 - (normals * normal).sum(-1)).abs()  # Eq. (5)
    w_p = (offset * _horizontal_axis(normal)).sum(-1).abs()
    h_p = offset[..., 2].abs()  # z_hat = (0, 0, 1)
    # Eq. (6) with s_T / 2: w_p and h_p are distances from the centre, so the quad's edges are
    # at half its width and height; the literal ReLU((w_p, h_p) - s_T) would accept points up
    # to a whole extra half-quad beyond every edge.
    out_of_quad = torch.relu(torch.stack([w_p, h_p], dim=-1) - half_size).sum(-1)
    return HybridMetric(
        perpendicular=perpendicular,
        orientation=orientation,
        out_of_quad=out_of_quad,
        total=perpendicular + orientation + out_of_quad,  # Eq. (7)
    )


# --------------------------------------------------------------------------- gamma mixture


def gamma_log_pdf(x: torch.Tensor, shape: torch.Tensor, rate: torch.Tensor) -> torch.Tensor:
    """``log P(x | a, b)`` of the shape/rate gamma; broadcasting, ``x > 0``."""
    return shape * rate.log() - torch.lgamma(shape) + (shape - 1.0) * x.log() - rate * x


def _weighted_gamma_mle_from_stats(
    mean: torch.Tensor, mean_log: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Shape and rate from the weighted sufficient statistics (any matching shapes)."""
    # log(mean) - mean(log x) >= 0 by Jensen; 0 only for identical values (shape -> inf).
    s = (mean.log() - mean_log).clamp(min=1e-12)
    # Minka (2002) closed-form start, within ~1.5 % of the root for every s.
    shape = (3.0 - s + ((s - 3.0).square() + 24.0 * s).sqrt()) / (12.0 * s)
    shape = shape.clamp(MIN_SHAPE, MAX_SHAPE)
    for _ in range(_NUM_NEWTON_STEPS):
        # Minka's Newton step on 1/a for g(a) = log a - digamma(a) - s = 0 (quadratic
        # convergence from the start above; stays positive unlike plain Newton on a).
        g = shape.log() - torch.digamma(shape) - s
        g_prime = 1.0 / shape - torch.polygamma(1, shape)  # < 0
        inverse = 1.0 / shape + g / (shape.square() * g_prime)
        shape = torch.where(inverse > 0, 1.0 / inverse, shape * 10.0).clamp(MIN_SHAPE, MAX_SHAPE)
    return shape, shape / mean


def weighted_gamma_mle(
    x: torch.Tensor, weights: torch.Tensor, dim: int = -1
) -> tuple[torch.Tensor, torch.Tensor]:
    """The maximum-likelihood gamma (shape, rate) of ``x`` with per-value weights.

    Solves ``log a - digamma(a) = log(weighted mean) - weighted mean of log x`` by Newton from
    Minka's closed-form start; ``rate = a / weighted mean``. With 0/1 weights this is the plain
    MLE of the selected values (scipy ``gamma.fit(floc=0)``).

    Args:
        x: (..., N) positive values (clamped to VALUE_EPS).
        weights: (..., N) non-negative, not all zero along ``dim``.
    Returns:
        shape, rate: (...) each.
    """
    x = x.clamp(min=VALUE_EPS)
    total = weights.sum(dim).clamp(min=1e-300)
    mean = (weights * x).sum(dim) / total
    mean_log = (weights * x.log()).sum(dim) / total
    return _weighted_gamma_mle_from_stats(mean, mean_log)


def _masked_quantile_sorted(sorted_values: torch.Tensor, count: torch.Tensor, q: float):
    """q-quantile (nearest rank) of rows whose first ``count`` entries are the sorted valid ones."""
    index = ((count - 1).clamp(min=0).to(sorted_values.dtype) * q).round().long()
    return sorted_values.gather(-1, index[..., None])[..., 0]


class _MixtureData(NamedTuple):
    """What EM needs of the values, computed once: x, log x (M, N) and the weighted columns
    ``[w, w x, w log x]`` (M, N, 3) whose responsibility-weighted sums are the M-step's."""

    x: torch.Tensor
    log_x: torch.Tensor
    columns: torch.Tensor

    def rows(self, index: torch.Tensor) -> _MixtureData:
        return _MixtureData(self.x[index], self.log_x[index], self.columns[index])


def _m_step_from_sums(sums: torch.Tensor, totals: torch.Tensor):
    """Mixture weights and per-component gamma MLE from component 0's weighted sums.

    Args:
        sums: (M, 3) ``sum r_0 [w, w x, w log x]``; component 1 gets ``totals - sums``
            (two components: one responsibility column determines the other).
        totals: (M, 3) ``sum [w, w x, w log x]``.
    """
    per_component = torch.stack([sums, totals - sums], dim=1)  # (M, 2, 3)
    mass = per_component[..., 0].clamp(min=0.0)  # (M, 2)
    mass_safe = mass.clamp(min=1e-300)
    mean = per_component[..., 1] / mass_safe
    mean_log = per_component[..., 2] / mass_safe
    # An empty component would give 0/0; park it at the overall statistics (flagged later).
    overall = totals / totals[:, :1].clamp(min=1.0)  # (M, 3)
    empty = mass <= 1e-12
    mean = torch.where(empty, overall[:, 1:2], mean).clamp(min=VALUE_EPS)
    mean_log = torch.where(empty, overall[:, 2:3], mean_log)
    shape, rate = _weighted_gamma_mle_from_stats(mean, mean_log)
    mixture = mass / mass.sum(1, keepdim=True).clamp(min=1e-300)
    return shape, rate, mixture


def _component_sums(resp0: torch.Tensor, data: _MixtureData) -> torch.Tensor:
    """(M, N) responsibilities of component 0 -> (M, 3) weighted sums (one batched matmul)."""
    return torch.bmm(resp0[:, None, :], data.columns)[:, 0]


def _e_step(data: _MixtureData, shape, rate, mixture):
    """Component-0 responsibilities (M, N) and the log-likelihood (M,) over masked values."""
    # log(w_k) + a_k log b_k - lgamma(a_k): the per-row constant of each component.
    constant = mixture.clamp(min=1e-300).log() + shape * rate.log() - torch.lgamma(shape)
    log_0 = constant[:, :1] + (shape[:, :1] - 1.0) * data.log_x - rate[:, :1] * data.x
    log_1 = constant[:, 1:] + (shape[:, 1:] - 1.0) * data.log_x - rate[:, 1:] * data.x
    gap = log_0 - log_1
    # Two-term logsumexp written out: far cheaper than torch.logsumexp over a size-2 axis.
    log_marginal = torch.maximum(log_0, log_1) + torch.log1p(torch.exp(-gap.abs()))
    return torch.sigmoid(gap), (log_marginal * data.columns[..., 0]).sum(1)


def _kmeans_log_split(data: _MixtureData, mask: torch.Tensor, count: torch.Tensor):
    """Initial hard component-0 responsibilities (M, N): 2-means on log x started at its 20 and
    80 % quantiles.

    Log space because the metric spans orders of magnitude: on-quad points sit at 1e-3..1e-2,
    clutter at 0.1..10.
    """
    log_x = data.log_x
    sorted_log = torch.where(mask, log_x, torch.full_like(log_x, torch.inf)).sort(dim=1).values
    low = _masked_quantile_sorted(sorted_log, count, 0.2)
    high = _masked_quantile_sorted(sorted_log, count, 0.8)
    centres = torch.stack([low, high], dim=1)  # (M, 2)
    columns = data.columns[..., 0::2]  # (M, N, 2) [w, w log x]
    totals = columns.sum(1)  # (M, 2)
    for _ in range(_NUM_KMEANS_STEPS):
        nearer_low = ((log_x - centres[:, :1]).abs() <= (log_x - centres[:, 1:]).abs()).to(
            log_x.dtype
        )  # (M, N)
        sums = torch.bmm(nearer_low[:, None, :], columns)[:, 0]  # (M, 2)
        mass = torch.stack([sums[:, 0], totals[:, 0] - sums[:, 0]], dim=1)
        log_sum = torch.stack([sums[:, 1], totals[:, 1] - sums[:, 1]], dim=1)
        centres = torch.where(mass > 0, log_sum / mass.clamp(min=1e-300), centres)
    return nearer_low


def fit_gamma_mixture(
    values: torch.Tensor,
    mask: torch.Tensor | None = None,
    max_iter: int = 100,
    tol: float = 1e-6,
    min_points: int = MIN_FIT_POINTS,
) -> GammaMixtureFit:
    """EM for a two-gamma mixture on every row of ``values``, in float64.

    Initialisation: 2-means on log x; each EM M-step is the weighted gamma MLE
    (:func:`weighted_gamma_mle`). A row stops (and is frozen) once the log-likelihood
    changes by less than ``tol`` per masked value; ``num_iter`` counts its M-steps. Each
    iteration only computes the rows still running.

    Args:
        values: (M, N) non-negative metrics (clamped to VALUE_EPS).
        mask: (M, N) bool, the values that take part; None = all.
        min_points: rows with fewer masked values are flagged invalid.
    Returns:
        :class:`GammaMixtureFit`, components ordered by mean (0 = smaller).
    """
    if mask is None:
        mask = torch.ones_like(values, dtype=torch.bool)
    mask = mask & torch.isfinite(values)
    x = torch.where(mask, values.double(), torch.ones_like(values, dtype=torch.float64))
    x = x.clamp(min=VALUE_EPS)  # masked-out slots hold 1.0, which has weight 0 everywhere
    log_x = x.log()
    weights = mask.to(torch.float64)
    data = _MixtureData(x, log_x, torch.stack([weights, weights * x, weights * log_x], dim=-1))
    totals = data.columns.sum(1)  # (M, 3)
    count = mask.sum(1)  # (M,)
    total = totals[:, 0].clamp(min=1.0)
    # Identical values (to 1e-9 in log) carry no two-population structure.
    mean_log = totals[:, 2] / total
    spread = ((weights * (log_x - mean_log[:, None]).square()).sum(1) / total).sqrt()
    fittable = (count >= max(min_points, 2)) & (spread > 1e-9)

    initial = _kmeans_log_split(data, mask, count)
    shape, rate, mixture = _m_step_from_sums(_component_sums(initial, data), totals)
    converged = torch.zeros_like(fittable)
    num_iter = torch.zeros_like(count)
    previous = torch.full_like(total, -torch.inf)
    running = torch.nonzero(fittable).flatten()  # rows still iterating
    for _ in range(max_iter):
        if running.numel() == 0:
            break
        sub = data if running.numel() == x.shape[0] else data.rows(running)
        resp0, log_likelihood = _e_step(sub, shape[running], rate[running], mixture[running])
        done = (log_likelihood - previous[running]).abs() <= tol * total[running]
        converged[running[done]] = True
        go = ~done
        resp0, log_likelihood, rows = resp0[go], log_likelihood[go], running[go]
        if rows.numel() == 0:
            break
        sums = torch.bmm(resp0[:, None, :], sub.columns[go])[:, 0]
        shape[rows], rate[rows], mixture[rows] = _m_step_from_sums(sums, totals[rows])
        num_iter[rows] += 1
        previous[rows] = log_likelihood
        running = rows

    # Label switching is harmless inside EM; fix the meaning of the components at the end.
    order = (shape / rate).argsort(dim=1)
    shape, rate, mixture = (t.gather(1, order) for t in (shape, rate, mixture))

    finite = torch.isfinite(torch.cat([shape, rate, mixture], dim=1)).all(1)
    # Each component must explain at least two values to be a population, not a point.
    populated = (mixture * count[:, None].to(mixture.dtype)).min(1).values >= 2.0
    valid = fittable & finite & populated
    # Placeholder for degenerate rows: one exponential at the data mean, weights (1, 0).
    data_mean = (totals[:, 1] / total).clamp(min=VALUE_EPS)
    fallback_rate = (1.0 / data_mean)[:, None].expand(-1, 2)
    fallback_mixture = torch.tensor([1.0, 0.0], dtype=torch.float64, device=x.device)
    keep = valid[:, None]
    shape = torch.where(keep, shape, torch.ones_like(shape))
    rate = torch.where(keep, rate, fallback_rate)
    mixture = torch.where(keep, mixture, fallback_mixture.expand_as(mixture))
    _, log_likelihood = _e_step(data, shape, rate, mixture)
    return GammaMixtureFit(
        shape=shape,
        rate=rate,
        weight=mixture,
        log_likelihood=log_likelihood,
        num_iter=num_iter,
        converged=converged & valid,
        valid=valid,
    )


def _weighted_log_density_gap(fit: GammaMixtureFit, x: torch.Tensor) -> torch.Tensor:
    """(M, K) ``log(w_0 P(x | theta_0)) - log(w_1 P(x | theta_1))`` at (M, K) values x."""
    log_w = fit.weight.clamp(min=1e-300).log()
    log_0 = log_w[:, :1] + gamma_log_pdf(x, fit.shape[:, :1], fit.rate[:, :1])
    log_1 = log_w[:, 1:] + gamma_log_pdf(x, fit.shape[:, 1:], fit.rate[:, 1:])
    return log_0 - log_1


def mixture_threshold(fit: GammaMixtureFit) -> torch.Tensor:
    """(M,) the metric value between the two component means where the weighted densities cross.

    Bisection in log x on ``[mean_0, mean_1]``; if the belongs component already loses at its
    own mean the threshold is mean_0, if it still wins at the background mean it is mean_1.
    +inf for an invalid fit (no second population: everything belongs).
    """
    mean = fit.mean.clamp(min=VALUE_EPS)
    low, high = mean[:, :1].log(), mean[:, 1:].log()  # (M, 1)
    gap_low = _weighted_log_density_gap(fit, low.exp())
    gap_high = _weighted_log_density_gap(fit, high.exp())
    a, b = low.clone(), high.clone()
    for _ in range(_NUM_BISECTION_STEPS):
        mid = (a + b) / 2
        wins = _weighted_log_density_gap(fit, mid.exp()) >= 0
        a = torch.where(wins, mid, a)
        b = torch.where(wins, b, mid)
    crossing = ((a + b) / 2).exp()
    crossing = torch.where(gap_low < 0, low.exp(), crossing)
    crossing = torch.where(gap_high >= 0, high.exp(), crossing)
    return torch.where(fit.valid, crossing[:, 0], torch.full_like(crossing[:, 0], torch.inf))


def mixture_keep_mask(
    fit: GammaMixtureFit,
    values: torch.Tensor,
    mask: torch.Tensor | None = None,
    threshold: torch.Tensor | None = None,
) -> torch.Tensor:
    """(M, N) bool: the points the fitted mixture assigns to the quad (Sec. III-B).

    A point is kept when ``w_0 P(x | theta_0) >= w_1 P(x | theta_1)`` (component 0: the
    quad): the paper's prose, "when the former is larger than the latter, we keep this
    point"; its printed inequality has the sign the other way round. Read as the paper's
    "intersection point of the two component PDFs works as a per-quad threshold": keep
    ``x <= crossing`` (see :func:`mixture_threshold`). Between the two means this is exactly
    the density rule; below mean_0 it also keeps the points closest to the quad, which the
    literal per-point rule would drop whenever the background has shape < 1 (its density
    diverges at 0). No hand-tuned epsilon. ``threshold``: :func:`mixture_threshold` of ``fit``
    if already computed.
    """
    if threshold is None:
        threshold = mixture_threshold(fit)
    keep = values.double().clamp(min=VALUE_EPS) <= threshold[:, None]
    keep &= torch.isfinite(values)
    return keep if mask is None else keep & mask


def fixed_epsilon_keep_mask(
    metric_perpendicular: torch.Tensor, epsilon: float = 0.2, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(M, N) bool: perpendicular distance <= epsilon, the epsilon_D ablation (Table 5)."""
    keep = metric_perpendicular <= epsilon
    return keep if mask is None else keep & mask


# --------------------------------------------------------------------------- quad estimation


def _sorted_masked_quantile_over_tau(
    magnitudes: torch.Tensor, keep: torch.Tensor, tau: torch.Tensor
) -> torch.Tensor:
    """tau-quantiles of the kept magnitudes per row.

    The empirical quantile function interpolates linearly through (0, 0) and
    (j / (k + 1), x_(j)) for the sorted kept values x_(1..k) (Weibull plotting positions), and
    holds x_(k) beyond k / (k + 1). For uniform values on [0, L] each point is then an unbiased
    estimate of tau * L, so quantile / tau stays unbiased even for small tau.

    Args:
        magnitudes: (M, N) non-negative; keep (M, N) bool; tau (M, K) in (0, 1].
    Returns:
        (M, K).
    """
    count = keep.sum(1, keepdim=True)  # (M, 1)
    padded = torch.where(keep, magnitudes, torch.full_like(magnitudes, torch.inf))
    ordered = padded.sort(dim=1).values  # (M, N), kept values first
    ordered = torch.cat([torch.zeros_like(ordered[:, :1]), ordered], dim=1)  # x_(0) = 0
    position = (tau * (count + 1).to(tau.dtype)).clamp(max=count.to(tau.dtype))  # (M, K)
    lower = position.floor().long()
    upper = (lower + 1).clamp(max=count.clamp(min=0))
    fraction = position - lower.to(tau.dtype)
    low_value = ordered.gather(1, lower)
    high_value = ordered.gather(1, upper)
    return low_value + fraction * (high_value - low_value)


def _kept_normal(normals: torch.Tensor, weights: torch.Tensor, quads: torch.Tensor) -> torch.Tensor:
    """(M, N, 3) normals, (M, N, 1) weights, (M, 8) quads -> (M, 3) the normalised horizontal
    weighted sum of the normals (walls are vertical)."""
    normal = (weights * normals).sum(1)
    normal[:, 2] = 0.0
    length = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    # Opposed kept normals can cancel; keep the quad's normal rather than divide by ~0.
    return torch.where(length > 1e-9, normal / length.clamp(min=1e-12), quads[:, 3:6])


def refine_quads_from_points(
    points: torch.Tensor,
    normals: torch.Tensor,
    keep: torch.Tensor,
    quads: torch.Tensor,
    num_size_samples: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Sec. III-B quad estimation from the kept points P'.

    c' = mean kept point; n' = normalised sum of kept normals, made horizontal (quads are
    vertical walls). Size along x_hat = n' x z_hat and z_hat: ``s' = 2/K_s sum_i q(tau_i) / tau_i``
    with tau_i ~ U(0, 1] and q the tau-quantile of |offset from c'|. The factor 2: for points
    uniform on a quad of width w the offsets' magnitudes are uniform on [0, w/2], so their
    tau-quantile is tau * w / 2 (the paper's formula without it estimates half sizes).

    Args:
        points: (M, N, 3); normals (M, N, 3), oriented consistently with the quads.
        keep: (M, N) bool.
        quads: (M, 8) the teacher quads (returned unchanged where nothing is kept).
        num_size_samples: K_s.
        generator: for tau, on the points' device.
    Returns:
        (M, 8) refined quads in the dtype of ``quads``.
    """
    dtype = torch.float64
    pts, nrm, fallback = points.to(dtype), normals.to(dtype), quads.to(dtype)
    weights = keep.to(dtype)[..., None]  # (M, N, 1)
    count = keep.sum(1)  # (M,)
    center = (weights * pts).sum(1) / count.clamp(min=1)[:, None].to(dtype)  # (M, 3)
    normal = _kept_normal(nrm, weights, fallback)
    offset = pts - center[:, None, :]  # (M, N, 3)
    along_width = (offset * _horizontal_axis(normal)[:, None, :]).sum(-1).abs()  # (M, N)
    along_height = offset[..., 2].abs()
    # 1 - U[0, 1) is U(0, 1]: tau = 0 would divide by zero.
    tau = 1.0 - torch.rand(
        (pts.shape[0], num_size_samples), generator=generator, dtype=dtype, device=pts.device
    )
    width = 2.0 * (_sorted_masked_quantile_over_tau(along_width, keep, tau) / tau).mean(1)
    height = 2.0 * (_sorted_masked_quantile_over_tau(along_height, keep, tau) / tau).mean(1)
    refined = torch.cat([center, normal, width[:, None], height[:, None]], dim=1)
    refined = torch.where((count > 0)[:, None], refined, fallback)
    return refined.to(quads.dtype)


# Share of kept points ignored at each end of a wall by the extent rule: stray points
# (clutter touching the wall, the next wall's edge) must not stretch it.
EXTENT_TRIM = 0.02


def extent_quads_from_points(
    points: torch.Tensor,
    normals: torch.Tensor,
    keep: torch.Tensor,
    quads: torch.Tensor,
    trim: float = EXTENT_TRIM,
) -> torch.Tensor:
    """Quads spanning the kept points: the robust extent rule (an alternative to Sec. III-B).

    The normal is the normalised horizontal mean of the kept normals (as Sec. III-B); the
    wall spans the ``trim`` to ``1 - trim`` quantiles of the kept points along the tangent
    and in z, and sits at their median distance along the normal. Unlike the mean and the
    quantile sizes, this does not assume the points cover the quad uniformly: furniture in
    front of a wall and the unscanned band under the ceiling move the mean and shrink the
    quantile sizes, but not the ends.

    Args:
        points: (M, N, 3); normals (M, N, 3) oriented like the quads; keep (M, N) bool;
        quads: (M, 8), returned unchanged where nothing is kept.
    Returns:
        (M, 8) in the dtype of ``quads``.
    """
    dtype = torch.float64
    pts, fallback = points.to(dtype), quads.to(dtype)
    count = keep.sum(1)  # (M,)
    normal = _kept_normal(normals.to(dtype), keep.to(dtype)[..., None], fallback)
    tangent = _horizontal_axis(normal)

    def quantile(values: torch.Tensor, q: float) -> torch.Tensor:  # (M, N) -> (M,)
        padded = torch.where(keep, values, torch.full_like(values, torch.inf))
        return _masked_quantile_sorted(padded.sort(dim=1).values, count, q)

    along = (pts * tangent[:, None, :]).sum(-1)
    across = (pts * normal[:, None, :]).sum(-1)
    start, end = quantile(along, trim), quantile(along, 1.0 - trim)
    bottom, top = quantile(pts[..., 2], trim), quantile(pts[..., 2], 1.0 - trim)
    center = normal * quantile(across, 0.5)[:, None] + tangent * ((start + end) / 2)[:, None]
    center[:, 2] = (bottom + top) / 2
    refined = torch.cat([center, normal, (end - start)[:, None], (top - bottom)[:, None]], dim=1)
    refined = torch.where((count > 0)[:, None], refined, fallback)
    return refined.to(quads.dtype)


def _nearest_candidates(
    metric: HybridMetric, points, normals, point_mask, num_candidates
) -> tuple[HybridMetric, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``num_candidates`` masked points per row with the smallest hybrid metric.

    Why nearest, not a random subset: a wall is a few % of a room's points, and the rest of
    the room (other walls metres away, floor, furniture) is multi-modal, so a two-gamma fit
    over the whole scan splits it into "near half" and "far half" (threshold ~4 on real
    ScanNet walls). Over the nearest points the background is the local clutter a single
    gamma can describe.
    """
    if points.shape[1] <= num_candidates:
        return metric, points, normals, point_mask
    score = torch.where(point_mask, metric.total, torch.full_like(metric.total, torch.inf))
    index = score.topk(num_candidates, dim=1, largest=False).indices  # (M, K)
    gather3 = index[..., None].expand(-1, -1, 3)
    metric = HybridMetric(*(field.gather(1, index) for field in metric))
    return (
        metric,
        points.gather(1, gather3),
        normals.gather(1, gather3),
        point_mask.gather(1, index),
    )


def filter_quad_points(
    points: torch.Tensor,
    normals: torch.Tensor,
    point_mask: torch.Tensor | None,
    quads: torch.Tensor,
    config: SemiConfig,
) -> KeptPoints:
    """The filtering half of GMF for M quads: metric, nearest candidates, fit, keep mask.

    Args:
        points: (M, N, 3) scan points per quad (the same scan repeated, or different scans).
        normals: (M, N, 3) unit point normals.
        point_mask: (M, N) bool real points (False = padding); None = all.
        quads: (M, 8) quads ``[c, n, w, h]``.
        config: ``gmf_filter`` (mixture | fixed), ``gmf_num_candidates`` (the nearest points
            by the hybrid metric that enter the mixture fit), ``gmf_epsilon``.
    """
    if point_mask is None:
        point_mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    point_mask = point_mask & torch.isfinite(points).all(-1) & torch.isfinite(normals).all(-1)
    # Estimated point normals have no reliable sign; turning each into the quad normal's
    # hemisphere makes Eq. (5) measure orientation (1 - |cos|) and lets Sec. III-B's sum of
    # normals average instead of cancel.
    quad_normal = quads[:, None, 3:6].to(normals.dtype)
    sign = torch.where((normals * quad_normal).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    normals = normals * sign.to(normals.dtype)
    metric = hybrid_point_quad_metric(points, normals, quads.to(points.dtype))
    match config.gmf_filter:
        case "mixture":
            metric, points, normals, point_mask = _nearest_candidates(
                metric, points, normals, point_mask, config.gmf_num_candidates
            )
            fit = fit_gamma_mixture(metric.total, point_mask)
            threshold = mixture_threshold(fit)
            keep = mixture_keep_mask(fit, metric.total, point_mask, threshold)
            fit_ok = fit.valid
        case "fixed":
            # Table 5's baseline sees every point: the nearest-candidate cut ranks by the
            # hybrid metric, which would hand the normal and extent terms to this filter.
            keep = fixed_epsilon_keep_mask(metric.perpendicular, config.gmf_epsilon, point_mask)
            threshold = torch.full(
                (quads.shape[0],), config.gmf_epsilon, dtype=torch.float64, device=quads.device
            )
            fit_ok = torch.ones_like(keep[:, 0])
        case other:
            raise ValueError(f"gmf_filter must be 'mixture' or 'fixed', got {other!r}")
    return KeptPoints(points, normals, keep, threshold, fit_ok)


def refine_quads(
    points: torch.Tensor,
    normals: torch.Tensor,
    point_mask: torch.Tensor | None,
    quads: torch.Tensor,
    config: SemiConfig,
    generator: torch.Generator | None = None,
) -> Refinement:
    """The whole GMF step for M teacher quads: :func:`filter_quad_points`, then the quad
    re-estimated from the kept points by ``config.gmf_size_rule``.

    Args:
        points, normals, point_mask, quads: as :func:`filter_quad_points`.
        config: the filter's settings, ``gmf_size_rule`` (quantile: Sec. III-B,
            :func:`refine_quads_from_points`; extent: :func:`extent_quads_from_points`),
            ``gmf_min_points``, ``gmf_num_size_samples``.
        generator: the size quantiles' tau, on the points' device.
    Returns:
        :class:`Refinement`.
    """
    kept = filter_quad_points(points, normals, point_mask, quads, config)
    if config.gmf_size_rule == "extent":
        refined = extent_quads_from_points(kept.points, kept.normals, kept.keep, quads)
    else:
        refined = refine_quads_from_points(
            kept.points, kept.normals, kept.keep, quads, config.gmf_num_size_samples, generator
        )
    num_kept = kept.keep.sum(1)
    valid = (num_kept >= config.gmf_min_points) & kept.fit_ok & torch.isfinite(refined).all(1)
    return Refinement(quads=refined, valid=valid, num_kept=num_kept, threshold=kept.threshold)


def refine_walls_iteratively(
    points: torch.Tensor,
    normals: torch.Tensor,
    quads: torch.Tensor,
    config: SemiConfig,
    steps: int,
    reach: float = 0.5,
    generator: torch.Generator | None = None,
) -> Refinement:
    """Walls refitted to their scans' points ``steps`` times.

    Each step filters the points of every quad grown by ``reach`` metres past each edge and
    replaces the quad by the refit (``config.gmf_size_rule``) where it is valid. Without the
    reach, Eq. (6) charges a wall point just past the quad's end its overshoot, which the
    tight "belongs" component of a clean wall (~0.05 m) rejects: a short quad would grow by
    centimetres per step. With it, a quad whose end is within ``reach`` of the wall's end
    finds that end in one step, and one that overshoots shrinks back to the points.
    ``steps=1, reach=0`` is :func:`refine_quads`, the paper's single refit.

    Args:
        points: (N, 3) one scan shared by every quad, or (P, N, 3) each quad's own scan.
        normals: as ``points``, unit (any sign).
        quads: (P, 8); config: as :func:`refine_quads`; generator: as :func:`refine_quads`.
    Returns:
        :class:`Refinement` of (P, ...): the last valid refit of each quad (the input where
        none was valid), ``valid`` where at least one step was, ``num_kept`` and
        ``threshold`` of its last valid step.
    """
    count = quads.shape[0]
    valid = torch.zeros(count, dtype=torch.bool, device=quads.device)
    num_kept = torch.zeros(count, dtype=torch.long, device=quads.device)
    # The fit's dtype (float64), as refine_quads gives it.
    threshold = torch.full((count,), float("inf"), dtype=torch.float64, device=quads.device)
    if count == 0:
        return Refinement(quads, valid, num_kept, threshold)
    if points.dim() == 2:
        points = points.expand(count, -1, -1)
        normals = normals.expand(count, -1, -1)
    elif points.shape[0] != count or normals.shape != points.shape:
        raise ValueError(
            f"refine_walls_iteratively: points {tuple(points.shape)} and normals "
            f"{tuple(normals.shape)} for {count} quads"
        )
    for _ in range(steps):
        grown = quads.clone()
        grown[:, 6:8] += 2.0 * reach
        step = refine_quads(points, normals, None, grown, config, generator)
        quads = torch.where(step.valid[:, None], step.quads, quads)
        num_kept = torch.where(step.valid, step.num_kept, num_kept)
        threshold = torch.where(step.valid, step.threshold, threshold)
        valid |= step.valid
    return Refinement(quads, valid, num_kept, threshold)


def select_quad_to_refine(
    quadness: torch.Tensor,
    min_score: float = 0.1,
    generator: torch.Generator | None = None,
    rule: str = "uniform",
) -> int | None:
    """One teacher quad per scene to refine (Sec. III-B, "due to tractability concerns").

    The paper does not say which. ``uniform`` (the released rule): uniformly at random among
    the quads with quadness > ``min_score``, so over training every confident wall of a scene
    gets pseudo-labels, not only the best one. ``weighted``: at random with probability
    proportional to quadness among the same quads. ``best``: the highest-scoring one.

    Args:
        quadness: (Q,) teacher scores.
        generator: CPU generator for the draw (None: the global RNG).
        rule: one of QUAD_PICK_RULES.
    Returns:
        The quad index, or None when no quad clears ``min_score``.
    """
    if rule not in QUAD_PICK_RULES:
        raise ValueError(f"quad pick rule {rule!r} is not one of {QUAD_PICK_RULES}")
    scores = quadness.detach().cpu()
    candidates = torch.nonzero(scores > min_score).flatten()
    if candidates.numel() == 0:
        return None
    if rule == "best":
        return int(candidates[torch.argmax(scores[candidates])].item())
    if rule == "weighted":
        pick = torch.multinomial(scores[candidates].double(), 1, generator=generator)
    else:
        pick = torch.randint(candidates.numel(), (1,), generator=generator)
    return int(candidates[pick].item())
