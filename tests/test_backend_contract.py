"""The backend contract of memento_env: both clonable backends satisfy ClonableVectorEnv and start their Memento
episodes through the one memento_reset, drawing the buffer row from the env's own start-state stream."""

import numpy as np
import pytest

from games import game_backends as gb
import memento_env as me

GAMES = {"atari": ("BreakoutNoFrameskip-v4", 3), "minatar": ("MinAtar/Breakout-v1", 2)}  # id, streams per env


def _buffer(env_id):
    envs = gb.make_vector_env(env_id, 2, 0, num_workers=0)
    envs.reset(seed=0)
    rng, states = np.random.default_rng(0), []
    for t in range(30):
        envs.step(rng.integers(envs.single_action_space.n, size=2))
        if t % 5 == 4:
            states += envs.clone_states([0, 1])
    envs.close()
    return me.MementoBuffer.from_states(states, np.zeros(len(states)), envs.env_info, {"test": True})


@pytest.fixture(scope="module", params=sorted(GAMES))
def backend(request):
    env_id, streams = GAMES[request.param]
    return env_id, streams, _buffer(env_id)


def test_memento_reset_draws_once_restores_then_gives_a_fresh_future_and_sets_the_counters():
    rows = me.StartRows(lives=np.array([3, 2, 1]), game_scores=np.array([0.0, 7.0, 12.5]),
                        agent_steps=np.array([0, 40, 90]), frames=np.array([0, 160, 360]))
    calls, ep = [], me.Episode(episode_return=5.0, start_game_score=1.0, agent_step=9, frame=99, start_frame=3)
    row = me.memento_reset(ep, rows, np.random.default_rng(7), lambda k: calls.append(("restore", k)),
                           fresh_future=lambda: calls.append(("future",)))
    assert row == int(np.random.default_rng(7).integers(3))  # one uniform draw from the env's stream
    assert calls == [("restore", row), ("future",)]  # the fresh future after the restore (it replaces the RNG)
    assert ep == me.Episode(episode_return=0.0, start_game_score=float(rows.game_scores[row]),
                            agent_step=int(rows.agent_steps[row]), frame=int(rows.frames[row]),
                            start_frame=int(rows.frames[row]))
    assert not ep.frame_budget_spent(10) and (ep.frame - ep.start_frame) == 0  # the budget starts at the state


def test_both_backends_satisfy_the_contract_and_the_vector_obs_env_does_not(backend):
    env_id, _, buf = backend
    envs = gb.make_vector_env(env_id, 1, 0, memento_buffer=buf, num_workers=0)
    try:
        assert isinstance(envs, me.ClonableVectorEnv)
        assert envs.memento_buffer is buf and envs.env_info["frame_cap_counts"] == me.FRAME_CAP_COUNTS
        assert tuple(envs.single_observation_space.shape) == gb.observation_shape(env_id)
    finally:
        envs.close()
    cartpole = gb.make_vector_env("CartPole-v1", 1, 0)
    assert not isinstance(cartpole, me.ClonableVectorEnv)  # no clone/restore, so no Memento buffer
    cartpole.close()


def test_a_memento_reset_starts_at_the_row_the_envs_own_stream_draws(backend):
    env_id, streams, buf = backend
    envs = gb.make_vector_env(env_id, 1, 0, memento_buffer=buf, num_workers=0)
    try:
        for seed in (3, 4, 5):
            envs.reset(seed=seed)
            s = envs.clone_states([0])[0]
            # env 0's start-state stream is the last child of SeedSequence([seed, 0]): no draw added or moved
            stream = np.random.SeedSequence([seed, 0]).spawn(streams)[-1]
            k = int(np.random.Generator(np.random.PCG64(stream)).integers(len(buf)))
            np.testing.assert_array_equal(s["observation"], buf.observations[k])
            assert (s["lives"], s["start_game_score"], s["episode_return"], s["agent_step"], s["frame"],
                    s["start_frame"]) == (buf.lives[k], buf.game_scores[k], 0.0, buf.agent_steps[k], buf.frames[k],
                                          buf.frames[k])
    finally:
        envs.close()
