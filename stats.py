"""stats.py — the statistics every table of report.py uses: mean, IQM, std over seeds, stratified bootstrap CIs,
probability of improvement.

The definitions are rliable's (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), written out
here with numpy because rliable 1.2.0 cannot be used in this environment: its dependency arch 7.2 fails to
import with pandas 3.1, which minatar pulls in.

Scores come as `runs_by_task`: a list over tasks (games) of a list over runs (seeds) of 1-D arrays of per-game scores
(one score per run is an array of length 1). Every statistic is computed on the pooled scores of all runs and tasks.
  - IQM: the interquartile mean, the 25% trimmed mean (= scipy.stats.trim_mean(x, 0.25), rliable's `aggregate_iqm`).
  - 95% CIs: a stratified percentile bootstrap. Each resample draws, within each task independently (stratified),
    as many runs as the task has, with replacement (rliable's StratifiedBootstrap over runs), and within each drawn
    run as many of its games as it has, with replacement (the second level: rliable's scores are one number per
    run, ours are whole games); the CI is the (2.5, 97.5) percentiles of the statistic over the resamples. The
    bootstrap seed and the number of resamples are arguments (default 2,000), so a table is reproducible.
  - std over seeds: ddof 1; None (shown as "—") for n = 1.
  - probability of improvement P(X > Y): the Mann-Whitney U statistic / (n_X n_Y) = the probability that a random
    score of X beats a random score of Y, ties counting 1/2; here over the pooled per-game scores of the two agents
    (rliable: over runs, averaged over tasks). Its CI resamples X and Y independently, each as above (whole games
    of two agents played with one evaluator seed share their start states: treating them as independent makes
    the CI wider, not narrower).

What the CIs are worth (measured, 95% CIs of the mean, 300 repeats): 10 seeds whose means spread with sd 1, 20
games each of sd 1: coverage 0.92; 10 seeds without a seed effect: 0.98 (the two levels count the games' noise
twice); 1 seed of 100 skewed games: 0.95. With 3 seeds the percentile bootstrap is too narrow: 0.71 when the
seeds' means spread with sd 1 (200 games of sd 1 each), 0.85 with sd 0.1. Read a 3-seed CI as a lower bound of
the uncertainty. scipy is not imported: its import alone costs seconds in every report.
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


def resample(runs_by_task: Sequence[Runs], num_resamples: int, rng: np.random.Generator) -> np.ndarray | list:
    """Bootstrap resamples of the pooled scores: runs within each task, then games within each drawn run.

    A (num_resamples, n_games) array when every run of a task has the same number of games (the usual case),
    else a list of num_resamples 1-D arrays (their lengths vary with the drawn runs)."""
    tasks = _check(runs_by_task, "resample")
    parts, ragged = [], False
    for runs in tasks:
        lengths = np.array([r.size for r in runs])
        picked = rng.integers(0, len(runs), size=(num_resamples, len(runs)))  # runs with replacement
        if (lengths == lengths[0]).all():
            scores = np.stack(runs)  # (runs, games)
            games = rng.integers(0, lengths[0], size=(num_resamples, len(runs), lengths[0]))
            parts.append(scores[picked[..., None], games].reshape(num_resamples, -1))
        else:
            ragged = True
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
             seed: int = BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> Estimate:
    """The statistic of the pooled scores with its stratified bootstrap CI (see the module docstring)."""
    tasks = _check(runs_by_task, "estimate")
    if num_resamples < 1:
        raise ValueError(f"num_resamples {num_resamples}: expected >= 1")
    pooled = np.concatenate([r for runs in tasks for r in runs])
    boot = _apply(statistic, resample(tasks, num_resamples, np.random.default_rng(seed)))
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
                               seed: int = BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> Estimate:
    """P(X > Y) over the pooled per-game scores of agents X and Y (one task), with a bootstrap CI that resamples
    X's and Y's seeds and games independently. n_runs / n_games are X's (the caller has Y's)."""
    x_tasks = _check([x_runs], "probability_of_improvement X")
    y_tasks = _check([y_runs], "probability_of_improvement Y")
    x, y = np.concatenate(x_tasks[0]), np.concatenate(y_tasks[0])
    rng = np.random.default_rng(seed)
    bx, by = resample(x_tasks, num_resamples, rng), resample(y_tasks, num_resamples, rng)
    if isinstance(bx, np.ndarray) and isinstance(by, np.ndarray):
        boot = _prob_greater_rows(bx, by, np.unique(np.concatenate([x, y])))
    else:
        boot = np.array([float(prob_greater(a, b)) for a, b in zip(bx, by)])
    low, high = _percentiles(boot, confidence)
    return Estimate(float(prob_greater(x, y)), low, high, len(x_tasks[0]), int(x.size))
