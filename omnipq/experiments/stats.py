"""Is a gain in F1 larger than the spread between trainings? Exact permutation tests.

A grid holds a handful of trainings per method (one per seed), and the run-to-run spread of
one training (a rerun with other dropout masks moves F1 by several points) is as large as
the gains the paper claims. No distribution is earned from four runs, so these tests assume
only exchangeability: if a method adds nothing, its runs and the control runs are draws of
one training, and any relabelling of which runs are the method's is as likely as the
observed one. The p-value counts the relabellings whose mean difference is at least the
observed one, over all of them (exact), so it cannot be smaller than one over their number:
``Comparison.smallest_p`` says what the design can show at all.

A design with more relabellings than can be enumerated (:data:`MAX_RELABELLINGS`; 14 runs
against 19 are 819 million) is tested on ``draws`` relabellings drawn at random, when the
caller asks for it: the observed labelling counted as one more, p = (1 + reached) / (1 +
draws) is a valid p-value of its own (never below the exact one's chance level), within
about sqrt(p (1 - p) / draws) of the exact one.

``strata`` restricts the relabellings to runs of one seed (a seed fixes a training's
initial weights and its labelled batches, which both runs of a pair share): the test of a
seed-paired design. Without strata every run is exchangeable with every other.

Pure math on per-run scores; the grid's files are read in ``benchmarks/significance.py``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

# Float sums of one relabelling and of the observed labels that are equal in exact
# arithmetic may differ in the last bits; a relabelling within this of the observed
# statistic counts as reaching it (ties count towards the p-value, the conservative side).
TIE_TOLERANCE = 1e-9
# Relabellings enumerated at most; a design with more is an error unless the caller asks
# for a sample of ``draws`` of them (never a silent one: ``Comparison.draws`` says so).
# They are streamed in blocks of about CHUNK; what is held beside a block is each stratum's
# choices (the largest one's a chunk at a time) and, for the bound, the K = (1 - level) R
# smallest shifts (120 MB at the cap and level 0.95), so the cap bounds mostly the time:
# 13 runs against 18 unpaired are 206 million, a few minutes of one core.
MAX_RELABELLINGS = 300_000_000
CHUNK = 1 << 20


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
    draws: 0 where every relabelling was counted; else how many were drawn at random (the
        p-value and the bound are then Monte Carlo estimates, ``smallest_p`` 1 / (draws + 1)).
    """

    difference: float
    p_value: float
    smallest_p: float
    num_relabellings: int
    lower_bound: float
    draws: int = 0


class _Relabellings(NamedTuple):
    """A chunk of the allowed relabellings r of the runs, as (R,) arrays.

    sums: the values of the runs r labels treated, summed.
    kept: how many of those runs are treated in the observed labels (j_r; the observed
        labelling is the one with kept == T).
    """

    sums: np.ndarray
    kept: np.ndarray


def _choices(
    members: np.ndarray, was_treated: np.ndarray, k: int, rows: int | None = None
) -> Iterator[_Relabellings]:
    """The C(n, k) choices of k of a stratum's n runs (members: (n,) values; was_treated:
    (n,) 0/1), in chunks of at most ``rows`` (default :data:`CHUNK`)."""
    rows = rows or CHUNK
    picks = itertools.combinations(range(len(members)), k)
    while True:
        flat = np.fromiter(
            itertools.chain.from_iterable(itertools.islice(picks, rows)), dtype=np.int64
        )
        if flat.size == 0:
            return
        index = flat.reshape(-1, k)
        yield _Relabellings(members[index].sum(axis=1), was_treated[index].sum(axis=1))


def _whole(members: np.ndarray, was_treated: np.ndarray, k: int) -> _Relabellings:
    """All C(n, k) choices of one stratum at once."""
    chunks = list(_choices(members, was_treated, k))
    return _Relabellings(
        np.concatenate([c.sums for c in chunks]), np.concatenate([c.kept for c in chunks])
    )


def _strata_groups(
    values: np.ndarray, treated: np.ndarray, strata: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(members' values, members' 0/1 treated, k) of each stratum with k > 0 treated runs
    (a stratum with none has one relabelling, the empty choice, adding 0 to every sum)."""
    groups = []
    for label in np.unique(strata):
        inside = strata == label
        k = int(treated[inside].sum())
        if k > 0:
            groups.append((values[inside], treated[inside].astype(np.int64), k))
    return groups


def _relabellings(
    values: np.ndarray, treated: np.ndarray, strata: np.ndarray
) -> Iterator[_Relabellings]:
    """values: (N,) scores; treated: (N,) bool; strata: (N,) labels. Within a stratum of n
    runs with k treated, each of the C(n, k) choices is a relabelling; strata combine as
    their product, so sums and counts are outer sums of the per-stratum ones.

    Yields blocks of at most about :data:`CHUNK` relabellings: the stratum with the most
    choices is streamed in chunks; every other is held whole (each has at most the square
    root of the cap's choices), and their product, the rest, is decoded from its flat index
    a block at a time, so neither is ever held in full."""
    groups = _strata_groups(values, treated, strata)
    if not groups:
        yield _Relabellings(np.zeros(1), np.zeros(1, dtype=np.int64))
        return
    groups.sort(key=lambda g: math.comb(len(g[0]), g[2]))
    others = [_whole(*g) for g in groups[:-1]]
    shape = tuple(len(o.sums) for o in others)
    rest_count = math.prod(shape)

    def rest(start: int, stop: int) -> _Relabellings:
        """Relabellings start..stop-1 of the other strata's product (row-major)."""
        sums, kept = np.zeros(stop - start), np.zeros(stop - start, dtype=np.int64)
        if others:  # else the rest is the one empty choice
            picks = np.unravel_index(np.arange(start, stop), shape)
            for o, i in zip(others, picks, strict=True):
                sums, kept = sums + o.sums[i], kept + o.kept[i]
        return _Relabellings(sums, kept)

    block = min(rest_count, CHUNK)
    whole_rest = rest(0, rest_count) if rest_count <= CHUNK else None
    for chunk in _choices(*groups[-1], rows=max(1, CHUNK // rest_count)):
        for start in range(0, rest_count, block):
            r = (
                whole_rest
                if whole_rest is not None
                else rest(start, min(rest_count, start + block))
            )
            yield _Relabellings(
                (chunk.sums[:, None] + r.sums[None, :]).ravel(),
                (chunk.kept[:, None] + r.kept[None, :]).ravel(),
            )


def _drawn(
    values: np.ndarray, treated: np.ndarray, strata: np.ndarray, draws: int, seed: int
) -> Iterator[_Relabellings]:
    """The observed labelling, then ``draws`` relabellings drawn uniformly at random (each
    stratum's k treated runs a uniform choice of its n, independently), in blocks.

    values: (N,) scores; treated: (N,) bool; strata: (N,) labels.
    """
    yield _Relabellings(np.array([values[treated].sum()]), np.array([int(treated.sum())]))
    rng = np.random.default_rng(seed)
    groups = _strata_groups(values, treated, strata)
    rows = max(1, CHUNK // len(values))
    for start in range(0, draws, rows):
        size = min(rows, draws - start)
        sums, kept = np.zeros(size), np.zeros(size, dtype=np.int64)
        for members, was_treated, k in groups:
            # The k smallest of n uniform keys are a uniform choice of k of the n runs.
            pick = np.argpartition(rng.random((size, len(members))), k - 1, axis=1)[:, :k]
            sums += members[pick].sum(axis=1)
            kept += was_treated[pick].sum(axis=1)
        yield _Relabellings(sums, kept)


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
    draws: int | None = None,
    seed: int = 0,
    exact_up_to: int | None = None,
) -> Comparison:
    """One-sided permutation test of mean(treated) - mean(control) > ``margin``: exact, or
    on ``draws`` random relabellings past ``exact_up_to``.

    treated: (T,) one score per run of the method; control: (C,) one per control run.
    treated_strata, control_strata: (T,), (C,) the stratum (seed) of each run, both or
    neither; relabellings then stay inside a stratum, and a stratum without both a treated
    and a control run adds nothing but is allowed.
    margin: the gain tested for (the claim "beats the baseline by at least 5 F1 points" is
    margin 5): the treated runs are shifted down by it before the test.
    level: the confidence of ``lower_bound``.
    draws: a design with more than ``exact_up_to`` relabellings (default
        :data:`MAX_RELABELLINGS`) is tested on this many drawn with ``seed``; None: such a
        design is a ValueError.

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
    values = np.concatenate([t, c])
    limit = MAX_RELABELLINGS if exact_up_to is None else exact_up_to
    if count <= limit:
        total, drawn = count, 0
        relabellings = _relabellings(values, is_treated, strata)
    elif draws is None:
        raise ValueError(
            f"{count} relabellings is more than the {limit} enumerated (ask for draws)"
        )
    else:
        total, drawn = draws + 1, draws
        relabellings = _drawn(values, is_treated, strata, draws, seed)
    observed = float(t.sum())
    scale = max(1.0, float(np.abs(values).sum()))
    alpha = round(1.0 - level, 12)  # 1 - 0.9 is 0.09999999999999998 in floats
    need = math.floor(alpha * total + 1e-9)
    reached_count, always, smallest = 0, 0, np.empty(0)
    for r in relabellings:
        # Shifting the treated runs down by d takes kept * d from relabelling r's sum and
        # T * d from the observed sum: r reaches the observed statistic at shift d when
        # sums - kept * d >= observed - T * d.
        reached = r.sums - r.kept * margin >= observed - t.size * margin - TIE_TOLERANCE * scale
        reached_count += int(np.count_nonzero(reached))
        always += int(np.count_nonzero(r.kept == t.size))
        if need > 0:
            smallest = _smallest(np.concatenate([smallest, _shifts(r, observed, t.size)]), need)
    # The relabellings that keep every treated run (the observed one; drawn, it may come up
    # again) reach the statistic at every shift, so p(d) = (always + #{d_r <= d}) / total
    # and the bound is the K-th smallest shift, K = floor(alpha total) - always + 1 (exact:
    # K = floor(alpha R)); -inf where even those alone have p > alpha.
    k = need - always + 1
    bound = float(np.partition(smallest, k - 1)[k - 1]) if 1 <= k <= smallest.size else -math.inf
    return Comparison(
        difference=float(t.mean() - c.mean()),
        p_value=reached_count / total,
        smallest_p=1.0 / total,
        num_relabellings=count,
        lower_bound=bound,
        draws=drawn,
    )


def _shifts(r: _Relabellings, observed: float, num_treated: int) -> np.ndarray:
    """The shift d_r from which each relabelling that keeps j < T of the treated runs reaches
    the observed statistic, d_r = (observed - sums) / (T - j), and never below it (its margin
    over the observed sum grows by T - j per unit of shift). The observed labels reach it at
    every shift. So the test of shift d has p(d) = (1 + #{r : d_r <= d}) / R, a step function
    that rises at the sorted d_r, and p(d) > alpha from the K-th smallest d_r on, K =
    floor(alpha R): the lower bound, the smallest shift the test does not reject."""
    others = r.kept < num_treated
    return (observed - r.sums[others]) / (num_treated - r.kept[others])


def _smallest(values: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` smallest of ``values`` (all of them if fewer), in no order."""
    return np.partition(values, k - 1)[:k] if values.size > k else values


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
