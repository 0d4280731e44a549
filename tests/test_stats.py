"""The exact permutation tests of omnipq.experiments.stats against scipy's and closed forms."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats

from omnipq.experiments.stats import permutation_test, runs_needed


def mean_difference(x, y, axis=-1):
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def scipy_p(treated, control, permutation_type):
    return scipy_stats.permutation_test(
        (np.asarray(treated), np.asarray(control)),
        mean_difference,
        permutation_type=permutation_type,
        alternative="greater",
        n_resamples=np.inf,
        vectorized=True,
    ).pvalue


RNG = np.random.default_rng(7)
# Shapes of the grids: 4 method runs against 8 control runs; an equal split with a shift.
CASES = [
    (RNG.normal(27.0, 2.5, 4), RNG.normal(22.0, 3.5, 8)),
    (RNG.normal(0.3, 1.0, 6), RNG.normal(0.0, 1.0, 6)),
    (np.array([20.0, 20.0, 21.0]), np.array([20.0, 19.0, 21.0, 20.0])),  # ties
]


@pytest.mark.parametrize("treated, control", CASES)
@pytest.mark.parametrize("margin", [0.0, 1.5])
def test_unstratified_p_value_is_scipys_exact_independent_test(treated, control, margin):
    ours = permutation_test(treated, control, margin=margin)
    assert ours.num_relabellings == math.comb(len(treated) + len(control), len(treated))
    assert ours.smallest_p == pytest.approx(1 / ours.num_relabellings)
    assert ours.difference == pytest.approx(np.mean(treated) - np.mean(control))
    expected = scipy_p(np.asarray(treated) - margin, control, "independent")
    assert ours.p_value == pytest.approx(expected, abs=1e-12)


def test_strata_of_one_pair_each_are_scipys_paired_sign_flip_test():
    treated = RNG.normal(1.0, 2.0, 7)
    control = RNG.normal(0.0, 2.0, 7)
    seeds = list(range(7))
    ours = permutation_test(treated, control, seeds, seeds)
    assert ours.num_relabellings == 2**7
    assert ours.p_value == pytest.approx(scipy_p(treated, control, "samples"), abs=1e-12)


def test_a_method_above_every_control_of_each_seed_gets_the_smallest_p():
    # 4 seeds, one method run and two control runs each: 3^4 relabellings, and the observed
    # one is the only one as extreme when the method's run is the best of every seed.
    # Across seeds the method is not above every control, so the unstratified test is not.
    treated = [21.0, 26.0, 31.0, 36.0]
    control = [20.0, 19.0, 25.0, 24.0, 30.0, 29.0, 35.0, 34.0]
    t_seeds, c_seeds = [0, 1, 2, 3], [0, 0, 1, 1, 2, 2, 3, 3]
    paired = permutation_test(treated, control, t_seeds, c_seeds)
    assert paired.num_relabellings == 81
    assert paired.p_value == pytest.approx(1 / 81)
    assert permutation_test(treated, control).p_value > 0.2


def brute_force_p(treated, control, t_strata, c_strata):
    """Every relabelling within strata, listed one by one, scored by the mean difference."""
    values = np.concatenate([treated, control])
    strata = np.array(list(t_strata) + list(c_strata))
    k = {s: list(t_strata).count(s) for s in set(strata)}
    choices = [
        itertools.combinations(np.flatnonzero(strata == s), k[s]) for s in sorted(set(strata))
    ]
    observed = np.mean(treated) - np.mean(control)
    stats = []
    for pick in itertools.product(*choices):
        mask = np.zeros(len(values), bool)
        mask[[i for group in pick for i in group]] = True
        stats.append(values[mask].mean() - values[~mask].mean())
    return np.mean(np.array(stats) >= observed - 1e-9)


def test_strata_of_unequal_sizes_and_one_arm_only_match_the_listed_relabellings():
    # Seed 0: 1 treated, 3 controls; seed 1: 2 treated, 1 control; seed 2 treated only,
    # seed 3 controls only (they add nothing but must not break the count).
    treated = [24.0, 27.5, 22.0, 30.0]
    control = [20.0, 25.0, 21.5, 26.0, 19.0, 23.0]
    t_strata, c_strata = [0, 1, 1, 2], [0, 0, 0, 1, 3, 3]
    ours = permutation_test(treated, control, t_strata, c_strata)
    assert ours.num_relabellings == 4 * 3 * 1 * 1
    assert ours.p_value == pytest.approx(brute_force_p(treated, control, t_strata, c_strata))


def test_the_stratified_lower_bound_is_where_its_shifted_test_stops_rejecting():
    treated = [21.0, 26.0, 31.0, 36.0]
    control = [20.0, 19.0, 25.0, 24.0, 30.0, 29.0, 35.0, 34.0]
    seeds = ([0, 1, 2, 3], [0, 0, 1, 1, 2, 2, 3, 3])
    bound = permutation_test(treated, control, *seeds).lower_bound
    # Each method run is 1 point above its seed's best control: shifted by 1, the four
    # swaps with that control tie with the observed labels, and 4 = floor(0.05 * 81) of
    # them is what p > 0.05 takes.
    assert bound == pytest.approx(1.0)
    assert permutation_test(treated, control, *seeds, margin=bound + 1e-6).p_value > 0.05
    assert permutation_test(treated, control, *seeds, margin=bound - 1e-6).p_value <= 0.05


def test_a_p_value_equal_to_alpha_rejects():
    # 2 against 3: 10 relabellings, smallest p 0.1; at level 0.9 (alpha 0.1 up to float
    # rounding) the most extreme labels reject, so a bound exists: the gap between arms.
    result = permutation_test([10.0, 11.0], [0.0, 1.0, 2.0], level=0.9)
    assert result.p_value == pytest.approx(0.1)
    assert result.lower_bound == pytest.approx(10.0 - 2.0)


def test_lower_bound_is_where_the_shifted_test_stops_rejecting():
    treated, control = CASES[0]
    result = permutation_test(treated, control, level=0.95)
    assert result.lower_bound < result.difference
    assert permutation_test(treated, control, margin=result.lower_bound + 1e-6).p_value > 0.05
    assert permutation_test(treated, control, margin=result.lower_bound - 1e-6).p_value <= 0.05


@pytest.mark.parametrize("chunk", [1, 3, 17])
def test_relabellings_streamed_in_chunks_give_the_whole_enumerations_answer(monkeypatch, chunk):
    """The p-value and the bound do not depend on how the relabellings are chunked: small
    chunks against one chunk holding all of them, unstratified and across strata (where a
    chunk of the largest stratum is combined with every choice of the others)."""
    from omnipq.experiments import stats

    designs = [(*CASES[0], None, None), (*CASES[2], None, None)]
    designs.append(
        (
            [24.0, 27.5, 22.0, 30.0],
            [20.0, 25.0, 21.5, 26.0, 19.0, 23.0],
            [0, 1, 1, 2],
            [0, 0, 0, 1, 3, 3],
        )
    )
    designs.append(
        (
            [21.0, 26.0, 31.0],
            [20.0, 19.0, 25.0, 24.0, 23.0, 30.0, 29.0],
            [0, 1, 2],
            [0, 0, 1, 1, 1, 2, 2],
        )
    )
    # 3^4 = 81 relabellings across four seeds: a bound of K = 4 shifts, the rest of the
    # strata (27) more than a chunk of 1, 3 or 17, so it is decoded a block at a time.
    designs.append(
        ([21.0, 26.0, 31.0, 36.0], [20.0, 19.0, 25.0, 24.0, 30.0, 29.0, 35.0, 34.0])
        + ([0, 1, 2, 3], [0, 0, 1, 1, 2, 2, 3, 3])
    )
    for treated, control, t_strata, c_strata in designs:
        whole = permutation_test(treated, control, t_strata, c_strata, margin=0.5)
        monkeypatch.setattr(stats, "CHUNK", chunk)
        chunked = permutation_test(treated, control, t_strata, c_strata, margin=0.5)
        monkeypatch.undo()
        assert chunked.p_value == pytest.approx(whole.p_value, abs=1e-12)
        assert chunked.lower_bound == pytest.approx(whole.lower_bound, abs=1e-12)
        assert chunked.num_relabellings == whole.num_relabellings


def test_a_design_of_millions_of_relabellings_is_enumerated_whole():
    # Ten method runs against fifteen controls, as the main claim's: C(25, 10) = 3268760,
    # in four chunks; its shifted test stops rejecting at its bound, as a smaller one's.
    rng = np.random.default_rng(3)
    treated, control = rng.normal(28.0, 4.0, 10), rng.normal(25.0, 4.0, 15)
    result = permutation_test(treated, control)
    assert result.num_relabellings == math.comb(25, 10)
    assert result.lower_bound < result.difference
    assert permutation_test(treated, control, margin=result.lower_bound + 1e-6).p_value > 0.05
    assert permutation_test(treated, control, margin=result.lower_bound - 1e-6).p_value <= 0.05


@pytest.mark.parametrize("paired", [False, True])
def test_drawn_relabellings_estimate_the_exact_test(paired):
    # 8 against 10 (C(18, 8) = 43758), or by seed (3 per seed, 6 seeds: 3^6 = 729 of them,
    # relabellings only within a seed): tested on draws, against the exact enumeration.
    rng = np.random.default_rng(11)
    treated, control = rng.normal(27.0, 4.0, 8), rng.normal(25.0, 4.0, 10)
    strata = ()
    if paired:
        treated, control = rng.normal(27.0, 4.0, 6), rng.normal(25.0, 4.0, 12)
        strata = (list(range(6)), [s for s in range(6) for _ in range(2)])
    exact = permutation_test(treated, control, *strata)
    draws = 200_000
    drawn = permutation_test(treated, control, *strata, draws=draws, seed=5, exact_up_to=0)
    assert drawn.draws == draws and exact.draws == 0
    assert drawn.num_relabellings == exact.num_relabellings
    assert drawn.smallest_p == pytest.approx(1 / (draws + 1))
    se = math.sqrt(exact.p_value * (1 - exact.p_value) / draws)
    assert abs(drawn.p_value - exact.p_value) < 5 * se + 1 / draws
    # The bound inverts the drawn test itself (same seed, same draws) ...
    shifted = dict(draws=draws, seed=5, exact_up_to=0)
    above = permutation_test(treated, control, *strata, margin=drawn.lower_bound + 1e-6, **shifted)
    below = permutation_test(treated, control, *strata, margin=drawn.lower_bound - 1e-6, **shifted)
    assert above.p_value > 0.05 >= below.p_value
    # ... and is near the exact bound (a quantile of the shifts, estimated from 200000 draws).
    assert drawn.lower_bound == pytest.approx(exact.lower_bound, abs=0.1)
    again = permutation_test(treated, control, *strata, draws=draws, seed=5, exact_up_to=0)
    assert again == drawn


def test_a_design_past_the_cap_is_drawn_only_when_asked():
    # 14 runs against 19: C(33, 14) = 818809200 relabellings, more than are enumerated.
    rng = np.random.default_rng(4)
    treated, control = rng.normal(27.0, 4.0, 14), rng.normal(25.0, 4.0, 19)
    with pytest.raises(ValueError, match="ask for draws"):
        permutation_test(treated, control)
    result = permutation_test(treated, control, draws=100_000)
    assert result.num_relabellings == math.comb(33, 14) and result.draws == 100_000
    # The t-test's p is close to a permutation test's on normal runs this many.
    t_p = scipy_stats.ttest_ind(treated, control, alternative="greater").pvalue
    assert result.p_value == pytest.approx(t_p, abs=0.02)


def test_a_design_too_small_for_the_level_has_no_lower_bound():
    # 2 against 2: 6 relabellings, so no p-value reaches 0.05.
    result = permutation_test([10.0, 11.0], [0.0, 1.0])
    assert result.p_value == pytest.approx(1 / 6)
    assert result.lower_bound == float("-inf")


def test_bad_designs_are_clear_errors():
    with pytest.raises(ValueError, match="both sides"):
        permutation_test([], [1.0])
    with pytest.raises(ValueError, match="or of neither"):
        permutation_test([1.0], [2.0], treated_strata=[0])
    with pytest.raises(ValueError, match="one stratum per run"):
        permutation_test([1.0], [2.0], [0, 1], [0])
    with pytest.raises(ValueError, match="relabellings"):
        permutation_test(np.arange(20.0), np.arange(20.0))


def test_the_significance_rows_count_a_run_loaded_twice_once(monkeypatch, tmp_path):
    """benchmarks/significance.py on real score files: a cell in two --load files is one
    run, and its rows are permutation_test's on the protocol view and the mean of views."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import significance
    from view_f1 import Scored, save_scores

    method = [Scored("g/semi-qmt-p0.1:teacher", s, (25.0 + s, 27.0 + s)) for s in range(4)]
    control = [Scored("g/ablation-ema_control-p0.1:teacher", s, (20.0 - s, 21.0)) for s in range(4)]
    save_scores(tmp_path / "a.json", method + control)
    save_scores(tmp_path / "b.json", control[:2])
    scored = significance.read_sources([tmp_path / "a.json", tmp_path / "b.json"])
    rows = significance.compare(scored, [method[0].key], [control[0].key], 0.95)
    assert [(r.view, r.num_runs, r.num_controls) for r in rows] == [
        ("protocol view", 4, 4),
        ("mean of views", 4, 4),
    ]
    for row, score in zip(rows, (lambda f1: f1[0], lambda f1: np.mean(f1)), strict=True):
        t, c = [score(m.f1) for m in method], [score(x.f1) for x in control]
        assert row.unpaired == permutation_test(t, c)
        assert row.by_seed == permutation_test(t, c, range(4), range(4))
    assert {r.paired_seeds for r in rows} == {4}
    with pytest.raises(SystemExit, match="no scores for g/missing"):
        significance.runs(scored, ["g/missing"])
    save_scores(tmp_path / "c.json", [control[0]._replace(f1=(1.0, 2.0))])
    with pytest.raises(SystemExit, match="seed 0: two files give it different scores"):
        significance.runs(
            scored + significance.read_sources([tmp_path / "c.json"]), [control[0].key]
        )


def test_a_protocol_only_run_counts_on_the_protocol_view_and_not_in_the_mean_of_views(
    monkeypatch,
):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import significance
    from view_f1 import Scored

    method = [Scored("g/m:teacher", s, (25.0 + s, 27.0 + s)) for s in range(3)]
    method.append(Scored("g/m:teacher", 3, (18.0,)))  # its checkpoint gone: as recorded
    control = [Scored("g/c:student", s, (20.0 - s, 21.0)) for s in range(4)]
    rows = significance.compare(method + control, ["g/m:teacher"], ["g/c:student"], 0.95)
    assert [(r.view, r.num_runs, r.num_controls, r.paired_seeds) for r in rows] == [
        ("protocol view", 4, 4, 4),
        ("mean of views", 3, 4, 3),
    ]
    assert rows[0].unpaired == permutation_test([25.0, 26.0, 27.0, 18.0], [20.0, 19.0, 18.0, 17.0])
    assert rows[1].unpaired == permutation_test([26.0, 27.0, 28.0], [20.5, 20.0, 19.5, 19.0])


def test_a_grid_table_is_read_as_one_view_runs_in_percent(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import significance

    folder = tmp_path / "grid_a"
    folder.mkdir()
    table = {
        "by_seed": {"0.1": {"qmt_gmf": {"0": 0.30, "1": 0.25}}},
        "omni_by_seed": {"supervised_ema": {"0": 0.07}},
        "student": {"by_seed": {"0.1": {"qmt_gmf": {"1": 0.24}}}, "omni_by_seed": {}},
    }
    (folder / "semi.json").write_text(json.dumps(table))
    scored = sorted(significance.read_sources([folder / "semi.json"]))
    assert [(s.key, s.seed) for s in scored] == [
        ("grid_a/0.1/qmt_gmf", 0),
        ("grid_a/0.1/qmt_gmf", 1),
        ("grid_a/0.1/qmt_gmf:student", 1),
        ("grid_a/omni/supervised_ema", 0),
    ]
    assert [s.f1 for s in scored] == [(30.0,), (25.0,), (24.0,), (pytest.approx(7.0),)]


def test_runs_needed_is_the_normal_closed_form_and_the_exact_test_has_that_power():
    # 2 (1.6449 + 0.8416)^2 = 12.37 runs per arm for a gain of one s.d.
    assert runs_needed(1.0, 1.0) == 13
    assert runs_needed(2.0, 1.0) == 4  # a quarter, rounded up
    n = runs_needed(1.5, 1.0)
    assert n == 6
    rng = np.random.default_rng(3)
    draws = 200
    found = sum(
        permutation_test(rng.normal(1.5, 1.0, n), rng.normal(0.0, 1.0, n)).p_value <= 0.05
        for _ in range(draws)
    )
    # The simulated power of the exact test, 200 draws: 0.8 within about 2.5 standard errors.
    assert 0.7 <= found / draws <= 0.9
    with pytest.raises(ValueError, match="positive gain"):
        runs_needed(-1.0, 1.0)


def test_pooled_sd_measures_each_sample_about_its_own_mean(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import significance

    a = [20.0, 23.5, 19.0, 26.0]
    assert significance.pooled_sd(a, [x + 10.0 for x in a]) == pytest.approx(np.std(a, ddof=1))
