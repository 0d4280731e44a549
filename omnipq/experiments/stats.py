"""Is a gain in F1 larger than the spread between trainings? Exact permutation tests.

A grid holds a handful of trainings per method (one per seed), and the run-to-run spread of
one training (a rerun with other dropout masks moves F1 by several points) is as large as
the gains the paper claims. No distribution is earned from four runs, so these tests assume
only exchangeability: if a method adds nothing, its runs and the control runs are draws of
one training, and any relabelling of which runs are the method's is as likely as the
observed one. The p-value counts the relabellings whose mean difference is at least the
observed one, over all of them (exact), so it cannot be smaller than one over their number:
``Comparison.smallest_p`` says what the design can show at all.

``strata`` restricts the relabellings to runs of one seed (a seed fixes a training's
initial weights and its labelled batches, which both runs of a pair share): the test of a
seed-paired design. Without strata every run is exchangeable with every other.

Pure math on per-run scores; the grid's files are read in ``benchmarks/significance.py``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

# Float sums of one relabelling and of the observed labels that are equal in exact
# arithmetic may differ in the last bits; a relabelling within this of the observed
# statistic counts as reaching it (ties count towards the p-value, the conservative side).
TIE_TOLERANCE = 1e-9
# Relabellings enumerated at most; a design with more is an error, not a silent sample.
MAX_RELABELLINGS = 2_000_000


class Comparison(NamedTuple):
    """One method's runs against the control runs.

    difference: mean of the treated runs minus mean of the control runs, over all runs
        (not per stratum; with strata it is the same number, only the test differs).
    p_value: one-sided, of "the treated runs are no better than the controls + margin".
    smallest_p: 1 / num_relabellings, the smallest p-value this design can give.
    num_relabellings: the relabellings the exact test counts over (product over strata of
        C(runs, treated runs)).
    lower_bound: the one-sided confidence bound at ``level``: the smallest shift of the
        treated runs the test does not reject (-inf where ``smallest_p`` > 1 - level:
        the design rejects no shift at all).
    """

    difference: float
    p_value: float
    smallest_p: float
    num_relabellings: int
    lower_bound: float


class _Relabellings(NamedTuple):
    """Every allowed relabelling r of the runs, flattened to (R,) arrays.

    sums: the values of the runs r labels treated, summed.
    kept: how many of those runs are treated in the observed labels (j_r; the observed
        labelling is the one with kept == T).
    """

    sums: np.ndarray
    kept: np.ndarray


def _relabellings(values: np.ndarray, treated: np.ndarray, strata: np.ndarray) -> _Relabellings:
    """values: (N,) scores; treated: (N,) bool; strata: (N,) labels. Within a stratum of n
    runs with k treated, each of the C(n, k) choices is a relabelling; strata combine as
    their product, so sums and counts are outer sums of the per-stratum ones, flattened."""
    sums, kept = np.zeros(1), np.zeros(1, dtype=np.int64)
    for label in np.unique(strata):
        inside = strata == label
        members, was_treated = values[inside], treated[inside].astype(np.int64)
        k = int(was_treated.sum())
        if k == 0:  # one relabelling, the empty choice: it adds 0 to every sum and count
            continue
        picks = itertools.combinations(range(len(members)), k)
        index = np.fromiter(itertools.chain.from_iterable(picks), dtype=np.int64).reshape(-1, k)
        s, j = members[index].sum(axis=1), was_treated[index].sum(axis=1)
        sums = (sums[:, None] + s[None, :]).ravel()
        kept = (kept[:, None] + j[None, :]).ravel()
    return _Relabellings(sums, kept)


def _count(treated: np.ndarray, strata: np.ndarray) -> int:
    """The number of relabellings: the product over strata of C(n, k)."""
    count = 1
    for label in np.unique(strata):
        inside = strata == label
        count *= math.comb(int(inside.sum()), int(treated[inside].sum()))
    return count


def permutation_test(
    treated: Sequence[float],
    control: Sequence[float],
    treated_strata: Sequence[object] | None = None,
    control_strata: Sequence[object] | None = None,
    margin: float = 0.0,
    level: float = 0.95,
) -> Comparison:
    """Exact one-sided permutation test of mean(treated) - mean(control) > ``margin``.

    treated: (T,) one score per run of the method; control: (C,) one per control run.
    treated_strata, control_strata: (T,), (C,) the stratum (seed) of each run, both or
    neither; relabellings then stay inside a stratum, and a stratum without both a treated
    and a control run adds nothing but is allowed.
    margin: the gain tested for (the claim "beats the baseline by at least 5 F1 points" is
    margin 5): the treated runs are shifted down by it before the test.
    level: the confidence of ``lower_bound``.

    With the numbers of treated and control runs and the sum of all runs fixed, the mean
    difference rises with the treated runs' sum, so that sum is the statistic counted.
    """
    t = np.asarray(treated, dtype=np.float64)
    c = np.asarray(control, dtype=np.float64)
    if t.size == 0 or c.size == 0:
        raise ValueError(
            f"a comparison needs runs on both sides ({t.size} treated, {c.size} control)"
        )
    if (treated_strata is None) != (control_strata is None):
        raise ValueError("give the strata of both the treated and the control runs, or of neither")
    if treated_strata is None:
        strata = np.zeros(t.size + c.size, dtype=np.int64)
    else:
        if len(treated_strata) != t.size or len(control_strata) != c.size:
            raise ValueError("one stratum per run")
        labels = list(treated_strata) + list(control_strata)
        index = {label: i for i, label in enumerate(dict.fromkeys(labels))}
        strata = np.array([index[label] for label in labels], dtype=np.int64)
    is_treated = np.concatenate([np.ones(t.size, bool), np.zeros(c.size, bool)])
    count = _count(is_treated, strata)
    if count > MAX_RELABELLINGS:
        raise ValueError(f"{count} relabellings is more than the {MAX_RELABELLINGS} enumerated")
    values = np.concatenate([t, c])
    r = _relabellings(values, is_treated, strata)
    observed = float(t.sum())
    # Shifting the treated runs down by d takes kept * d from relabelling r's sum and
    # T * d from the observed sum: r reaches the observed statistic at shift d when
    # sums - kept * d >= observed - T * d.
    scale = max(1.0, float(np.abs(values).sum()))
    reached = r.sums - r.kept * margin >= observed - t.size * margin - TIE_TOLERANCE * scale
    return Comparison(
        difference=float(t.mean() - c.mean()),
        p_value=float(np.mean(reached)),
        smallest_p=1.0 / count,
        num_relabellings=count,
        lower_bound=_lower_bound(r, observed, t.size, level),
    )


def _lower_bound(r: _Relabellings, observed: float, num_treated: int, level: float) -> float:
    """The smallest shift d the test does not reject at 1 - ``level``: the test inverted.

    A relabelling that keeps j < T of the treated runs reaches the observed statistic for
    every shift d >= d_r = (observed - sums) / (T - j) and never below it (its margin
    over the observed sum grows by (T - j) per unit of shift); the observed labels reach
    it at every shift. So p(d) = (1 + #{r : d_r <= d}) / R, a step function of d that
    rises at the sorted d_r, and p(d) > alpha from the K-th smallest d_r on, K = floor(alpha R).
    """
    alpha = round(1.0 - level, 12)  # 1 - 0.9 is 0.09999999999999998 in floats
    need = math.floor(alpha * len(r.sums) + 1e-9)  # K: relabellings past the observed one
    if need == 0:
        return float("-inf")  # even the observed labels alone have p > alpha
    others = r.kept < num_treated
    thresholds = np.sort((observed - r.sums[others]) / (num_treated - r.kept[others]))
    return float(thresholds[need - 1])


def runs_needed(gain: float, sd: float, alpha: float = 0.05, power: float = 0.8) -> int:
    """Runs per arm for a one-sided test at ``alpha`` to find a true ``gain`` with
    probability ``power``, when the runs of both arms spread with standard deviation ``sd``.

    The normal approximation n = 2 (z_(1 - alpha) + z_power)^2 (sd / gain)^2, rounded up;
    an exact permutation test of that many runs has about that power (tests/test_stats.py
    simulates one). Planning only: a gain measured on four runs is itself uncertain, and
    the runs it took to notice a gain overstate it more often than not.
    """
    if gain <= 0 or sd <= 0:
        raise ValueError(f"runs_needed needs a positive gain and spread (gain {gain}, sd {sd})")
    z = NormalDist().inv_cdf
    return math.ceil(2 * ((z(1 - alpha) + z(power)) * sd / gain) ** 2)
