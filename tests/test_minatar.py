"""MinAtar (the second game backend): the five games through memento_env, the trainer, the evaluator and a
column-2 run; exact restores; JSON states; the same one-line errors as for Atari."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

import evaluate_memento_buffer as ev
from games import game_backends as gb
import memento_env as me
from pnn import PNN, count_parameters, load_checkpoint
from ppo_pnn_memento import Args, train

GAMES = ["Asterix", "Breakout", "Freeway", "Seaquest", "SpaceInvaders"]
CHANNELS = {"Asterix": 4, "Breakout": 4, "Freeway": 7, "Seaquest": 10, "SpaceInvaders": 6}


def random_states(env_id, steps=60, num_envs=4, seed=0, max_episode_frames=108_000):
    envs = gb.make_vector_env(env_id, num_envs, seed, clip_rewards=False, max_episode_frames=max_episode_frames)
    envs.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        envs.step(rng.integers(envs.single_action_space.n, size=num_envs))
    states = envs.clone_states(list(range(num_envs)))
    info = envs.env_info
    envs.close()
    return states, info


@pytest.mark.parametrize("game", GAMES)
def test_spaces_actions_and_scores_match_minatar(game):
    import gymnasium as gym
    import minatar.gym

    if "MinAtar/Breakout-v1" not in gym.registry:
        minatar.gym.register_envs()

    reference = gym.make(f"MinAtar/{game}-v1")  # the testbed's own gymnasium env: its minimal action set
    envs = gb.make_vector_env(f"MinAtar/{game}-v1", 3, seed=0, clip_rewards=False)
    try:
        obs, _ = envs.reset()
        assert obs.shape == (3, CHANNELS[game], 10, 10) and obs.dtype == np.uint8 and set(np.unique(obs)) <= {0, 1}
        assert envs.single_action_space.n == reference.action_space.n
        assert envs.env_info["preprocessing"]["sticky_action_prob"] == 0.1
        assert envs.env_info["preprocessing"]["difficulty_ramping"] is True
        rng, returns, finished = np.random.default_rng(0), np.zeros(3), []
        for _ in range(400):
            _, reward, term, trunc, info = envs.step(rng.integers(envs.single_action_space.n, size=3))
            returns += reward
            for i in np.flatnonzero(info.get("_episode", np.zeros(3, bool))):
                finished.append((info["episode"]["score"][i], returns[i], info["episode"]["l"][i]))
                returns[i] = 0
        for score, summed, length in finished:  # the game score is the sum of raw rewards
            assert score == summed and length >= 1
        assert gb.make_vector_env(f"MinAtar/{game}-v0", 1, 0).single_action_space.n == 6
    finally:
        envs.close()
        reference.close()


@pytest.mark.parametrize("game", GAMES)
def test_restored_states_replay_exactly_and_are_stored_without_pickle(game, tmp_path):
    env_id = f"MinAtar/{game}-v1"
    states, info = random_states(env_id, steps=80)
    gb.check_restore_fidelity(env_id, states, num_steps=300, max_states=4)
    assert all(json.loads(s["ale_state"]) for s in states)  # plain JSON, no pickle
    # a restored state continues as the original does: same observations, rewards, terminals (sticky RNG too)
    a = gb.make_vector_env(env_id, 4, seed=1)
    b = gb.make_vector_env(env_id, 4, seed=2)  # other seed: other RNG streams unless restored
    a.reset(), b.reset()
    for _ in range(7):
        b.step(np.zeros(4, np.int64))
    actions = np.random.default_rng(5).integers(a.single_action_space.n, size=(200, 4))
    np.testing.assert_array_equal(a.restore_states(list(range(4)), states), b.restore_states(list(range(4)), states))
    for act in actions:
        out_a, out_b = a.step(act), b.step(act)
        for x, y in zip(out_a[:4], out_b[:4]):
            np.testing.assert_array_equal(x, y)
    path = tmp_path / "buf.npz"
    me.MementoBuffer.from_states(states, [0.0] * 4, info, {"source": "test"}).save(path)
    with np.load(path, allow_pickle=False) as npz:  # loading never executes code
        assert npz["observations"].shape == (4, CHANNELS[game], 10, 10)
    buf = me.MementoBuffer.load(path, expect_env_info=info)
    envs = gb.make_vector_env(env_id, 3, seed=0, memento_buffer=path)
    obs, _ = envs.reset()
    for i in range(3):  # the first observation of a Memento episode is a stored state's
        assert any(np.array_equal(obs[i], o) for o in buf.observations)
    envs.close()


def test_corrupt_state_and_bad_buffers_give_one_line_errors(tmp_path):
    states, info = random_states("MinAtar/Breakout-v1", steps=10, num_envs=2)
    path = tmp_path / "breakout.npz"
    me.MementoBuffer.from_states(states, [0.0, 0.0], info, {"source": "test"}).save(path)
    for env_id in ("MinAtar/Asterix-v1", "BreakoutNoFrameskip-v4"):  # another MinAtar game; an Atari run
        with pytest.raises(me.BufferError) as e:
            gb.make_vector_env(env_id, 1, 0, memento_buffer=path)
        assert "field 'env_id'" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(me.EnvError) as e:
        gb.make_vector_env("MinAtar/Pacman-v1", 1, 0)
    assert "MinAtar/<Game>-v1" in str(e.value)
    envs = gb.make_vector_env("MinAtar/Asterix-v1", 1, 0)
    with pytest.raises(me.EnvError) as e:  # a Breakout state restored into Asterix
        envs.restore_states([0], [{**states[0], "observation": np.zeros((4, 10, 10), np.uint8)}])
    assert "does not belong to game" in str(e.value)


def test_frame_cap_counts_from_the_memento_start_state():
    states, info = random_states("MinAtar/Freeway-v1", steps=150, num_envs=2)  # Freeway: no game over for 2500
    buf = me.MementoBuffer.from_states(states, [0.0, 0.0], info, {"source": "test"})
    envs = gb.make_vector_env("MinAtar/Freeway-v1", 2, 0, memento_buffer=buf, max_episode_frames=100)
    envs.reset()
    lengths = []
    for _ in range(250):
        _, _, _, trunc, inf = envs.step(np.zeros(2, np.int64))
        lengths += [int(inf["episode"]["episode_frames"][i]) for i in np.flatnonzero(inf.get("_episode", []))
                    if trunc[i]]
    assert lengths and set(lengths) == {100}  # states at frame 150 > cap still get 100 frames each


def test_minatar_column_is_the_testbeds_network():
    model = PNN((4, 10, 10), 3, 2, seed=0)
    counts = count_parameters(model)
    # conv 4->16 3x3 (592) + fc 1024->128 (131,200) + heads 128->3 (387) and 128->1 (129)
    assert counts.total - counts.trainable == 592 + 131_200 + 387 + 129
    assert model.arch["input_scale"] == 1.0  # the 0/1 grid is not divided by 255


@pytest.mark.parametrize("game", GAMES)
def test_trainer_evaluator_and_column_2_run_on_every_game(game, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = dict(env_id=f"MinAtar/{game}-v1", num_envs=4, num_steps=32, num_minibatches=2, update_epochs=2,
                total_timesteps=256, wandb_mode="disabled", score_window_episodes=1)
    base = train(Args(**tiny, run_name="c1"))
    ckpt = Path(base["run_dir"]) / "latest.pt"
    assert load_checkpoint(ckpt)["env"]["env_id"] == f"MinAtar/{game}-v1"
    out = tmp_path / "buffer.npz"
    assert ev.main(["--checkpoint", str(ckpt), "--num-episodes", "3", "--num-envs", "2", "--max-episode-frames",
                    "300", "--output", str(out), "--device", "cpu"]) == 0
    buf = me.MementoBuffer.load(out)
    assert len(buf) == 3 and buf.metadata["provenance"]["frame_cap_counts"] == me.FRAME_CAP_COUNTS
    col2 = train(Args(**{**tiny, "env_id": None}, run_name="c2", init_checkpoint=str(ckpt), memento_buffer=str(out)))
    assert col2["mode"] == "memento_pnn" and col2["column"] == 2 and col2["frozen_columns_unchanged"]
    model = PNN.from_checkpoint(Path(col2["run_dir"]) / "latest.pt")
    assert model.num_columns == 2 and model.obs_shape == (CHANNELS[game], 10, 10)
    os.remove(out)


def test_a_stop_on_the_plateau_is_a_finished_run_not_an_interruption(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    summary = train(Args(env_id="MinAtar/Breakout-v1", num_envs=4, num_steps=32, num_minibatches=2, update_epochs=1,
                         total_timesteps=4096, wandb_mode="disabled", score_window_episodes=2,
                         plateau_window_steps=256, plateau_min_improvement=100.0, stop_on_plateau=True,
                         run_name="plateau"))
    assert summary["plateau_step"] is not None and summary["global_step"] < 4096  # stopped there
    assert summary["interrupted"] is False  # exit code 0, as a finished run
    assert "curves: " in capsys.readouterr().out  # the summary says where the curves are


def test_a_minatar_stage_starts_without_the_rendering_and_wandb_imports(tmp_path):
    """A MinAtar trainer with --wandb-mode disabled imports neither minatar's rendering stack (matplotlib, seaborn:
    2.3 CPU-s) nor wandb (1 CPU-s), and matplotlib still imports afterwards: the import cost of every stage process."""
    import subprocess
    import sys
    root = Path(__file__).resolve().parents[1]
    code = ("import logging, runpy, sys\n"
            f"sys.path.insert(0, {str(root)!r})\n"
            f"sys.argv = ['ppo_pnn_memento.py', '--env-id', 'MinAtar/Seaquest-v1', '--total-timesteps', '64', "
            "'--num-envs', '2', '--num-steps', '32', '--num-minibatches', '1', '--update-epochs', '1', "
            "'--wandb-mode', 'disabled']\n"
            "try:\n"
            f"    runpy.run_path({str(root / 'ppo_pnn_memento.py')!r}, run_name='__main__')\n"
            "except SystemExit as e:\n"
            "    assert not e.code, e.code\n"
            "print('loaded', sorted(m for m in ('wandb', 'matplotlib', 'seaborn', 'pandas') if m in sys.modules))\n"
            "import matplotlib.pyplot\n"
            "print('root logger level', logging.getLogger().level)\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "loaded []" in run.stdout and (tmp_path / "runs").is_dir()
    assert "root logger level 30" in run.stdout  # minatar's warning silenced without leaving the root logger at ERROR
