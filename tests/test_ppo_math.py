"""The PPO trainer's pure pieces: GAE, the adaptive KL coefficient (RLlib's rule and eq. 2.32) and plateau
detection."""

import pytest
import torch

from ppo_pnn_memento import (KL_ADAPTATION, Args, adapt_kl_coeff, adapt_kl_coeff_rllib, compute_gae,
                             plateau_reached, take_rows)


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


def test_plateau_needs_a_full_window_without_relative_improvement():
    rising = [(step, float(step)) for step in range(0, 2001, 100)]
    assert not plateau_reached(rising, window_steps=1000, min_improvement=0.01)
    flat = [(step, 100.0 + (0.5 if step > 1000 else 0.0)) for step in range(0, 2001, 100)]
    assert plateau_reached(flat, window_steps=1000, min_improvement=0.01)  # +0.5% < 1%
    assert not plateau_reached(flat[:5], window_steps=1000, min_improvement=0.01)  # history shorter than window
    improving = [(step, 100.0 + (2.0 if step > 1500 else 0.0)) for step in range(0, 2001, 100)]
    assert not plateau_reached(improving, window_steps=1000, min_improvement=0.01)  # +2% > 1%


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
