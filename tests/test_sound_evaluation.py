"""Sound evaluation (issue 20): every evaluated game is its own game, a Memento restore gets a fresh future, test
games are kept apart from buffer and probe games, and the whole-game controls (stacked "Memento (score)", the
pnn_normal column) play as they should. Real MinAtar games and real files throughout."""

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate_memento_buffer as ev
from evaluation import column_selector as cs
from games import game_backends as gb
import memento_env as me
from pnn import PNN, CheckpointError, load_checkpoint, save_checkpoint, stack_checkpoints, stack_columns

SEAQUEST = "MinAtar/Seaquest-v1"  # enemy spawns and sticky actions: its games differ only through the RNG


def sharp_checkpoint(path: Path, env_id: str = SEAQUEST, seed: int = 0, lineage: dict | None = None) -> Path:
    """An untrained column whose policy head is scaled up, so that its greedy action follows the observation."""
    info, _ = gb.env_info_for(env_id)
    torch.manual_seed(seed)
    model = PNN(tuple(info["preprocessing"]["obs_shape"]), info["num_actions"], 1, seed=seed)
    with torch.no_grad():
        model.columns[0].policy_head.W.weight.mul_(1000)
    save_checkpoint(path, model, env=info, column=1, lineage=lineage or {"mode": "base"})
    return path


def play(ckpt: Path, tmp: Path, seed: int, episodes: int, num_envs: int, **kw) -> list:
    args = ev.Args(checkpoint=str(ckpt), output=str(tmp / "unused.npz"), num_episodes=episodes, num_envs=num_envs,
                   env_groups=1, seed=seed, epsilon=0.0, **kw)
    results, _ = ev.evaluate(ev.prepare(args), progress=False)
    return results


def signature(r) -> tuple:
    return (r.agent_steps, r.score, r.max_agent_step, hashlib.md5(r.memento_state["observation"].tobytes()).hexdigest())


def test_games_of_one_run_are_as_varied_as_games_of_separate_runs(tmp_path):
    # the old evaluator's episode e replayed env 0's stream after e+1 resets: 32 greedy Seaquest games were 1 game
    ckpt = sharp_checkpoint(tmp_path / "c.pt")
    one_run = {signature(r) for r in play(ckpt, tmp_path, seed=2, episodes=32, num_envs=16)}
    separate = {signature(play(ckpt, tmp_path, seed=100 + s, episodes=1, num_envs=1)[0]) for s in range(32)}
    assert len(separate) >= 24  # the game's randomness alone makes most greedy games differ
    assert len(one_run) >= 0.8 * len(separate)


def test_an_episode_is_the_same_game_whatever_the_slots_and_the_shard(tmp_path):
    ckpt = sharp_checkpoint(tmp_path / "c.pt")
    full = {r.episode: signature(r) for r in play(ckpt, tmp_path, seed=5, episodes=12, num_envs=4)}
    one_slot = {r.episode: signature(r) for r in play(ckpt, tmp_path, seed=5, episodes=12, num_envs=1)}
    shard = {r.episode: signature(r) for r in play(ckpt, tmp_path, seed=5, episodes=12, num_envs=3, num_shards=3,
                                                   shard_index=2)}
    assert full == one_slot
    assert shard == {e: full[e] for e in range(2, 12, 3)}


def seaquest_state(steps: int = 30) -> tuple[dict, dict]:
    envs = gb.make_vector_env(SEAQUEST, 1, 3, clip_rewards=False)
    envs.reset(seed=3)
    for t in range(steps):
        envs.step(np.array([t % envs.single_action_space.n]))
    state = envs.clone_states([0])[0]
    info = envs.env_info
    envs.close()
    return state, info


def trajectory(envs, actions: list[int]) -> np.ndarray:
    frames = []
    for a in actions:
        obs, *_ = envs.step(np.full(envs.num_envs, a))
        frames.append(obs)
    return np.stack(frames, 1)  # (envs, steps, C, H, W)


def test_two_memento_resets_into_one_state_have_different_futures_restores_replay_it(tmp_path):
    state, info = seaquest_state()
    path = tmp_path / "one_state.npz"
    me.MementoBuffer.from_states([state], [0.0], info, {"source": "test"}).save(path)
    actions = [0] * 120  # NOOP: the sub waits; enemies come from the game's RNG only
    memento = gb.make_vector_env(SEAQUEST, 4, 11, memento_buffer=path, clip_rewards=False)
    memento.reset(seed=11)
    futures = trajectory(memento, actions)
    memento.close()
    distinct = {futures[i].tobytes() for i in range(4)}
    assert len(distinct) >= 3  # the old env: every reset into the state replayed the stored RNG, 1 future
    # restore_states (resume, fidelity check) keeps the stored RNG: one exact future
    exact = gb.make_vector_env(SEAQUEST, 2, 0, clip_rewards=False)
    exact.reset(seed=0)
    exact.restore_states([0, 1], [state, state])
    replay = trajectory(exact, actions[:40])
    exact.close()
    assert np.array_equal(replay[0], replay[1])


BREAKOUT = "BreakoutNoFrameskip-v4"


@pytest.mark.parametrize("sticky", [0.0, 0.25])
def test_atari_sticky_actions_give_a_memento_reset_its_own_future_and_a_restore_replays_it(tmp_path, sticky):
    # v4 (no sticky actions): a restored Atari state has one future given the actions, so games from one state are
    # copies; --repeat-action-probability 0.25 draws each frame's stickiness from the env's own stream
    envs = gb.make_vector_env(BREAKOUT, 1, 3, clip_rewards=False, episodic_life=False, num_workers=0,
                              repeat_action_probability=sticky)
    envs.reset(seed=3)
    trajectory(envs, [1] + [2, 2, 3, 3] * 5)  # FIRE, then move: the ball is in play
    state, info = envs.clone_states([0])[0], envs.env_info
    envs.close()
    assert info["preprocessing"]["repeat_action_probability"] == sticky
    path = tmp_path / "one_state.npz"
    me.MementoBuffer.from_states([state], [0.0], info, {"source": "test"}).save(path)
    actions = [2, 3, 3, 2, 2, 2, 3, 3, 3, 3] * 6
    memento = gb.make_vector_env(BREAKOUT, 4, 11, memento_buffer=path, clip_rewards=False, episodic_life=False,
                                 num_workers=0, repeat_action_probability=sticky)
    memento.reset(seed=11)
    futures = trajectory(memento, actions)
    memento.close()
    assert len({futures[i].tobytes() for i in range(4)}) == (1 if sticky == 0 else 4)
    exact = gb.make_vector_env(BREAKOUT, 2, 0, clip_rewards=False, episodic_life=False, num_workers=0,
                               repeat_action_probability=sticky)
    exact.reset(seed=0)
    exact.restore_states([0, 1], [state, state])  # the clone holds the sticky stream: one exact future
    replay = trajectory(exact, actions)
    exact.close()
    assert np.array_equal(replay[0], replay[1])


def test_the_evaluator_plays_atari_with_sticky_actions_and_counts_distinct_games(tmp_path):
    info, _ = gb.env_info_for(BREAKOUT)
    torch.manual_seed(0)
    model = PNN((4, 84, 84), info["num_actions"], 1, seed=0)
    save_checkpoint(tmp_path / "c.pt", model, env=info, column=1, lineage={"mode": "base"})
    setup = ev.prepare(ev.Args(checkpoint=str(tmp_path / "c.pt"), output=str(tmp_path / "b.npz"), num_episodes=2,
                               num_envs=2, env_groups=1, seed=1, epsilon=0.0, max_episode_frames=200,
                               repeat_action_probability=0.25))
    assert setup.provenance["repeat_action_probability"] == 0.25
    results, _ = ev.evaluate(setup, progress=False)
    summary = ev.make_summary({**setup.provenance, "episodes": ev.episode_table(results)}, tmp_path / "b.npz")
    twice = ev.make_summary({**setup.provenance, "episodes": ev.episode_table(results + results)}, tmp_path / "b.npz")
    assert summary["episodes"] == 2 and twice["episodes"] == 4
    assert twice["distinct_games"] == summary["distinct_games"] >= 1  # a copy of a game counts once
    assert f"distinct games: {summary['distinct_games']}" in ev.format_summary(summary)
    with pytest.raises(ev.EvaluatorError, match="--repeat-action-probability: MinAtar/Seaquest-v1 is a MinAtar"):
        ev.prepare(ev.Args(checkpoint=str(sharp_checkpoint(tmp_path / "m.pt")), output=str(tmp_path / "m.npz"),
                           repeat_action_probability=0.25))


def test_a_restored_minatar_env_continues_exactly_through_its_next_resets():
    envs = gb.make_vector_env(SEAQUEST, 3, 4, clip_rewards=False)
    envs.reset(seed=4)
    trajectory(envs, [1, 2, 3] * 20)
    saved = envs.clone_states([0, 1, 2])
    actions = [t % 5 for t in range(400)]  # long enough for every game to end and restart
    first = trajectory(envs, actions)
    envs.close()
    again = gb.make_vector_env(SEAQUEST, 3, 99, clip_rewards=False)
    again.reset(seed=99)
    again.restore_states([0, 1, 2], saved)
    second = trajectory(again, actions)
    again.close()
    assert np.array_equal(first, second)


def test_whole_game_seed_must_differ_from_the_buffer_and_probe_seeds(tmp_path):
    state, info = seaquest_state()
    buffer1 = tmp_path / "b1.npz"
    me.MementoBuffer.from_states([state], [0.0], info, {"seed": 7, "tool": "test"}).save(buffer1)
    model = PNN(tuple(info["preprocessing"]["obs_shape"]), info["num_actions"], 2, seed=0)
    ckpt = tmp_path / "c2.pt"
    save_checkpoint(ckpt, model, env=info, column=2, lineage={
        "mode": "memento_pnn", "memento_buffer": str(buffer1), "memento_buffer_sha256": me.sha256_file(buffer1),
        "parent_lineage": {"mode": "base"}})
    base = ev.Args(checkpoint=str(ckpt), output=str(tmp_path / "wg.npz"), num_episodes=2, num_envs=2,
                   policy="score", context_buffers=(str(buffer1),))
    with pytest.raises(ev.EvaluatorError, match=r"--seed 7: is the stage-2 seed .* e\.g\. --seed 8"):
        ev.prepare(ev.Args(**{**base.__dict__, "seed": 7}))
    ev.prepare(ev.Args(**{**base.__dict__, "seed": 8}))  # a disjoint seed is fine
    probe = {"seed": 3, "buffers": []}
    assert cs.collection_seeds(probe) == {3}
    assert cs.collection_seeds({**probe, "collection_seeds": [3, 1003]}) == {3, 1003}


def test_stacked_memento_score_agent_plays_each_source_column_exactly(tmp_path):
    base = PNN((10, 10, 10), 6, 1, seed=1)
    memento = PNN((10, 10, 10), 6, 1, seed=2)
    stacked = stack_columns(base, memento)
    obs = torch.randint(0, 2, (7, 10, 10, 10), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(stacked(obs, 0)[0], base(obs, 0)[0])
        assert torch.equal(stacked(obs, 1)[0], memento(obs, 0)[0])  # zero adapters: column 2 as it was alone
        assert torch.equal(stacked(obs, 1)[1], memento(obs, 0)[1])
    later = PNN((10, 10, 10), 6, 1, seed=4)  # K = 3: a third context's single-column agent on top
    three = stack_columns(base, memento, later)
    with torch.no_grad():
        assert three.num_columns == 3 and torch.equal(three(obs, 2)[0], later(obs, 0)[0])
        assert torch.equal(three(obs, 1)[0], memento(obs, 0)[0]) and torch.equal(three(obs, 0)[0], base(obs, 0)[0])
    two = PNN((10, 10, 10), 6, 2, seed=3)
    with pytest.raises(CheckpointError, match="lateral adapters"):
        stack_columns(base, two)
    with pytest.raises(CheckpointError, match="models differ"):
        stack_columns(base, PNN((4, 10, 10), 3, 1))


def test_stacked_checkpoint_names_the_memento_buffer_for_the_score_selector(tmp_path):
    state, info = seaquest_state()
    buffer1 = tmp_path / "b1.npz"
    me.MementoBuffer.from_states([state], [0.0], info, {"seed": 1, "tool": "test"}).save(buffer1)
    base = sharp_checkpoint(tmp_path / "base.pt", seed=1)
    top = sharp_checkpoint(tmp_path / "memento.pt", seed=2, lineage={
        "mode": "memento", "memento_buffer": str(buffer1), "memento_buffer_sha256": me.sha256_file(buffer1)})
    lineage = stack_checkpoints(base, top, tmp_path / "stacked.pt")
    ckpt = load_checkpoint(tmp_path / "stacked.pt")
    assert ckpt["model"]["architecture"]["num_columns"] == 2 and lineage["adapters"] == "zero"
    assert cs.lineage_buffers(ckpt) == [{"path": str(buffer1), "sha256": me.sha256_file(buffer1)}]
    results = play(tmp_path / "stacked.pt", tmp_path, seed=9, episodes=4, num_envs=2, policy="score")
    assert len(results) == 4 and all(r.column_steps is not None for r in results)
    with pytest.raises(CheckpointError, match="memento_buffer_sha256"):
        stack_checkpoints(base, base, tmp_path / "bad.pt")


def test_the_pnn_normal_column_plays_from_game_starts_without_a_buffer(tmp_path):
    info, _ = gb.env_info_for(SEAQUEST)
    model = PNN(tuple(info["preprocessing"]["obs_shape"]), info["num_actions"], 2, seed=0)
    save_checkpoint(tmp_path / "normal.pt", model, env=info, column=2,
                    lineage={"mode": "pnn_normal", "memento_buffer": None, "parent_lineage": {"mode": "base"}})
    assert len(play(tmp_path / "normal.pt", tmp_path, seed=3, episodes=2, num_envs=2, column=2)) == 2
    save_checkpoint(tmp_path / "memento_pnn.pt", model, env=info, column=2,
                    lineage={"mode": "memento_pnn", "memento_buffer": "b.npz", "memento_buffer_sha256": "0" * 64})
    with pytest.raises(ev.EvaluatorError, match="pass the buffer it was trained on"):
        play(tmp_path / "memento_pnn.pt", tmp_path, seed=3, episodes=2, num_envs=2, column=2)


def test_a_resume_refuses_a_buffer_or_parent_that_changed_since_the_run_started(tmp_path):
    from training.run_bookkeeping import check_resume_inputs

    buffer, parent = tmp_path / "b.npz", tmp_path / "p.pt"
    buffer.write_bytes(b"buffer")
    parent.write_bytes(b"parent")
    lineage = {"memento_buffer": str(buffer), "memento_buffer_sha256": me.sha256_file(buffer),
               "parent_checkpoint": str(parent), "parent_checkpoint_sha256": me.sha256_file(parent)}
    check_resume_inputs("latest.pt", lineage)  # unchanged: fine
    parent.unlink()
    check_resume_inputs("latest.pt", lineage)  # a parent no longer there is not needed to resume
    parent.write_bytes(b"another parent")
    with pytest.raises(SystemExit, match=r"p\.pt has another sha256 than field 'lineage.parent_checkpoint_sha256'"):
        check_resume_inputs("latest.pt", lineage)
    parent.write_bytes(b"parent")
    buffer.write_bytes(b"another buffer")
    with pytest.raises(SystemExit, match=r"b\.npz has another sha256 than field 'lineage.memento_buffer_sha256'"):
        check_resume_inputs("latest.pt", lineage)
    buffer.unlink()
    with pytest.raises(SystemExit, match="which is missing"):
        check_resume_inputs("latest.pt", lineage)
