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
from functools import reduce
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

    difference: mean of the treated runs minus mean of the control runs.
    p_value: one-sided, for "the treated runs are no better than the controls + margin".
    smallest_p: 1 / num_relabellings, the smallest p-value this design can give.
    lower_bound: the one-sided confidence bound at ``level``: the smallest shift of the
        treated runs the test does not reject (-inf where ``smallest_p`` > 1 - level).
    """

    difference: float
    p_value: float
    smallest_p: float
    num_relabellings: int
    lower_bound: float


def _treated_sums(
    values: np.ndarray, treated: np.ndarray, strata: np.ndarray
) -> tuple[np.ndarray, float]:
    """The treated runs' sum under every allowed relabelling, and the observed sum.

    values: (N,) scores; treated: (N,) bool; strata: (N,) labels. Within a stratum of n runs
    with k treated, each of the C(n, k) choices is a relabelling; strata combine as their
    product, so the sums are the outer sums of the per-stratum sums, flattened.
    """
    per_stratum = []
    for label in np.unique(strata):
        members = values[strata == label]
        k = int(treated[strata == label].sum())
        picks = itertools.combinations(range(len(members)), k)
        index = np.fromiter(itertools.chain.from_iterable(picks), dtype=np.int64)
        per_stratum.append(members[index.reshape(-1, k)].sum(axis=1) if k else np.zeros(1))
    sums = reduce(lambda a, b: (a[:, None] + b[None, :]).ravel(), per_stratum)
    return sums, float(values[treated].sum())


def _count(treated: np.ndarray, strata: np.ndarray) -> int:
    """The number of relabellings: the product over strata of C(n, k)."""
    count = 1
    for label in np.unique(strata):
        inside = strata == label
        count *= math.comb(int(inside.sum()), int(treated[inside].sum()))
    return count


def _p_value(values: np.ndarray, treated: np.ndarray, strata: np.ndarray) -> float:
    # With the numbers of treated and control runs fixed, the mean difference is increasing
    # in the treated sum, so the treated sum is an equivalent statistic.
    sums, observed = _treated_sums(values, treated, strata)
    scale = max(1.0, float(np.abs(values).sum()))
    return float(np.mean(sums >= observed - TIE_TOLERANCE * scale))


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

    def p_at(shift: float) -> float:
        return _p_value(np.concatenate([t - shift, c]), is_treated, strata)

    smallest = 1.0 / count
    return Comparison(
        difference=float(t.mean() - c.mean()),
        p_value=p_at(margin),
        smallest_p=smallest,
        num_relabellings=count,
        lower_bound=_lower_bound(p_at, t, c, 1.0 - level, smallest),
    )


def _lower_bound(p_at, t: np.ndarray, c: np.ndarray, alpha: float, smallest: float) -> float:
    """The smallest shift d with p_at(d) > alpha, by bisection: the test inverted.

    Shifted by less than min(t) - max(c), every treated run is above every control run and
    the observed labels are the most extreme relabelling (p = smallest); shifted by more
    than max(t) - min(c) they are the least (p = 1). In between the p-value never falls as
    the shift d grows: a relabelling that keeps j of the T treated runs loses j * d of its
    sum, the observed labels T * d, so every relabelling that reached the observed sum
    still does.
    """
    if smallest > alpha:
        return float("-inf")
    low = float(t.min() - c.max()) - 1.0  # rejected
    high = float(t.max() - c.min()) + 1.0  # not rejected
    for _ in range(60):
        middle = 0.5 * (low + high)
        if p_at(middle) > alpha:
            high = middle
        else:
            low = middle
    return high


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
