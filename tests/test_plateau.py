"""The plateau rules of plateau.py (issue 39 item 6): the patience rule against the reference window, on exact
windows and on synthetic learning curves of per-game scores, next to the adjacent rule it replaces by default;
old stored checks; the flags; the trainer's check_plateau under each rule."""

import bisect
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest

from training.plateau import (PlateauCheck, Window, check_plateau_flags, first_plateau, plateau_check, plateau_reached,
                              plateau_step, window_checks)

WINDOW = 250_000


def exact_windows(means: list[float], games: int = 10_000, sd: float = 1.0) -> list[Window]:
    """Windows ending at steps 1, 2, ... with the given means, many games and a small per-game sd: each check's
    bound is within a fraction of a percent of its improvement."""
    return [Window(i + 1, games, m, sd ** 2) for i, m in enumerate(means)]


def test_a_dip_is_not_a_plateau_until_the_run_is_back_at_its_best():
    # rising to 40, falling to 32 (the adjacent rule's plateau: two flat checks at the low level), back at 40
    checks = window_checks(exact_windows([10, 20, 30, 40, 32, 32.2, 32.4, 39.8, 40.0, 40.1]), 100, 0.05)
    assert [c.boundary_step for c in checks] == list(range(2, 11))
    by_end = {c.boundary_step: c for c in checks}
    assert [by_end[b].reference_step for b in (2, 3, 4, 5, 8, 9)] == [1, 2, 3, 4, 4, 4]  # the best so far
    dip = by_end[5]
    assert dip.passed is True and dip.improvement_over_reference == pytest.approx(-0.2)
    assert dip.dip is True and dip.passed_patience is False
    assert by_end[8].passed is False and by_end[8].reference_step == 4  # 39.8 < 40: not a new best
    assert by_end[9].dip is False and by_end[9].passed_patience is True
    assert first_plateau(checks, "adjacent") == 6  # in the dip: the false plateau
    assert first_plateau(checks, "patience") == 10  # two checks in a row back at the best
    assert first_plateau(checks, "patience", patience_windows=3) is None


def test_a_slow_rise_adds_up_against_the_reference():
    # +3% a window: every adjacent check passes (below 5%), but two windows beat the reference by 6%
    checks = window_checks(exact_windows([100 * 1.03 ** k for k in range(12)]), 100, 0.05)
    assert all(c.passed for c in checks) and first_plateau(checks, "adjacent") == 3
    assert first_plateau(checks, "patience") is None
    # a window that passed does not move the reference; one that beat it by 5% does
    assert [c.reference_step for c in checks[:4]] == [1, 1, 3, 3]


def test_patience_checks_count_only_with_enough_games_and_never_pass_where_the_adjacent_check_fails():
    windows = exact_windows([10, 10.1, 10.2, 10.2])
    windows[1] = Window(2, 50, 10.1, 1.0)  # too few games: neither check counts, and no reference is taken
    checks = window_checks(windows, 100, 0.05)
    assert checks[0].passed is None and checks[0].passed_patience is None
    assert checks[1].passed is None and checks[1].reference_step == 1 and checks[2].passed_patience is True
    assert window_checks(exact_windows([10, 11, 11]), 100, 0.05)[0].passed_patience is False  # +10%


def synthetic_games(seed: int, mean_score, steps_per_game: int, budget: int, sd: float) -> tuple[list, list]:
    """Games ending every ~steps_per_game agent steps (uniform +-50%) over `budget` steps, each scoring
    mean_score(step) + N(0, sd)."""
    rng = np.random.default_rng(seed)
    steps = np.cumsum(rng.integers(steps_per_game // 2, steps_per_game * 3 // 2 + 1, size=2 * budget // steps_per_game))
    steps = steps[steps <= budget]
    return steps.tolist(), (mean_score(steps) + rng.normal(0.0, sd, len(steps))).tolist()


def both_rules(games, budget: int) -> tuple[int | None, int | None]:
    return tuple(plateau_step(*games, budget, WINDOW, min_games=100, min_improvement=0.05, rule=rule)
                 for rule in ("adjacent", "patience"))


def seaquest_base_3_like(steps):
    # Seaquest base 3's shape: rising to 70, a dip to 56 for 4 windows (1.5-2.5M), back at 70 from 2.5M on
    return np.where(steps <= 1_250_000, 20 + 50 * steps / 1_250_000,
                    np.where(steps <= 1_500_000, 70.0, np.where(steps <= 2_500_000, 56.0, 70.0)))


def test_a_dip_and_recovery_fires_the_adjacent_rule_in_the_dip_and_the_patience_rule_only_after_it():
    # 1,000 games a window, per-game sd 20: the 95% margin is some 1.5 points of the 3.5 (5%) a check allows
    found = [both_rules(synthetic_games(seed, seaquest_base_3_like, 250, 4_000_000, 20.0), 4_000_000)
             for seed in range(20)]
    assert all(adjacent is not None and 1_750_000 <= adjacent <= 2_500_000 for adjacent, _ in found), found
    # back at 70 from 2.5M: the first check of the recovered level passes at 3.0M, the second at 3.25M
    assert all(patience is not None and 3_000_000 <= patience <= 3_500_000 for _, patience in found), found
    cut = [both_rules(synthetic_games(seed, seaquest_base_3_like, 250, 2_500_000, 20.0), 2_500_000)
           for seed in range(20)]
    assert all(patience is None for _, patience in cut), cut  # a run that ends in the dip has not plateaued


@pytest.mark.parametrize("rule", ["adjacent", "patience"])
def test_a_steady_rise_fires_neither_rule(rule):
    # 40 -> 80 over 3M steps, per-game sd 30, ~1,700 games a window (+3 to +6% a window)
    found = [plateau_step(*synthetic_games(seed, lambda s: 40 + 40 * s / 3_000_000, 150, 3_000_000, 30.0),
                          3_000_000, WINDOW, 100, 0.05, rule=rule) for seed in range(20)]
    assert sum(step is not None for step in found) <= 1, found


def test_a_slow_noisy_rise_stops_the_adjacent_rule_and_not_the_patience_rule():
    # +3% a window (60 -> 85 over 3M steps), ~5,000 games a window, sd 30: each adjacent bound is near 4% (< 5%),
    # two windows against the reference near 7%
    found = [both_rules(synthetic_games(seed, lambda s: 60 * 1.03 ** (s / WINDOW), 50, 3_000_000, 30.0), 3_000_000)
             for seed in range(20)]
    assert sum(a is not None for a, _ in found) >= 18 and sum(p is not None for _, p in found) <= 1, found


@pytest.mark.parametrize("steps_per_game", [50, 150])  # ~5,000 and ~1,700 games a window
def test_noise_at_a_plateau_fires_the_patience_rule_within_a_bounded_number_of_windows(steps_per_game):
    found = [both_rules(synthetic_games(seed, lambda s: 80 + 0 * s, steps_per_game, 3_000_000, 30.0), 3_000_000)
             for seed in range(40)]
    # the earliest plateau is at 3 windows (checks at 2 and 3); every seed within 4 windows more
    assert all(p is not None and 3 * WINDOW <= p <= 7 * WINDOW for _, p in found), found
    assert all(a is not None and a <= p for a, p in found)  # patience never fires before the adjacent rule


def test_checks_stored_before_the_patience_rule_load_and_count_only_under_the_adjacent_rule():
    old = {"boundary_step": 500, "games_previous": 10, "games_recent": 10, "mean_previous": 1.0,
           "mean_recent": 1.0, "improvement": 0.0, "upper_bound": 0.01, "passed": True}
    assert PlateauCheck(**old).passed_patience is None
    assert plateau_reached([old, old], "adjacent") and not plateau_reached([old, old], "patience")
    new = {**old, "passed_patience": True}
    assert plateau_reached([new, new]) and not plateau_reached([new, new], "patience", patience_windows=3)


def test_plateau_check_is_the_last_of_the_runs_window_checks():
    steps, scores = synthetic_games(0, seaquest_base_3_like, 250, 2_000_000, 20.0)
    check = plateau_check(steps, scores, 2_000_000, WINDOW, 100, 0.05)
    assert check.reference_step == 1_500_000 and check.dip is True and check.passed_patience is False
    with pytest.raises(ValueError, match="no previous window"):
        plateau_check(steps, scores, WINDOW, WINDOW, 100, 0.05)


def test_bad_plateau_flags_are_refused_in_one_line():
    ok = dict(plateau_window_steps=100, plateau_min_games=None, plateau_rule="patience", plateau_patience_windows=2)
    check_plateau_flags(SimpleNamespace(**ok))
    with pytest.raises(SystemExit, match=r"^error: --plateau-rule best: expected one of adjacent, patience$"):
        check_plateau_flags(SimpleNamespace(**{**ok, "plateau_rule": "best"}))
    with pytest.raises(SystemExit, match=r"^error: --plateau-patience-windows 0: expected at least 1"):
        check_plateau_flags(SimpleNamespace(**{**ok, "plateau_patience_windows": 0}))


@pytest.mark.parametrize("rule, expected", [("adjacent", 2_000_000), ("patience", None)])
def test_the_trainers_check_plateau_applies_plateau_rule(rule, expected, capsys):
    from ppo_pnn_memento import Args, check_plateau
    from training.run_bookkeeping import resume_args

    args = Args(plateau_window_steps=WINDOW, plateau_rule=rule, num_envs=50, num_steps=100)  # 5,000 steps an update
    steps, scores = synthetic_games(0, seaquest_base_3_like, 250, 2_500_000, 20.0)
    state = {"global_step": 0, "game_steps": [], "game_scores": [], "plateau_checks": [], "plateau_step": None,
             "best_score": 70.0, "best_update": 1}
    run = SimpleNamespace(args=args, state=state, log=print)
    for global_step in range(args.batch_size, 2_500_001, args.batch_size):  # the games each update has seen
        finished = bisect.bisect_right(steps, global_step)
        state.update(global_step=global_step, game_steps=steps[:finished], game_scores=scores[:finished])
        metrics = {}
        check_plateau(run, metrics)
    assert state["plateau_step"] == expected
    assert [c["boundary_step"] for c in state["plateau_checks"]] == list(range(500_000, 2_500_001, WINDOW))
    assert "plateau/passed_patience" in metrics and "plateau/mean_reference" in metrics
    assert ("the adjacent rule); best smoothed" in capsys.readouterr().out) == (rule == "adjacent")
    # a resume may switch the rule
    assert resume_args(Args(resume="r.pt", plateau_rule="adjacent", plateau_patience_windows=3),
                       {**asdict(args), "plateau_rule": "patience"}).plateau_rule == "adjacent"
