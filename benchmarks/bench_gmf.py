"""GMF mixture fit: batched torch EM vs a per-quad scipy EM (brentq M-step), same data, same run.

Both implementations run the same EM (2-means-on-log-x start, weighted gamma MLE M-step,
stop when the log-likelihood changes by < tol per value); they differ only in batching and in
how the shape equation ``log a - digamma(a) = s`` is solved (Minka start + 5 Newton steps vs
scipy.optimize.brentq). The metric values come from synthetic rooms (a wall, an adjacent
wall, a floor, box clutter) and randomly perturbed teacher quads, 10,000 candidates per quad.

    .venv/bin/python benchmarks/bench_gmf.py [--quick]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from harness import best_time, provenance, publish
from scipy import optimize, special

from omnipq.config import SemiConfig
from omnipq.semi.gmf import VALUE_EPS, fit_gamma_mixture, hybrid_point_quad_metric, refine_quads

NUM_CANDIDATES = 10_000
MAX_ITER = 100
TOL = 1e-6


def synthetic_rooms(num_quads: int, rng: np.random.Generator):
    """(M, 10000, 3) points, (M, 10000, 3) normals and (M, 8) perturbed wall quads, float64."""
    points, normals, quads = [], [], []
    for _ in range(num_quads):
        n_wall = int(rng.integers(2000, 5000))
        n_rest = NUM_CANDIDATES - n_wall
        wall = np.stack(
            [rng.normal(0, 0.01, n_wall), rng.uniform(-2, 2, n_wall), rng.uniform(0, 2.5, n_wall)],
            1,
        )
        k = n_rest // 3
        side = np.stack([rng.uniform(0, 4, k), np.full(k, 2.0), rng.uniform(0, 2.5, k)], 1)
        floor = np.stack([rng.uniform(0, 4, k), rng.uniform(-2, 2, k), np.zeros(k)], 1)
        boxes = rng.uniform([0.3, -1.8, 0.0], [3.5, 1.8, 1.0], (n_rest - 2 * k, 3))
        box_normals = rng.normal(size=(n_rest - 2 * k, 3))
        box_normals /= np.linalg.norm(box_normals, axis=1, keepdims=True)
        points.append(np.concatenate([wall, side, floor, boxes]))
        normals.append(
            np.concatenate(
                [
                    np.tile([1.0, 0, 0], (n_wall, 1)),
                    np.tile([0, -1.0, 0], (k, 1)),
                    np.tile([0, 0, 1.0], (k, 1)),
                    box_normals,
                ]
            )
        )
        yaw = rng.normal(0, 0.08)
        quads.append(
            [
                *rng.normal(0, [0.05, 0.2, 0.1]) + [0, 0, 1.25],
                np.cos(yaw),
                np.sin(yaw),
                0.0,
                4.0 * rng.uniform(0.8, 1.1),
                2.5 * rng.uniform(0.8, 1.1),
            ]
        )
    return torch.tensor(np.stack(points)), torch.tensor(np.stack(normals)), torch.tensor(quads)


# ----------------------------------------------------------------------- per-quad scipy reference


def _gamma_shape_brentq(s: float) -> float:
    """Root of log a - digamma(a) = s (decreasing in a) by brentq."""
    s = max(s, 1e-12)
    lo, hi = 1e-3, 1e6
    f = lambda a: np.log(a) - special.digamma(a) - s  # noqa: E731
    if f(hi) > 0:
        return hi
    if f(lo) < 0:
        return lo
    return optimize.brentq(f, lo, hi, xtol=1e-14, rtol=1e-13)


def _m_step_scipy(x, log_x, resp):
    mass = resp.sum(0)
    mean = (resp * x[:, None]).sum(0) / mass
    mean_log = (resp * log_x[:, None]).sum(0) / mass
    shape = np.array(
        [_gamma_shape_brentq(np.log(m) - ml) for m, ml in zip(mean, mean_log, strict=False)]
    )
    return shape, shape / mean, mass / mass.sum()


def _e_step_scipy(x, log_x, shape, rate, weight):
    log_joint = (
        np.log(np.maximum(weight, 1e-300))
        + shape * np.log(rate)
        - special.gammaln(shape)
        + (shape - 1) * log_x[:, None]
        - rate * x[:, None]
    )
    log_marginal = special.logsumexp(log_joint, axis=1)
    return np.exp(log_joint - log_marginal[:, None]), log_marginal.sum()


def fit_gamma_mixture_scipy(values: np.ndarray, max_iter=MAX_ITER, tol=TOL):
    """One quad, plain numpy/scipy: the straightforward implementation."""
    x = np.maximum(values.astype(np.float64), VALUE_EPS)
    log_x = np.log(x)
    ordered = np.sort(log_x)
    n = len(x)
    centres = np.array([ordered[round((n - 1) * 0.2)], ordered[round((n - 1) * 0.8)]])
    for _ in range(10):
        low = np.abs(log_x - centres[0]) <= np.abs(log_x - centres[1])
        resp = np.stack([low, ~low], 1).astype(np.float64)
        mass = resp.sum(0)
        centres = np.where(
            mass > 0, (resp * log_x[:, None]).sum(0) / np.maximum(mass, 1e-300), centres
        )
    shape, rate, weight = _m_step_scipy(x, log_x, resp)
    previous = -np.inf
    for _ in range(max_iter):
        resp, ll = _e_step_scipy(x, log_x, shape, rate, weight)
        if abs(ll - previous) <= tol * n:
            break
        shape, rate, weight = _m_step_scipy(x, log_x, resp)
        previous = ll
    order = np.argsort(shape / rate)
    return shape[order], rate[order], weight[order]


# ----------------------------------------------------------------------- harness


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="M = 1, 8 only; one repeat")
    args = parser.parse_args()
    torch.set_num_threads(1)  # the machine is shared; both sides single-threaded
    sizes = (1, 8) if args.quick else (1, 8, 64)
    repeats = 1 if args.quick else 3
    rng = np.random.default_rng(0)
    points, normals, quads = synthetic_rooms(max(sizes), rng)
    values = hybrid_point_quad_metric(points, normals, quads).total  # (M, 10000) float64

    config = SemiConfig()
    rows = []
    for m in sizes:
        batch = values[:m]
        torch_seconds = best_time(
            lambda b=batch: fit_gamma_mixture(b, None, MAX_ITER, TOL), repeats, warmup=False
        )
        fit = fit_gamma_mixture(batch, None, MAX_ITER, TOL)
        reference = [fit_gamma_mixture_scipy(row) for row in batch.numpy()]
        scipy_seconds = best_time(
            lambda b=batch: [fit_gamma_mixture_scipy(row) for row in b.numpy()],
            repeats,
            warmup=False,
        )
        ours = torch.cat([fit.shape, fit.rate, fit.weight], 1).numpy()
        theirs = np.stack([np.concatenate(r) for r in reference])
        rel = np.abs(ours - theirs) / np.maximum(np.abs(theirs), 1e-12)
        refine_seconds = best_time(
            lambda m=m: refine_quads(
                points[:m].float(),
                normals[:m].float(),
                None,
                quads[:m].float(),
                config,
                torch.Generator().manual_seed(0),
            ),
            repeats,
            warmup=False,
        )
        rows.append(
            (
                m,
                m / refine_seconds,
                m / torch_seconds,
                m / scipy_seconds,
                scipy_seconds / torch_seconds,
                float(rel.max()),
                float(fit.num_iter.double().mean()),
                int(fit.converged.sum()),
            )
        )

    header = [
        "# GMF mixture fit: batched torch EM vs per-quad scipy EM (brentq M-step)",
        "",
        *provenance(),
        "",
        "- torch.set_num_threads(1); numpy/scipy single-threaded loop; "
        f"{NUM_CANDIDATES} candidate values per quad, max_iter {MAX_ITER}, tol {TOL} per value; "
        f"every time = best of {repeats}",
        "",
        "| quads M | full refine_quads, float32 in (quads/s) | batched torch fit (quads/s) "
        "| per-quad scipy fit (quads/s) | fit speed-up | max rel. param diff "
        "| mean EM iters | converged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    table = [
        f"| {m} | {f:.1f} | {t:.1f} | {s:.1f} | {r:.1f}x | {d:.1e} | {it:.1f} | {c}/{m} |"
        for m, f, t, s, r, d, it, c in rows
    ]
    publish("\n".join(header + table), Path(__file__).resolve().parent / "results" / "gmf.md")


if __name__ == "__main__":
    main()
