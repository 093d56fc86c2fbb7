"""training/plateau.py — the plateau rule of Sec. 3.3.1 ("train until the score plateaus"), as the trainer applies it
after every update (--stop-on-plateau) and as the tests and reports replay it over a finished run's games.

At each multiple of --plateau-window-steps agent steps the per-game scores of the window just ended (recent) are
compared with two earlier windows, each comparison a one-sided 95% upper bound (Welch's t) of the relative
improvement:
  - adjacent (the rule before issue 39, --plateau-rule adjacent): against the window before it; the check passes
    when the bound is below --plateau-min-improvement (5%), and two passing checks in a row are a plateau.
  - patience (the default): the adjacent check must pass, and also against the reference window, the best so far
    (the first window with enough games, replaced by any later window whose patience check did not pass and whose
    mean is higher): the bound must be below the bar (nothing beat the reference by 5%) and the recent mean may not
    lie more than 5% below the reference's (a dip: still recovering). --plateau-patience-windows such checks in a
    row are a plateau. A run still rising by less than 5% a window is caught when its rise adds up against the
    reference; a run that fell from its best does not count as plateaued until it is back within 5% of it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

PLATEAU_CONFIDENCE = 0.95  # one-sided: a check passes only when the improvement is significantly below the bar
PLATEAU_SCORE_FLOOR = 1.0  # game points: the relative improvement of a mean score near 0 is taken against 1 point
PLATEAU_RULES = ("adjacent", "patience")


@dataclass
class Window:
    """The games that ended in one window (end_step - window_steps, end_step] of agent steps, as the rule sees them:
    their number, mean and variance (ddof 1; None under 2 games)."""
    end_step: int
    games: int
    mean: float | None
    variance: float | None


@dataclass
class PlateauCheck:
    """One check at boundary b: the recent window (b - W, b] against the previous one (b - 2W, b - W] (the adjacent
    rule) and against the reference window (the patience rule). The fields after `passed` came with the patience
    rule; a check stored before it loads with them None."""
    boundary_step: int
    games_previous: int
    games_recent: int
    mean_previous: float | None
    mean_recent: float | None
    improvement: float | None  # (mean_recent - mean_previous) / max(|mean_previous|, PLATEAU_SCORE_FLOOR)
    upper_bound: float | None  # its one-sided 95% upper confidence bound (Welch's t)
    passed: bool | None  # upper_bound < min_improvement; None: too few games, the check does not count
    reference_step: int | None = None  # end step of the reference window (the best so far, see the docstring)
    games_reference: int | None = None
    mean_reference: float | None = None
    improvement_over_reference: float | None = None  # (mean_recent - mean_reference) / max(|mean_reference|, 1)
    upper_bound_over_reference: float | None = None  # its one-sided 95% upper bound (Welch's t)
    dip: bool | None = None  # improvement_over_reference < -min_improvement: below the best, still recovering
    passed_patience: bool | None = None  # passed, upper_bound_over_reference < min_improvement and no dip


def welch_upper_bound(previous: np.ndarray, recent: np.ndarray, confidence: float) -> float:
    """One-sided upper confidence bound of mean(recent) - mean(previous) by Welch's t (unequal variances,
    Welch-Satterthwaite degrees of freedom)."""
    return welch_upper_bound_of(window_of_scores(0, previous), window_of_scores(0, recent), confidence)


def welch_upper_bound_of(previous: Window, recent: Window, confidence: float) -> float:
    """welch_upper_bound from the two windows' game counts, means and variances."""
    from scipy import stats

    difference = recent.mean - previous.mean
    var_previous, var_recent = previous.variance / previous.games, recent.variance / recent.games
    se_squared = var_previous + var_recent
    if se_squared == 0:  # every game of both windows scored the same: the difference is exact
        return difference
    dof = se_squared ** 2 / (var_previous ** 2 / (previous.games - 1) + var_recent ** 2 / (recent.games - 1))
    return difference + float(stats.t.ppf(confidence, dof)) * math.sqrt(se_squared)


def window_of_scores(end_step: int, scores: np.ndarray) -> Window:
    return Window(end_step, len(scores), float(scores.mean()) if len(scores) else None,
                  float(scores.var(ddof=1)) if len(scores) >= 2 else None)


def game_windows(game_steps: list[int], game_scores: list[float], boundary_step: int,
                 window_steps: int) -> list[Window]:
    """The windows (b - (j + 1) W, b - j W] that end at boundary b and before it and start at step 0 or later,
    oldest first, from the per-game scores and the agent step at which each game ended (in step order)."""
    steps = np.asarray(game_steps, dtype=np.int64)
    scores = np.asarray(game_scores, dtype=np.float64)
    ends = list(range(boundary_step - (boundary_step // window_steps - 1) * window_steps, boundary_step + 1,
                      window_steps))
    cuts = np.searchsorted(steps, [ends[0] - window_steps] + ends, side="right")
    return [window_of_scores(end, scores[a:b]) for end, a, b in zip(ends, cuts[:-1], cuts[1:])]


def relative_improvement(previous: Window, recent: Window) -> tuple[float, float]:
    """(improvement, its one-sided 95% upper bound) of recent over previous, relative to max(|previous mean|, 1)."""
    scale = max(abs(previous.mean), PLATEAU_SCORE_FLOOR)
    return ((recent.mean - previous.mean) / scale,
            welch_upper_bound_of(previous, recent, PLATEAU_CONFIDENCE) / scale)


def window_checks(windows: list[Window], min_games: int, min_improvement: float) -> list[PlateauCheck]:
    """The checks at the end of each window from the second on (oldest first), with the reference window carried
    along: the first window with enough games, replaced by any later window whose patience check did not pass and
    whose mean is higher (a window that passed does not move it, so a slow rise adds up against it)."""
    def counts(w: Window) -> bool:
        return w.games >= max(min_games, 2)  # a variance needs 2 games

    reference = windows[0] if windows and counts(windows[0]) else None
    checks = []
    for previous, recent in zip(windows, windows[1:]):
        check = PlateauCheck(recent.end_step, previous.games, recent.games, previous.mean, recent.mean,
                             None, None, None)
        if counts(previous) and counts(recent):
            check.improvement, check.upper_bound = relative_improvement(previous, recent)
            check.passed = bool(check.upper_bound < min_improvement)
        if reference is not None:
            check.reference_step, check.games_reference, check.mean_reference = (reference.end_step, reference.games,
                                                                                 reference.mean)
            if check.passed is not None:
                check.improvement_over_reference, check.upper_bound_over_reference = relative_improvement(reference,
                                                                                                          recent)
                check.dip = bool(check.improvement_over_reference < -min_improvement)
                check.passed_patience = bool(check.passed and check.upper_bound_over_reference < min_improvement
                                             and not check.dip)
        checks.append(check)
        if counts(recent) and check.passed_patience is not True and (reference is None
                                                                     or recent.mean > reference.mean):
            reference = recent  # a new best that did not pass: the reference from here on
    return checks


def plateau_check(game_steps: list[int], game_scores: list[float], boundary_step: int, window_steps: int,
                  min_games: int, min_improvement: float) -> PlateauCheck:
    """The plateau rule's check at one window boundary, from the per-game scores and the agent step at which each
    game ended (in step order). The adjacent check passes when even the optimistic end of the improvement's 95%
    confidence interval is below `min_improvement`: the mean game score has stopped rising by that much per window.
    The bound is Welch's on the difference of the means, divided by max(|mean_previous|, 1 point) as if that were
    exact. It errs towards "still improving": with per-game sd s and n games per window a check passes only when
    about 1.645 s sqrt(2 / n) is below min_improvement x the mean (mean 80, sd 30, 5%: some 2,000 games a window
    pass reliably, 200 hardly ever), so a run with few games is not stopped. The patience fields compare the
    recent window with the reference window the earlier windows (from step 0) leave (window_checks)."""
    if boundary_step < 2 * window_steps:
        raise ValueError(f"plateau_check: boundary {boundary_step} has no previous window of {window_steps} steps")
    return window_checks(game_windows(game_steps, game_scores, boundary_step, window_steps), min_games,
                         min_improvement)[-1]


def check_passed(check: dict, rule: str) -> bool:
    """Whether a stored check (a PlateauCheck dict) passed under `rule`; one stored before the patience rule has no
    passed_patience and does not count under it."""
    return check.get("passed" if rule == "adjacent" else "passed_patience") is True


def plateau_reached(checks: list[dict], rule: str = "patience", patience_windows: int = 2) -> bool:
    """A plateau: the last checks (at adjacent boundaries) passed, two of them under the adjacent rule,
    patience_windows under the patience rule; a check that did not count breaks the run."""
    needed = 2 if rule == "adjacent" else patience_windows
    return len(checks) >= needed and all(check_passed(c, rule) for c in checks[-needed:])


def check_boundaries(previous_step: int, global_step: int, window_steps: int) -> list[int]:
    """The window boundaries (multiples of window_steps) in (previous_step, global_step] at which a check can run:
    from 2 windows on, the first with a previous window."""
    first = max(previous_step // window_steps + 1, 2) * window_steps
    return list(range(first, global_step + 1, window_steps))


def first_plateau(checks: list[PlateauCheck], rule: str = "patience", patience_windows: int = 2) -> int | None:
    """The boundary of the first check at which the rule declares a plateau (None: none does)."""
    stored = []
    for check in checks:
        stored.append(asdict(check))
        if plateau_reached(stored, rule, patience_windows):
            return check.boundary_step
    return None


def plateau_step(game_steps: list[int], game_scores: list[float], last_step: int, window_steps: int,
                 min_games: int, min_improvement: float, rule: str = "patience",
                 patience_windows: int = 2) -> int | None:
    """The first boundary at which `rule` declares a plateau over a whole run's games (None: it does not within
    last_step), the trainer's rule replayed offline, as on synthetic curves in the tests."""
    if last_step < 2 * window_steps:
        return None
    windows = game_windows(game_steps, game_scores, last_step // window_steps * window_steps, window_steps)
    return first_plateau(window_checks(windows, min_games, min_improvement), rule, patience_windows)


def check_plateau_flags(args) -> None:
    """The plateau flags of the trainer's Args, refused when the rule cannot run."""
    if args.plateau_window_steps <= 0:
        raise SystemExit(f"error: --plateau-window-steps {args.plateau_window_steps}: expected a positive number "
                         f"of agent steps")
    if args.plateau_min_games is not None and args.plateau_min_games < 2:
        raise SystemExit(f"error: --plateau-min-games {args.plateau_min_games}: expected at least 2 (a window's "
                         f"variance needs 2 games)")
    if args.plateau_rule not in PLATEAU_RULES:
        raise SystemExit(f"error: --plateau-rule {args.plateau_rule}: expected one of {', '.join(PLATEAU_RULES)}")
    if args.plateau_patience_windows < 1:
        raise SystemExit(f"error: --plateau-patience-windows {args.plateau_patience_windows}: expected at least 1 "
                         f"passing check in a row")
