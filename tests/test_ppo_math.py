"""The PPO trainer's pure pieces: GAE, the adaptive KL coefficient (RLlib's rule and eq. 2.32, its floor), the
plateau rule on synthetic curves, the ranks' seeds, the budget line and the modes the command lines choose."""

import numpy as np
import pytest
import torch
from scipy import stats

from ppo_pnn_memento import (KL_ADAPTATION, KL_COEFF_FLOOR, Args, adapt_kl_coeff, adapt_kl_coeff_rllib, compute_gae,
                             parse_args, take_rows)
from training.plateau import check_boundaries, plateau_check, plateau_reached, plateau_step
from training.ranks import rank_seeds
from training.run_bookkeeping import budget_line, stage_mode


def test_gae_matches_a_hand_computed_fragment():
    # env 0: a terminal inside the fragment (step 1), then a fragment end that bootstraps from next_value
    # env 1: the fragment ends on a terminal, so next_value (5.0) must not be used
    rewards = torch.tensor([[1.0, 0.0], [0.0, 0.0], [2.0, 1.0]])
    values = torch.tensor([[0.5, 1.0], [0.4, 1.0], [0.3, 1.0]])
    dones = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    next_value = torch.tensor([0.9, 5.0])
    advantages, returns = compute_gae(rewards, values, dones, next_value, gamma=0.9, gae_lambda=0.8)
    # env 0: t2: 2 + .9*.9 - .3 = 2.51; t1: 0 - .4 (terminal) = -.4; t0: 1 + .9*.4 - .5 + .72*(-.4) = .572
    # env 1: t2: 1 - 1 = 0 (terminal); t1: .9 - 1 = -.1; t0: -.1 + .72*(-.1) = -.172
    expected = torch.tensor([[0.572, -0.172], [-0.4, -0.1], [2.51, 0.0]])
    torch.testing.assert_close(advantages, expected)
    torch.testing.assert_close(returns, expected + values)


@pytest.mark.parametrize("kl,expected", [(0.001, 0.25), (0.0066, 0.25), (0.0067, 0.5), (0.01, 0.5),
                                         (0.015, 0.5), (0.0151, 1.0), (0.2, 1.0)])
def test_kl_coefficient_adapts_as_eq_2_32(kl, expected):
    assert adapt_kl_coeff(0.5, kl, kl_target=0.01) == pytest.approx(expected)
    assert KL_ADAPTATION["eq2.32"] is adapt_kl_coeff


# RLlib's update_kl: x1.5 strictly above 2 * target, x0.5 strictly below target / 2; 0.02 and 0.005 are exact
# boundaries (2 * 0.01 and 0.5 * 0.01 are the same floats)
@pytest.mark.parametrize("kl,expected", [(0.001, 0.25), (0.0049, 0.25), (0.005, 0.5), (0.0066, 0.5), (0.01, 0.5),
                                         (0.0151, 0.5), (0.02, 0.5), (0.0201, 0.75), (0.2, 0.75)])
def test_kl_coefficient_adapts_as_rllib_update_kl(kl, expected):
    assert adapt_kl_coeff_rllib(0.5, kl, kl_target=0.01) == pytest.approx(expected)


def test_defaults_are_the_thesis_runs_kl_rule_and_epochs():
    # the thesis's numbers came from RLlib's rule and its own config's num_sgd_iter 15
    assert KL_ADAPTATION[Args().kl_adaptation] is adapt_kl_coeff_rllib and Args().update_epochs == 15


@pytest.mark.parametrize("rule", [adapt_kl_coeff, adapt_kl_coeff_rllib])
def test_kl_coefficient_never_underflows_to_zero_and_recovers(rule):
    beta = 0.5
    for _ in range(2000):  # 2000 halvings: 0.5 * 2**-2000 is 0.0 in float64, from which x1.5 or x2 never rise
        beta = rule(beta, kl=0.0, kl_target=0.01)
    assert beta == KL_COEFF_FLOOR > 0
    assert rule(beta, kl=1.0, kl_target=0.01) > beta  # a large KL raises it again
    assert rule(0.0, kl=0.0, kl_target=0.01) == 0.0  # --kl-coeff 0 (no penalty) stays off


# ----- the plateau rule (issue 20.7) on synthetic learning curves: per-game scores with the step each game ended
WINDOW = 500_000
BUDGET = 3_000_000


def synthetic_games(seed: int, mean_score, steps_per_game: int, sd: float = 30.0) -> tuple[list, list]:
    """Games ending every ~steps_per_game agent steps (uniform +-50%) over BUDGET steps, each scoring
    mean_score(step) + N(0, sd)."""
    rng = np.random.default_rng(seed)
    steps = np.cumsum(rng.integers(steps_per_game // 2, steps_per_game * 3 // 2 + 1,
                                   size=2 * BUDGET // steps_per_game))
    steps = steps[steps <= BUDGET]
    return steps.tolist(), (mean_score(steps) + rng.normal(0.0, sd, len(steps))).tolist()


@pytest.mark.parametrize("steps_per_game", [150, 2500])  # ~3,300 and 200 games per 500k-step window
def test_plateau_rule_does_not_stop_a_noisy_linear_rise(steps_per_game):
    # 40 -> 80 over 3M steps, per-game sd 30: the old max-of-a-moving-average rule declared a plateau in 16 of 40
    found = [plateau_step(*synthetic_games(seed, lambda s: 40 + 40 * s / BUDGET, steps_per_game), BUDGET, WINDOW,
                          min_games=100, min_improvement=0.05) for seed in range(40)]
    assert sum(step is not None for step in found) <= 2, found


def test_plateau_rule_detects_a_noisy_flat_curve_within_two_windows_of_the_first_check():
    # the first check can run at 2 windows (1M steps, the first with a previous window); two passes in a row
    # end at 1.5M at the earliest; every seed must be detected by 2M. Level 80, sd 30, ~3,300 games a window:
    # the 95% bound's margin is 1.645 x 0.73 points of the 4 points (5%) a check allows
    found = [plateau_step(*synthetic_games(seed, lambda s: 80 + 0 * s, 150), BUDGET, WINDOW, min_games=100,
                          min_improvement=0.05) for seed in range(40)]
    assert all(step is not None and 2 * WINDOW < step <= 4 * WINDOW for step in found), found


def test_plateau_check_compares_two_adjacent_windows_by_welchs_upper_bound():
    # games at steps 1..30: previous window (10, 20], recent (20, 30]; the games up to step 10 are not used
    steps = list(range(1, 31))
    scores = [1000.0] * 10 + [10.0, 12.0, 9.0, 11.0, 13.0, 8.0, 10.0, 12.0, 11.0, 9.0] + \
             [10.5, 12.5, 9.5, 11.0, 13.5, 8.5, 10.0, 12.0, 11.5, 9.5]
    check = plateau_check(steps, scores, boundary_step=30, window_steps=10, min_games=10, min_improvement=0.05)
    previous, recent = np.array(scores[10:20]), np.array(scores[20:30])
    assert (check.games_previous, check.games_recent) == (10, 10) and check.mean_previous == pytest.approx(10.5)
    assert check.improvement == pytest.approx((recent.mean() - previous.mean()) / previous.mean())
    # the one-sided 95% upper bound as scipy's Welch test computes it, relative to the previous mean
    welch = stats.ttest_ind(recent, previous, equal_var=False, alternative="less").confidence_interval(0.95)
    assert check.upper_bound == pytest.approx(welch.high / previous.mean())
    assert check.upper_bound > 0.05 and check.passed is False  # +1.4% observed, but up to +14% is plausible
    assert plateau_check(steps, scores, 30, 10, 10, min_improvement=0.2).passed is True
    # too few games in a window: the check does not count (passed None), and it breaks a run of passes
    assert plateau_check(steps, scores, 30, 10, min_games=11, min_improvement=0.2).passed is None
    passed, not_counted = {"passed": True}, {"passed": None}
    assert plateau_reached([passed, passed], "adjacent") and not plateau_reached([passed, not_counted, passed],
                                                                                 "adjacent")
    assert not plateau_reached([passed], "adjacent")
    # a mean score near 0 is compared with 1 point: +0.01 points is +1%, not +100%
    near_zero = plateau_check([1, 2, 3, 4], [0.01, 0.01, 0.02, 0.02], 4, 2, 2, 0.05)
    assert near_zero.improvement == pytest.approx(0.01) and near_zero.passed is True


def test_plateau_checks_run_at_each_boundary_from_the_second_window():
    assert check_boundaries(0, 999, 500) == [] and check_boundaries(0, 1000, 500) == [1000]
    assert check_boundaries(900, 1100, 500) == [1000] and check_boundaries(1000, 1400, 500) == []
    assert check_boundaries(1400, 2600, 500) == [1500, 2000, 2500]  # an update longer than a window: each one


def test_torchrun_ranks_seed_from_a_seed_sequence_and_one_process_from_the_seed():
    assert rank_seeds(7, 0, distributed=False) == (7, 7, 7)  # one process: --seed, as every committed result
    seeds = {(seed, rank): rank_seeds(seed, rank, distributed=True) for seed in (1, 2, 3) for rank in (0, 1, 2)}
    assert len({s for triple in seeds.values() for s in triple}) == 3 * len(seeds)  # no stream shared
    assert seeds[(1, 1)] != seeds[(2, 0)]  # seed + rank gave these two the same stream
    assert seeds[(1, 1)] == rank_seeds(1, 1, distributed=True)  # and it is reproducible


def test_the_budget_line_says_how_many_agent_steps_run():
    assert budget_line(50_000, 4096).startswith("49,152 of 50,000 agent steps: the budget rounds down to whole "
                                               "updates of 4,096")
    assert budget_line(49_152, 4096) is None


@pytest.mark.parametrize("flags,mode", [
    ([], "base"),
    (["--init-checkpoint", "C"], "continued_base"),  # base final
    (["--init-checkpoint", "C", "--memento-buffer", "B", "--no-add-column"], "memento"),
    (["--init-checkpoint", "C", "--memento-buffer", "B"], "memento_pnn"),
    (["--init-checkpoint", "C", "--add-column"], "pnn_normal"),  # a new column on the normal game
    (["--init-checkpoint", "C", "--no-add-column"], "continued_base"),
])
def test_the_pipelines_command_lines_choose_their_modes(flags, mode):
    args = parse_args(flags)
    assert stage_mode(args.init_checkpoint, args.memento_buffer, args.add_column) == mode


@pytest.mark.parametrize("shape,channels_last", [((40, 4, 84, 84), True), ((40, 16, 21, 21), True),
                                                  ((40, 4, 84, 84), False), ((40, 256), False), ((40,), False)])
def test_take_rows_is_indexing_and_keeps_the_layout(shape, channels_last):
    batch = torch.randn(shape)
    if channels_last:
        batch = batch.contiguous(memory_format=torch.channels_last)
    rows = torch.randperm(40)[:13]
    taken = take_rows(batch, rows)
    assert torch.equal(taken, batch[rows])
    if channels_last:  # the minibatch stays in the layout the convs are fast in
        assert taken.is_contiguous(memory_format=torch.channels_last)
