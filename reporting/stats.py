"""reporting/stats.py — the statistics every table of report.py and replicates.py uses: mean, IQM, bootstrap CIs over
runs and games, paired differences, a t-interval over replicates, two probabilities of improvement, and over bases
the exact sign-flip test, Holm's correction, the IQM over runs and the paired P(X > Y).

The definitions are rliable's (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), written out
here with numpy because rliable 1.2.0 cannot be used in this environment: its dependency arch 7.2 fails to
import with pandas 3.1, which minatar pulls in.

Scores come as `runs_by_task`: a list over tasks (games) of a list over runs (seeds, replicates) of 1-D arrays of
per-game scores (one score per run is an array of length 1). Every statistic is computed on the pooled scores.
  - IQM: the interquartile mean, the 25% trimmed mean (= scipy.stats.trim_mean(x, 0.25), rliable's `aggregate_iqm`).
  - 95% CIs: a stratified percentile bootstrap. Each resample draws, within each task, as many runs as the task
    has, with replacement (rliable's StratifiedBootstrap over runs), and as many games as a run has, with
    replacement (the second level: rliable's scores are one number per run, ours are whole games).
    `shared_games=True` is for whole-game tests, where game j of every run starts from the same state and random
    stream (one whole-game seed, games keyed by index): the resample draws one set of game indices for all runs
    (and, in paired_difference / probability_of_improvement, for both agents), so that runs which replay the same
    games add no false precision: 5 runs identical game by game get the CI of one. Without it each run's games
    are drawn independently (right for games that do not repeat across runs, e.g. training episodes).
  - paired_difference: mean(X - Y) game by game on the same replicates and game indices, with the shared bootstrap.
  - t_interval: mean of the replicate means +- t_{n-1} sd / sqrt(n): what 10 or fewer replicates support.
  - probability_of_improvement: P(X > Y) over the pooled per-game scores (Mann-Whitney U / (n_X n_Y), ties 1/2);
    run_probability_of_improvement: rliable's, over runs: P(mean of a run of X > mean of a run of Y).
  - std over seeds: ddof 1; None (shown as "—") for n = 1.

Coverage of the 95% CI of the mean, measured by `python -m reporting.stats` (2026-12-20, 400 repeats each, 400
resamples; synthetic runs that share 200 games: score[r, g] = run_sd N_r + game_sd N_g + noise_sd N_rg, true mean 0):

    runs  run sd  game sd  noise sd | shared bootstrap  independent bootstrap  t over run means
       5    0.00     1.00      0.00 |            0.943                  0.627             0.000 (identical runs)
       5    0.05     1.00      0.20 |            0.935                  0.682             0.595
       5    0.50     1.00      0.30 |            0.853                  0.800             0.953
       3    0.50     1.00      0.30 |            0.760                  0.723             0.963
      10    0.50     1.00      0.30 |            0.870                  0.850             0.910
       5    1.00     0.20      1.00 |            0.807                  0.815             0.960

When the games dominate (rows 1-2) the shared bootstrap holds its 95% and the independent one does not; when the
runs (bases) differ, the percentile bootstrap over 3-10 runs is too narrow (0.76-0.87) and the t-interval over the
run means covers (0.91-0.96), while it fails when the games dominate (the run means share the games' noise). Neither
interval alone is safe at 3-10 replicates: replicates.py's verdict rests on the sign-flip test below (Holm-adjusted),
and its "intervals" column keeps the earlier rule (both intervals exclude 0).

Over bases (one number per base: its mean, or the mean of a paired difference; replicates.py):
  - sign_flip_test: the exact paired sign-flip (permutation) test of the mean difference over n bases: under the
    null each base's difference is symmetric about 0, so all 2^n sign patterns are equally likely; the two-sided p is
    the fraction of patterns whose |mean| reaches the observed one (the identity counted). Its smallest two-sided p is
    2 / 2^n = 2^(1-n): 0.0625 with 5 bases (never below alpha 0.05), 2/64 = 0.031 with 6, 2/256 = 0.0078 with 8.
    Exact up to 20 bases; above, a seeded Monte Carlo of 200,000 flips (exact=False, p = (1 + hits) / (1 + flips)).
  - holm: Holm-Bonferroni step-down adjusted p-values over a family of contrasts.
  - run_iqm: rliable's aggregate IQM over runs: the IQM of the n run-level scores (base means), with a bootstrap CI
    over runs; beside estimate(..., iqm), which is the IQM of the pooled games.
  - paired_probability_of_improvement: the fraction of bases where X's base mean exceeds Y's (ties 1/2), with a
    bootstrap CI over bases (the same bases drawn for both).

The sign-flip test under the null and under a shift, measured by `python -m reporting.stats sign-flip` (2026-12-21,
10,000 simulated experiments per row, alpha 0.05 two-sided; rejection rate, t-test over bases beside it):

    bases  noise shift   min p exact size sign-flip t-test
        5 normal   0.0  0.0625     0.0000     0.000  0.046
        5 normal   1.0  0.0625     0.0000     0.000  0.398
        5     t2   0.0  0.0625     0.0000     0.000  0.036
        5     t2   1.0  0.0625     0.0000     0.000  0.228
        6 normal   0.0  0.0312     0.0312     0.030  0.050
        6 normal   1.0  0.0312     0.0312     0.350  0.502
        6     t2   0.0  0.0312     0.0312     0.029  0.031
        6     t2   1.0  0.0312     0.0312     0.237  0.274
        8 normal   0.0  0.0078     0.0469     0.044  0.046
        8 normal   1.0  0.0078     0.0469     0.654  0.677
        8     t2   0.0  0.0078     0.0469     0.044  0.030
        8     t2   1.0  0.0078     0.0469     0.408  0.360
       12 normal   0.0  0.0005     0.0498     0.050  0.049
       12 normal   1.0  0.0005     0.0498     0.882  0.883
       12     t2   0.0  0.0005     0.0498     0.050  0.035
       12     t2   1.0  0.0005     0.0498     0.504  0.458

Under the null (shift 0) the sign-flip test rejects at most its exact size (<= alpha, 0 with 5 bases: it cannot
reject at all), with normal and heavy-tailed noise alike; the t-test's rate drifts below alpha with heavy tails and
its validity rests on normality that 5-10 bases cannot check. Power at a shift of one noise sd: 0.35 with 6 bases,
0.65 with 8, 0.88 with 12 (normal noise).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
NUM_RESAMPLES = 2000
BOOTSTRAP_SEED = 0

Runs = Sequence[np.ndarray]  # one task's runs (seeds), each a 1-D array of per-game scores
Statistic = Callable[..., np.ndarray]  # f(x, axis=-1) on a pooled sample (1-D) or a stack of them (2-D)


@dataclass(frozen=True)
class Estimate:
    value: float  # the statistic on the observed scores
    ci_low: float  # the 95% bootstrap CI (percentiles)
    ci_high: float
    n_runs: int  # runs (seeds) over all tasks
    n_games: int  # scores over all runs and tasks


def mean(x, axis=-1) -> np.ndarray:
    return np.mean(np.asarray(x, float), axis=axis)


def iqm(x, axis=-1) -> np.ndarray:
    """The interquartile mean: mean of the sorted scores with int(0.25 n) cut at each end (scipy's trim_mean)."""
    x = np.sort(np.asarray(x, float), axis=axis)
    n = x.shape[axis]
    cut = int(0.25 * n)
    return np.mean(np.take(x, np.arange(cut, n - cut), axis=axis), axis=axis)


def std_ddof1(values) -> float | None:
    """Sample std (ddof 1) of independent values, e.g. seeds' means; None for n < 2 (no spread to estimate)."""
    values = np.asarray(values, float)
    return float(np.std(values, ddof=1)) if values.size >= 2 else None


def _check(runs_by_task: Sequence[Runs], what: str) -> list[list[np.ndarray]]:
    tasks = [[np.asarray(r, float).reshape(-1) for r in runs] for runs in runs_by_task]
    if not tasks or any(not runs for runs in tasks) or any(r.size == 0 for runs in tasks for r in runs):
        raise ValueError(f"{what}: expected at least one task, each with at least one run of at least one score")
    if any(not np.isfinite(r).all() for runs in tasks for r in runs):
        raise ValueError(f"{what}: expected finite scores (got NaN or inf)")
    return tasks


def resample(runs_by_task: Sequence[Runs], num_resamples: int, rng: np.random.Generator,
             shared_games: bool = False) -> np.ndarray | list:
    """Bootstrap resamples of the pooled scores: runs within each task, then games within each drawn run.

    shared_games: every run of a task played the same games (game j of each run = one start state and stream), so
    one set of game indices is drawn per resample and task for all its runs; drawn first, so two calls with equal
    shapes and equally seeded generators draw the same games (and runs): a paired resample of two agents.
    A (num_resamples, n_games) array when every run of a task has the same number of games (the usual case),
    else a list of num_resamples 1-D arrays (their lengths vary with the drawn runs)."""
    tasks = _check(runs_by_task, "resample")
    parts, ragged = [], False
    for runs in tasks:
        lengths = np.array([r.size for r in runs])
        if shared_games and not (lengths == lengths[0]).all():
            raise ValueError(f"resample: shared_games needs every run of a task to play the same games, got "
                             f"{sorted(set(lengths.tolist()))} games per run")
        if (lengths == lengths[0]).all():
            scores = np.stack(runs)  # (runs, games)
            if shared_games:
                games = rng.integers(0, lengths[0], size=(num_resamples, 1, lengths[0]))
                picked = rng.integers(0, len(runs), size=(num_resamples, len(runs)))
            else:
                picked = rng.integers(0, len(runs), size=(num_resamples, len(runs)))  # runs with replacement
                games = rng.integers(0, lengths[0], size=(num_resamples, len(runs), lengths[0]))
            parts.append(scores[picked[..., None], games].reshape(num_resamples, -1))
        else:
            ragged = True
            picked = rng.integers(0, len(runs), size=(num_resamples, len(runs)))
            parts.append([np.concatenate([runs[k][rng.integers(0, lengths[k], lengths[k])] for k in row])
                          for row in picked])
    if not ragged:
        return np.concatenate(parts, axis=1)
    as_lists = [p if isinstance(p, list) else list(p) for p in parts]
    return [np.concatenate(row) for row in zip(*as_lists)]


def _apply(statistic: Statistic, samples) -> np.ndarray:
    if isinstance(samples, np.ndarray):
        return np.asarray(statistic(samples, axis=-1), float)
    return np.array([float(statistic(s, axis=-1)) for s in samples])


def _percentiles(values: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(values, [tail, 100 - tail])
    return float(low), float(high)


def estimate(runs_by_task: Sequence[Runs], statistic: Statistic = mean, num_resamples: int = NUM_RESAMPLES,
             seed: int = BOOTSTRAP_SEED, confidence: float = CONFIDENCE, shared_games: bool = False) -> Estimate:
    """The statistic of the pooled scores with its stratified bootstrap CI (see the module docstring)."""
    tasks = _check(runs_by_task, "estimate")
    if num_resamples < 1:
        raise ValueError(f"num_resamples {num_resamples}: expected >= 1")
    pooled = np.concatenate([r for runs in tasks for r in runs])
    boot = _apply(statistic, resample(tasks, num_resamples, np.random.default_rng(seed), shared_games))
    low, high = _percentiles(boot, confidence)
    return Estimate(float(statistic(pooled, axis=-1)), low, high, sum(map(len, tasks)), int(pooled.size))


def prob_greater(x, y) -> float:
    """P(X > Y) + P(X = Y) / 2 between the 1-D samples x and y: Mann-Whitney U / (n_x n_y) (a tie counts 1/2)."""
    x, y = np.asarray(x, float).reshape(-1), np.sort(np.asarray(y, float).reshape(-1))
    below = np.searchsorted(y, x, side="left")  # Y's scores strictly below each score of X
    equal = np.searchsorted(y, x, side="right") - below
    return float((below + 0.5 * equal).sum() / (x.size * y.size))


def _prob_greater_rows(x: np.ndarray, y: np.ndarray, values: np.ndarray) -> np.ndarray:
    """prob_greater per row of two (R, n) stacks whose entries are all in `values` (sorted, unique), by counting
    on that grid: O(R n), no sort per row."""
    rows, k = x.shape[0], values.size
    offsets = np.arange(rows)[:, None] * k
    count_x = np.bincount((np.searchsorted(values, x) + offsets).ravel(), minlength=rows * k).reshape(rows, k)
    count_y = np.bincount((np.searchsorted(values, y) + offsets).ravel(), minlength=rows * k).reshape(rows, k)
    below_y = np.cumsum(count_y, axis=1) - count_y  # Y's scores strictly below each value
    return (count_x * (below_y + 0.5 * count_y)).sum(axis=1) / (x.shape[1] * y.shape[1])


def probability_of_improvement(x_runs: Runs, y_runs: Runs, num_resamples: int = NUM_RESAMPLES,
                               seed: int = BOOTSTRAP_SEED, confidence: float = CONFIDENCE,
                               shared_games: bool = False) -> Estimate:
    """P(X > Y) over the pooled per-game scores of agents X and Y (one task), with a bootstrap CI. Without
    shared_games X's and Y's runs and games are resampled independently; with it both draw the same game indices
    (and the same run indices when they have as many runs: runs paired by replicate). n_runs / n_games are X's."""
    x_tasks = _check([x_runs], "probability_of_improvement X")
    y_tasks = _check([y_runs], "probability_of_improvement Y")
    x, y = np.concatenate(x_tasks[0]), np.concatenate(y_tasks[0])
    if shared_games:  # equally seeded generators: the same indices for both agents
        bx = resample(x_tasks, num_resamples, np.random.default_rng(seed), True)
        by = resample(y_tasks, num_resamples, np.random.default_rng(seed), True)
    else:
        rng = np.random.default_rng(seed)
        bx, by = resample(x_tasks, num_resamples, rng), resample(y_tasks, num_resamples, rng)
    if isinstance(bx, np.ndarray) and isinstance(by, np.ndarray):
        boot = _prob_greater_rows(bx, by, np.unique(np.concatenate([x, y])))
    else:
        boot = np.array([float(prob_greater(a, b)) for a, b in zip(bx, by)])
    low, high = _percentiles(boot, confidence)
    return Estimate(float(prob_greater(x, y)), low, high, len(x_tasks[0]), int(x.size))


def _as_matrix(runs: Runs | np.ndarray, what: str) -> np.ndarray:
    """(replicates, games) scores of one agent whose replicates all played the same games."""
    rows = _check([runs], what)[0]
    if len({r.size for r in rows}) != 1:
        raise ValueError(f"{what}: expected every replicate to play the same games, got "
                         f"{sorted({r.size for r in rows})} games per replicate")
    return np.stack(rows)


def paired_difference(x_runs: Runs | np.ndarray, y_runs: Runs | np.ndarray, statistic: Statistic = mean,
                      num_resamples: int = NUM_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                      confidence: float = CONFIDENCE) -> Estimate:
    """statistic(X - Y) over the per-game differences of two agents that played the same games on the same
    replicates (row r = replicate r, column g = game g for both), with the shared bootstrap (replicates and game
    indices drawn together): what a paired comparison of two agents supports."""
    x, y = _as_matrix(x_runs, "paired_difference X"), _as_matrix(y_runs, "paired_difference Y")
    if x.shape != y.shape:
        raise ValueError(f"paired_difference: X has {x.shape[0]} replicates x {x.shape[1]} games, Y "
                         f"{y.shape[0]} x {y.shape[1]}: expected the same replicates and games")
    return estimate([list(x - y)], statistic, num_resamples, seed, confidence, shared_games=True)


def t_interval(values, confidence: float = CONFIDENCE) -> tuple[float, float, float] | None:
    """(mean, low, high): Student's t-interval of the mean of independent values (e.g. replicate means, or their
    paired differences); None for fewer than 2 values."""
    values = np.asarray(values, float).reshape(-1)
    if values.size < 2:
        return None
    from scipy.stats import t  # imported here: scipy's import alone costs seconds

    half = float(t.ppf(0.5 + confidence / 2, values.size - 1)) * float(np.std(values, ddof=1)) / np.sqrt(values.size)
    m = float(np.mean(values))
    return m, m - half, m + half


def run_probability_of_improvement(x_means, y_means, num_resamples: int = NUM_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                                   confidence: float = CONFIDENCE) -> Estimate:
    """rliable's probability of improvement for one task: P(a run of X scores above a run of Y), over the runs'
    mean scores (ties 1/2), with a bootstrap CI over X's and Y's runs drawn independently (rliable's
    StratifiedBootstrap). n_runs and n_games are X's runs."""
    x, y = np.asarray(x_means, float).reshape(-1), np.asarray(y_means, float).reshape(-1)
    _check([[x], [y]], "run_probability_of_improvement")
    rng = np.random.default_rng(seed)
    bx = x[rng.integers(0, x.size, size=(num_resamples, x.size))]
    by = y[rng.integers(0, y.size, size=(num_resamples, y.size))]
    boot = _prob_greater_rows(bx, by, np.unique(np.concatenate([x, y])))
    low, high = _percentiles(boot, confidence)
    return Estimate(prob_greater(x, y), low, high, int(x.size), int(x.size))


# ----- over bases: one number per base -----------------------------------------------------------------------------
EXACT_MAX_N = 20  # 2^20 sign patterns (8 MB of sums) is exact in well under a second; above, Monte Carlo
MONTE_CARLO_FLIPS = 200_000
TIE_TOLERANCE = 1e-9  # relative to sum |d|: a flip whose sum equals the observed one up to rounding reaches it


@dataclass(frozen=True)
class SignFlip:
    mean: float  # the observed statistic: the mean of the per-base differences
    p_two_sided: float  # P(|mean of a flip| >= |observed|)
    p_greater: float  # one-sided, alternative mean > 0: P(mean of a flip >= observed)
    p_less: float  # one-sided, alternative mean < 0: P(mean of a flip <= observed)
    n: int  # bases
    flips: int  # sign patterns counted: 2^n exact, else the Monte Carlo's draws (+ the identity)
    exact: bool


def sign_flip_min_p(n: int) -> float:
    """The smallest two-sided p the exact sign-flip test can give with n bases: the identity and its mirror, 2 / 2^n."""
    return 1.0 if n < 1 else 2.0 ** (1 - n)


def sign_flip_test(differences, seed: int = BOOTSTRAP_SEED, monte_carlo_flips: int = MONTE_CARLO_FLIPS) -> SignFlip:
    """The paired sign-flip test of mean(d) = 0 over bases (d_i: base i's mean difference X - Y): exact over all 2^n
    sign patterns for n <= EXACT_MAX_N, else a seeded Monte Carlo that counts the identity (p >= 1 / (1 + flips))."""
    d = np.asarray(differences, float).reshape(-1)
    if d.size == 0 or not np.isfinite(d).all():
        raise ValueError(f"sign_flip_test: expected at least one finite per-base difference, got {d.tolist()}")
    observed = float(d.sum())
    tol = TIE_TOLERANCE * max(float(np.abs(d).sum()), 1e-300)
    if d.size <= EXACT_MAX_N:
        sums = np.zeros(1)
        for x in d:  # every sign pattern's sum, by doubling: 2^n values
            sums = np.concatenate([sums + x, sums - x])
        greater, less = sums >= observed - tol, sums <= observed + tol
        both = np.abs(sums) >= abs(observed) - tol
        return SignFlip(observed / d.size, float(both.mean()), float(greater.mean()), float(less.mean()), int(d.size),
                        int(sums.size), True)
    rng = np.random.default_rng(seed)
    counts, done = np.zeros(3), 0
    while done < monte_carlo_flips:  # in chunks: memory stays ~10 MB whatever n
        k = min(monte_carlo_flips - done, max(1, 1_000_000 // d.size))
        sums = (rng.choice([-1.0, 1.0], size=(k, d.size)) * d).sum(1)
        counts += [(np.abs(sums) >= abs(observed) - tol).sum(), (sums >= observed - tol).sum(),
                   (sums <= observed + tol).sum()]
        done += k
    both, greater, less = (1 + counts) / (1 + monte_carlo_flips)
    return SignFlip(observed / d.size, float(both), float(greater), float(less), int(d.size), monte_carlo_flips + 1,
                    False)


def sign_flip_p_value(differences) -> float:
    """The two-sided p of sign_flip_test: with 5 bases at least 2/32 = 0.0625, with 8 at least 2/256."""
    return sign_flip_test(differences).p_two_sided


def holm(p_values) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (step-down): the i-th smallest p times (m - i + 1), made monotone in that
    order and capped at 1; reject where adjusted < alpha (the family-wise error rate stays <= alpha)."""
    p = np.asarray(p_values, float).reshape(-1)
    if ((p < 0) | (p > 1) | ~np.isfinite(p)).any():
        raise ValueError(f"holm: expected p-values in [0, 1], got {p.tolist()}")
    order = np.argsort(p, kind="stable")
    adjusted = np.empty_like(p)
    adjusted[order] = np.minimum(1.0, np.maximum.accumulate((p.size - np.arange(p.size)) * p[order]))
    return adjusted


def run_iqm(run_scores, num_resamples: int = NUM_RESAMPLES, seed: int = BOOTSTRAP_SEED,
            confidence: float = CONFIDENCE) -> Estimate:
    """rliable's aggregate IQM over runs for one task: the IQM of the n run-level scores (e.g. base means), with a
    percentile bootstrap CI that draws n runs with replacement. n_games is n (one score per run)."""
    x = np.asarray(run_scores, float).reshape(-1)
    _check([[x]], "run_iqm")
    boot = iqm(x[np.random.default_rng(seed).integers(0, x.size, size=(num_resamples, x.size))], axis=-1)
    low, high = _percentiles(boot, confidence)
    return Estimate(float(iqm(x)), low, high, int(x.size), int(x.size))


def paired_probability_of_improvement(x_means, y_means, num_resamples: int = NUM_RESAMPLES,
                                      seed: int = BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> Estimate:
    """P(X > Y) paired over bases: the fraction of bases where X's base mean exceeds Y's on the same base (ties 1/2),
    with a bootstrap CI that draws the same bases for both agents."""
    x, y = np.asarray(x_means, float).reshape(-1), np.asarray(y_means, float).reshape(-1)
    _check([[x], [y]], "paired_probability_of_improvement")
    if x.shape != y.shape:
        raise ValueError(f"paired_probability_of_improvement: X has {x.size} bases, Y {y.size}: expected the same")
    wins = (x > y) + 0.5 * (x == y)
    boot = wins[np.random.default_rng(seed).integers(0, x.size, size=(num_resamples, x.size))].mean(1)
    low, high = _percentiles(boot, confidence)
    return Estimate(float(wins.mean()), low, high, int(x.size), int(x.size))


def sign_flip_size(n: int, alpha: float) -> float:
    """The exact test's false-positive rate at alpha for continuous symmetric differences (no ties): its two-sided p
    is uniform on {2/2^n, 4/2^n, ..., 1}, so P(p < alpha) is the largest such value below alpha (0 for n <= 5)."""
    step = 2.0 ** (1 - n)
    return step * (np.ceil(alpha / step) - 1)


def synthetic_sign_flip(experiments: int = 10_000, alpha: float = 0.05) -> list[dict]:
    """Rejection rates at alpha (two-sided) of the sign-flip test and of the t-test over bases on simulated
    experiments with a known answer: per-base differences d_i = shift + noise, noise symmetric about 0 (normal,
    or Student t with 2 degrees of freedom: heavy tails), n bases. shift 0: the false-positive rate; > 0: the power."""
    from scipy.stats import ttest_1samp

    rows = []
    for n in (5, 6, 8, 12):
        for noise in ("normal", "t2"):
            for shift in (0.0, 1.0):
                rng = np.random.default_rng([n, len(noise), int(10 * shift)])
                e = rng.normal(size=(experiments, n)) if noise == "normal" else rng.standard_t(2, (experiments, n))
                d = shift + e
                flip = np.mean([sign_flip_test(row).p_two_sided < alpha for row in d])
                t = np.mean(ttest_1samp(d, 0.0, axis=1).pvalue < alpha)
                rows.append({"n": n, "noise": noise, "shift": shift, "sign_flip": float(flip), "t": float(t),
                             "min_p": sign_flip_min_p(n), "size": float(sign_flip_size(n, alpha))})
    return rows


def print_sign_flip_table(rows: list[dict]) -> None:
    print(f"{'bases':>5s} {'noise':>6s} {'shift':>5s} {'min p':>7s} {'exact size':>10s} {'sign-flip':>9s} "
          f"{'t-test':>6s}")
    for r in rows:
        print(f"{r['n']:5d} {r['noise']:>6s} {r['shift']:5.1f} {r['min_p']:7.4f} {r['size']:10.4f} "
              f"{r['sign_flip']:9.3f} {r['t']:6.3f}")


def synthetic_coverage(repeats: int = 400, resamples: int = 400) -> list[dict]:
    """Monte Carlo coverage of the 95% CI of the mean (true mean 0) on runs that share their games:
    score[r, g] = run_sd * N(0,1)_r + game_sd * N(0,1)_g + noise_sd * N(0,1)_rg, 200 games."""
    settings = [(5, 0.0, 1.0, 0.0), (5, 0.05, 1.0, 0.2), (5, 0.5, 1.0, 0.3), (3, 0.5, 1.0, 0.3), (10, 0.5, 1.0, 0.3),
                (5, 1.0, 0.2, 1.0)]
    rows = []
    for n_runs, run_sd, game_sd, noise_sd in settings:
        hits = {"shared": 0, "independent": 0, "t": 0}
        for i in range(repeats):
            rng = np.random.default_rng([n_runs, i])
            scores = (run_sd * rng.normal(size=(n_runs, 1)) + game_sd * rng.normal(size=(1, 200))
                      + noise_sd * rng.normal(size=(n_runs, 200)))
            for name, shared in (("shared", True), ("independent", False)):
                e = estimate([list(scores)], mean, resamples, seed=i, shared_games=shared)
                hits[name] += e.ci_low <= 0.0 <= e.ci_high
            t = t_interval(scores.mean(1))
            hits["t"] += t[1] <= 0.0 <= t[2]
        rows.append({"runs": n_runs, "run_sd": run_sd, "game_sd": game_sd, "noise_sd": noise_sd,
                     **{k: v / repeats for k, v in hits.items()}})
    return rows


if __name__ == "__main__":
    import sys

    which = sys.argv[1] if len(sys.argv) > 1 else "all"
    if which not in ("all", "coverage", "sign-flip"):
        raise SystemExit(f"error: python -m reporting.stats [coverage | sign-flip], got {which!r}")
    if which in ("all", "sign-flip"):
        print("sign-flip test over bases, alpha 0.05 two-sided: rejection rate of 10,000 simulated experiments "
              "(d_i = shift + symmetric noise of scale 1; shift 0: false positives, > 0: power; exact size: the "
              "test's false-positive rate in theory; Monte Carlo sd about 0.002)")
        print_sign_flip_table(synthetic_sign_flip())
    if which in ("all", "coverage"):
        print("coverage of the 95% CI of the mean, runs sharing 200 games (score = run + game + noise effects)")
        print(f"{'runs':>4s} {'run sd':>6s} {'game sd':>7s} {'noise sd':>8s} {'shared':>7s} {'indep.':>7s} "
              f"{'t (runs)':>8s}")
        for row in synthetic_coverage():
            print(f"{row['runs']:4d} {row['run_sd']:6.2f} {row['game_sd']:7.2f} {row['noise_sd']:8.2f} "
                  f"{row['shared']:7.3f} {row['independent']:7.3f} {row['t']:8.3f}")
