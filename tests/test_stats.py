"""stats.py: IQM as scipy's trim_mean, the stratified bootstrap CI's coverage of a known mean (Monte Carlo), the
probability of improvement (ties 1/2), std ddof 1 and None for one value; over bases: the exact sign-flip test's p on
known cases (and against brute force and scipy's permutation test), its false-positive rate, Holm on a hand-computed
family, the IQM over runs and the paired P(X > Y)."""

import numpy as np
import pytest
from scipy.stats import trim_mean

from reporting import stats


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 11, 101])
def test_iqm_is_scipys_25_percent_trimmed_mean(n):
    x = np.random.default_rng(n).exponential(size=n)
    assert stats.iqm(x) == pytest.approx(trim_mean(x, 0.25), rel=1e-12)
    stack = np.random.default_rng(n + 1).normal(size=(6, n))
    assert np.allclose(stats.iqm(stack, axis=-1), trim_mean(stack, 0.25, axis=-1))


def test_iqm_ignores_the_outer_quartiles():
    assert stats.iqm([0, 1, 2, 3, 4, 5, 6, 1000]) == pytest.approx(3.5)  # cuts 2 at each end: mean of 2..5


def test_std_is_ddof_1_and_none_for_one_value():
    assert stats.std_ddof1([1.0, 2.0, 4.0]) == pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1))
    assert stats.std_ddof1([3.0]) is None and stats.std_ddof1([]) is None


def coverage(make_runs, repeats: int, resamples: int = 400) -> float:
    hits = 0
    for i in range(repeats):
        e = stats.estimate([make_runs(np.random.default_rng(10_000 + i))], stats.mean, resamples, seed=i)
        hits += e.ci_low <= 0.0 <= e.ci_high
    return hits / repeats


def test_ci_covers_the_true_mean_of_games_about_95_percent_of_the_time():
    # one seed, 100 games from a skewed distribution of mean 0: only the games level of the bootstrap is at work
    # (a bootstrap that resampled seeds only would give a zero-width CI here: coverage 0)
    rate = coverage(lambda rng: [rng.exponential(size=100) - 1.0], repeats=200)
    assert 0.89 <= rate <= 0.99, rate


def test_ci_covers_the_true_mean_when_seeds_differ():
    # 10 seeds whose own means spread with sd 1, 20 games each (sd 1): most of the uncertainty is between seeds,
    # which a bootstrap over the pooled games alone would miss (its coverage here is 0.39)
    rate = coverage(lambda rng: [rng.normal(m, 1.0, 20) for m in rng.normal(0.0, 1.0, 10)], repeats=200)
    assert 0.86 <= rate <= 0.99, rate


def test_estimate_is_reproducible_and_counts_runs_and_games():
    runs = [np.arange(10.0), np.arange(5.0, 12.0)]  # ragged: 10 and 7 games
    a, b = stats.estimate([runs], stats.iqm, 300, seed=3), stats.estimate([runs], stats.iqm, 300, seed=3)
    assert a == b and (a.n_runs, a.n_games) == (2, 17)
    assert a.value == pytest.approx(trim_mean(np.concatenate(runs), 0.25))
    assert a.ci_low <= a.value <= a.ci_high
    assert stats.estimate([runs], stats.iqm, 300, seed=4) != a


def test_stratified_resample_keeps_each_task_its_runs():
    # task 1 scores are all 0, task 2 all 100: every resample holds 3 x 2 zeros and 2 x 4 hundreds
    tasks = [[np.zeros(2)] * 3, [np.full(4, 100.0)] * 2]
    boot = stats.resample(tasks, 50, np.random.default_rng(0))
    assert boot.shape == (50, 14) and ((boot == 0).sum(1) == 6).all() and ((boot == 100).sum(1) == 8).all()


def test_probability_of_improvement():
    rng = np.random.default_rng(0)
    runs = [rng.normal(size=40) for _ in range(3)]
    same = stats.probability_of_improvement(runs, runs, 500)
    assert same.value == 0.5 and same.ci_low < 0.5 < same.ci_high
    apart = stats.probability_of_improvement([r + 100 for r in runs], runs, 500)
    assert (apart.value, apart.ci_low, apart.ci_high) == (1.0, 1.0, 1.0)
    assert stats.probability_of_improvement(runs, [r + 100 for r in runs], 500).value == 0.0
    # ties count 1/2: against the brute-force pair count on integer scores
    x, y = rng.integers(0, 4, 30).astype(float), rng.integers(0, 4, 25).astype(float)
    brute = np.mean((x[:, None] > y[None]) + 0.5 * (x[:, None] == y[None]))
    e = stats.probability_of_improvement([x[:15], x[15:]], [y], 300)
    assert e.value == pytest.approx(brute) and e.ci_low <= e.value <= e.ci_high
    # the fast per-row count of the bootstrap equals the pair count row by row
    bx, by = rng.integers(0, 6, (20, 9)).astype(float), rng.integers(0, 6, (20, 7)).astype(float)
    values = np.unique(np.concatenate([bx.ravel(), by.ravel()]))
    assert np.allclose(stats._prob_greater_rows(bx, by, values), [stats.prob_greater(a, b) for a, b in zip(bx, by)])


def test_bad_scores_are_a_clear_error():
    with pytest.raises(ValueError, match="at least one run"):
        stats.estimate([[]])
    with pytest.raises(ValueError, match="finite"):
        stats.estimate([[np.array([1.0, np.nan])]])


def test_runs_identical_game_by_game_get_the_ci_of_one_run():
    # 5 runs that replay the same 200 games (one whole-game seed): no more information than one run, so the
    # shared-games CI is as wide as one run's; resampling each run's games independently makes it ~sqrt(5) narrower
    one = np.random.default_rng(1).exponential(3.0, size=200)
    width = lambda e: e.ci_high - e.ci_low
    single = stats.estimate([[one]], stats.mean, 2000, seed=2)
    shared = stats.estimate([[one] * 5], stats.mean, 2000, seed=2, shared_games=True)
    independent = stats.estimate([[one] * 5], stats.mean, 2000, seed=2)
    assert shared.value == pytest.approx(single.value)
    assert 0.9 <= width(shared) / width(single) <= 1.1, (width(shared), width(single))
    assert width(independent) / width(single) < 0.55


def test_shared_games_ci_covers_the_mean_when_games_are_shared():
    # 5 runs share 200 games whose effects dominate: the shared bootstrap covers the true mean ~95%, the
    # independent one far less (synthetic_coverage is the fuller table, `python -m reporting.stats`)
    hits = {True: 0, False: 0}
    for i in range(120):
        rng = np.random.default_rng([7, i])
        scores = 0.05 * rng.normal(size=(5, 1)) + rng.normal(size=(1, 200)) + 0.2 * rng.normal(size=(5, 200))
        for shared in hits:
            e = stats.estimate([list(scores)], stats.mean, 300, seed=i, shared_games=shared)
            hits[shared] += e.ci_low <= 0.0 <= e.ci_high
    assert hits[True] / 120 >= 0.88 and hits[False] / 120 <= 0.75, hits


def test_paired_difference_uses_the_same_games_for_both_agents():
    # Y = X + 1 game by game: every resample pairs the same games, so the difference's CI is exactly [-1, -1]
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 50)) + rng.normal(size=(1, 50)) * 5
    d = stats.paired_difference(x, x + 1.0, stats.mean, 500)
    assert (d.value, d.ci_low, d.ci_high) == pytest.approx((-1.0, -1.0, -1.0))
    assert (d.n_runs, d.n_games) == (4, 200)
    with pytest.raises(ValueError, match="same replicates and games"):
        stats.paired_difference(x, x[:3])


def test_t_interval_and_run_level_probability_of_improvement():
    m, low, high = stats.t_interval([1.0, 2.0, 3.0])
    assert m == 2.0 and (high - m) == pytest.approx(4.302652729749464 * 1.0 / np.sqrt(3))  # t_{0.975, 2}
    assert stats.t_interval([5.0]) is None
    # rliable's run-level P(X > Y): 3 runs above 3 runs is 1, whatever the games inside them
    e = stats.run_probability_of_improvement([5.0, 6.0, 7.0], [1.0, 2.0, 3.0], 300)
    assert (e.value, e.ci_low, e.ci_high) == (1.0, 1.0, 1.0)
    assert stats.run_probability_of_improvement([1.0, 3.0], [2.0, 2.0], 300).value == 0.5


def test_shared_probability_of_improvement_pairs_games():
    # X beats Y by 1 on every game, though games spread far more than that: paired, P(X > Y) per game is not
    # resampled away from its value by unrelated games
    rng = np.random.default_rng(4)
    y = rng.normal(size=(3, 80)) * 0 + rng.normal(size=(1, 80)) * 10
    e = stats.probability_of_improvement(list(y + 1.0), list(y), 300, shared_games=True)
    assert e.value == pytest.approx(stats.prob_greater((y + 1).ravel(), y.ravel()))
    assert e.ci_high - e.ci_low < 0.2


# ----- over bases: the sign-flip test, Holm, the IQM over runs, paired P(X > Y) -----------------------------------
def test_sign_flip_exact_p_of_small_cases():
    # all 5 bases positive: only the identity and its mirror reach |mean|: 2 / 32 two-sided, 1 / 32 one-sided
    e = stats.sign_flip_test([1.0, 2.0, 3.0, 4.0, 5.0])
    assert (e.p_two_sided, e.p_greater, e.p_less, e.n, e.flips, e.exact) == (2 / 32, 1 / 32, 1.0, 5, 32, True)
    assert e.mean == pytest.approx(3.0)
    assert stats.sign_flip_p_value([0.5, 0.5, 0.5]) == pytest.approx(0.25)  # n = 3, one sign: 2 / 8
    assert stats.sign_flip_p_value(-np.arange(1.0, 9.0)) == pytest.approx(2 / 256)  # n = 8
    assert stats.sign_flip_min_p(5) == 0.0625 and stats.sign_flip_min_p(8) == 2 / 256
    # [3, -1, -1]: sums over the 8 sign patterns are +-5, +-3 (twice), +-1: |sum| >= 1 for all 8
    assert stats.sign_flip_p_value([3.0, -1.0, -1.0]) == 1.0
    # [4, 1, 1, 1]: sums 7, 5 (x3), 3 (x3), 1, and mirrored: |sum| >= 7 twice of 16; one-sided 1 of 16
    e = stats.sign_flip_test([4.0, 1.0, 1.0, 1.0])
    assert (e.p_two_sided, e.p_greater) == (2 / 16, 1 / 16)
    # ties with the observed |mean| count, also after rounding: [0.1, 0.2, 0.3] and 0.1 + 0.2 - 0.3 ~ 0
    assert stats.sign_flip_test([0.1, 0.2, -0.3]).p_two_sided == 1.0
    assert stats.sign_flip_test([0.0, 0.0]).p_two_sided == 1.0  # no difference at all


def test_sign_flip_brute_force_and_monte_carlo():
    rng = np.random.default_rng(5)
    d = rng.normal(0.3, 1.0, size=9)
    signs = np.array(np.meshgrid(*[[1.0, -1.0]] * 9)).reshape(9, -1).T  # all 512 patterns
    means = (signs * d).mean(1)
    brute = np.mean(np.abs(means) >= abs(d.mean()) - 1e-12)
    assert stats.sign_flip_p_value(d) == pytest.approx(brute)
    assert stats.sign_flip_test(d).p_greater == pytest.approx(np.mean(means >= d.mean() - 1e-12))
    # above 20 bases: a seeded Monte Carlo that counts the identity, close to the exact p of the same kind of data
    big = rng.normal(0.4, 1.0, size=25)
    mc = stats.sign_flip_test(big, seed=1, monte_carlo_flips=50_000)
    assert not mc.exact and mc.flips == 50_001 and mc.p_two_sided >= 1 / 50_001
    assert mc == stats.sign_flip_test(big, seed=1, monte_carlo_flips=50_000)  # reproducible
    from scipy.stats import permutation_test

    ref = permutation_test((big,), np.mean, permutation_type="samples", n_resamples=50_000, random_state=2).pvalue
    assert abs(mc.p_two_sided - ref) < 0.01, (mc.p_two_sided, ref)
    with pytest.raises(ValueError, match="at least one finite"):
        stats.sign_flip_test([])


def test_sign_flip_false_positive_rate_stays_at_its_exact_size():
    rng = np.random.default_rng(9)
    for n in (5, 8):
        p = np.array([stats.sign_flip_p_value(row) for row in rng.standard_t(3, size=(1500, n))])
        rate = np.mean(p < 0.05)
        assert rate <= stats.sign_flip_size(n, 0.05) + 0.015, (n, rate)  # 0 for n = 5, 6/128 for n = 8
    assert stats.sign_flip_size(5, 0.05) == 0.0 and stats.sign_flip_size(8, 0.05) == pytest.approx(6 / 128)


def test_holm_against_a_hand_computed_example():
    # sorted 0.01, 0.02, 0.03, 0.04 (m = 4): x4, x3, x2, x1 -> 0.04, 0.06, 0.06, 0.04 -> monotone 0.04, 0.06, 0.06,
    # 0.06; given in another order, the adjusted values follow their p-values
    p = [0.03, 0.01, 0.04, 0.02]
    assert stats.holm(p) == pytest.approx([0.06, 0.04, 0.06, 0.06])
    assert stats.holm([0.5, 0.4]) == pytest.approx([0.8, 0.8])  # 0.4 x 2 = 0.8; 0.5 x 1 < 0.8: raised to 0.8
    assert stats.holm([0.9, 0.6, 0.7]) == pytest.approx([1.0, 1.0, 1.0])  # capped at 1
    assert stats.holm([0.2]) == pytest.approx([0.2]) and stats.holm([]).size == 0
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        stats.holm([0.1, 1.5])


def test_iqm_over_runs_is_the_iqm_of_the_run_means():
    # 5 run means: int(0.25 * 5) = 1 cut at each end, the mean of the middle three; the pooled games' IQM differs
    means = [1.0, 2.0, 3.0, 4.0, 100.0]
    e = stats.run_iqm(means, 500)
    assert e.value == pytest.approx(3.0) and (e.n_runs, e.n_games) == (5, 5)
    assert 1.0 <= e.ci_low <= e.value <= e.ci_high <= 100.0
    flat = stats.run_iqm([2.0] * 4, 100)
    assert (flat.value, flat.ci_low, flat.ci_high) == (2.0, 2.0, 2.0)
    assert stats.run_iqm(list(range(8)), 100).value == pytest.approx(3.5)  # cuts 2 at each end: mean of 2..5


def test_paired_probability_of_improvement_over_bases():
    x, y = [5.0, 1.0, 3.0, 2.0], [4.0, 2.0, 3.0, 0.0]  # X wins bases 1 and 4, loses 2, ties 3: (2 + 0.5) / 4
    e = stats.paired_probability_of_improvement(x, y, 1000)
    assert e.value == pytest.approx(0.625) and 0.0 <= e.ci_low <= e.value <= e.ci_high <= 1.0
    # paired, not pooled: X is above Y on every base, though bases differ far more than X and Y do (rliable's
    # unpaired run-level P(X > Y) is 6/9 here)
    x, y = [1.0, 11.0, 21.0], [0.5, 10.5, 20.5]
    e = stats.paired_probability_of_improvement(x, y, 300)
    assert (e.value, e.ci_low, e.ci_high) == (1.0, 1.0, 1.0)
    assert stats.run_probability_of_improvement(x, y, 300).value == pytest.approx(6 / 9)
    with pytest.raises(ValueError, match="the same"):
        stats.paired_probability_of_improvement([1.0, 2.0], [1.0])
