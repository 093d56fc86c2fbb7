"""plateau.py — the plateau rule of Sec. 3.3.1 ("train until the score plateaus"), as the trainer applies it after
every update (--stop-on-plateau) and as the tests and reports replay it over a finished run's games.

The rule compares two adjacent windows of --plateau-window-steps agent steps of per-game scores at each window
boundary: a check passes when the one-sided 95% upper bound (Welch's t) of the relative improvement is below
--plateau-min-improvement; two passing checks in a row are a plateau.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

PLATEAU_CONFIDENCE = 0.95  # one-sided: a check passes only when the improvement is significantly below the bar
PLATEAU_SCORE_FLOOR = 1.0  # game points: the relative improvement of a mean score near 0 is taken against 1 point


@dataclass
class PlateauCheck:
    """One comparison of two adjacent windows of per-game scores, (b - 2W, b - W] and (b - W, b] at boundary b."""
    boundary_step: int
    games_previous: int
    games_recent: int
    mean_previous: float | None
    mean_recent: float | None
    improvement: float | None  # (mean_recent - mean_previous) / max(|mean_previous|, PLATEAU_SCORE_FLOOR)
    upper_bound: float | None  # its one-sided 95% upper confidence bound (Welch's t)
    passed: bool | None  # upper_bound < min_improvement; None: too few games, the check does not count


def welch_upper_bound(previous: np.ndarray, recent: np.ndarray, confidence: float) -> float:
    """One-sided upper confidence bound of mean(recent) - mean(previous) by Welch's t (unequal variances,
    Welch-Satterthwaite degrees of freedom)."""
    from scipy import stats

    difference = float(recent.mean() - previous.mean())
    var_previous, var_recent = previous.var(ddof=1) / len(previous), recent.var(ddof=1) / len(recent)
    se_squared = var_previous + var_recent
    if se_squared == 0:  # every game of both windows scored the same: the difference is exact
        return difference
    dof = se_squared ** 2 / (var_previous ** 2 / (len(previous) - 1) + var_recent ** 2 / (len(recent) - 1))
    return difference + float(stats.t.ppf(confidence, dof)) * math.sqrt(se_squared)


def plateau_check(game_steps: list[int], game_scores: list[float], boundary_step: int, window_steps: int,
                  min_games: int, min_improvement: float) -> PlateauCheck:
    """The plateau rule's check at one window boundary, from the per-game scores and the agent step at which each
    game ended (in step order). It passes when even the optimistic end of the improvement's 95% confidence
    interval is below `min_improvement`: the mean game score has stopped rising by that much per window. The
    bound is Welch's on the difference of the means, divided by max(|mean_previous|, 1 point) as if that were
    exact. It errs towards "still improving": with per-game sd s and n games per window a check passes only when
    about 1.645 s sqrt(2 / n) is below min_improvement x the mean (mean 80, sd 30, 5%: some 2,000 games a window
    pass reliably, 200 hardly ever), so a run with few games is not stopped."""
    steps = np.asarray(game_steps, dtype=np.int64)
    scores = np.asarray(game_scores, dtype=np.float64)
    start, middle, end = np.searchsorted(steps, [boundary_step - 2 * window_steps, boundary_step - window_steps,
                                                 boundary_step], side="right")
    previous, recent = scores[start:middle], scores[middle:end]
    means = [float(w.mean()) if len(w) else None for w in (previous, recent)]
    if min(len(previous), len(recent)) < max(min_games, 2):  # a variance needs 2 games
        return PlateauCheck(boundary_step, len(previous), len(recent), *means, None, None, None)
    scale = max(abs(means[0]), PLATEAU_SCORE_FLOOR)
    improvement = (means[1] - means[0]) / scale
    upper_bound = welch_upper_bound(previous, recent, PLATEAU_CONFIDENCE) / scale
    return PlateauCheck(boundary_step, len(previous), len(recent), *means, improvement, upper_bound,
                        bool(upper_bound < min_improvement))


def plateau_reached(checks: list[dict]) -> bool:
    """A plateau: the last two checks (at adjacent boundaries) both passed; a check that did not count breaks it."""
    return len(checks) >= 2 and checks[-1]["passed"] is True and checks[-2]["passed"] is True


def check_boundaries(previous_step: int, global_step: int, window_steps: int) -> list[int]:
    """The window boundaries (multiples of window_steps) in (previous_step, global_step] at which a check can run:
    from 2 windows on, the first with a previous window."""
    first = max(previous_step // window_steps + 1, 2) * window_steps
    return list(range(first, global_step + 1, window_steps))


def plateau_step(game_steps: list[int], game_scores: list[float], last_step: int, window_steps: int,
                 min_games: int, min_improvement: float) -> int | None:
    """The first boundary at which the rule declares a plateau over a whole run's games (None: it does not
    within last_step), the trainer's rule replayed offline, as on synthetic curves in the tests."""
    checks = []
    for boundary in check_boundaries(0, last_step, window_steps):
        checks.append(asdict(plateau_check(game_steps, game_scores, boundary, window_steps, min_games,
                                           min_improvement)))
        if plateau_reached(checks):
            return boundary
    return None


def check_plateau_flags(args) -> None:
    """--plateau-window-steps and --plateau-min-games of the trainer's Args, refused when the rule cannot run."""
    if args.plateau_window_steps <= 0:
        raise SystemExit(f"error: --plateau-window-steps {args.plateau_window_steps}: expected a positive number "
                         f"of agent steps")
    if args.plateau_min_games is not None and args.plateau_min_games < 2:
        raise SystemExit(f"error: --plateau-min-games {args.plateau_min_games}: expected at least 2 (a window's "
                         f"variance needs 2 games)")
