"""Tests for memento_env.py with its Atari backend (atari_env.py) on real ROMs (Breakout; Phoenix = several lives +
FIRE; Asterix = rewards > 1)."""

import json
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from games import atari_env  # noqa: E402
from games import game_backends as gb  # noqa: E402
import memento_env as me  # noqa: E402

BREAKOUT = "BreakoutNoFrameskip-v4"
PHOENIX = "PhoenixNoFrameskip-v4"
ASTERIX = "AsterixNoFrameskip-v4"


def _play_and_clone(env_id, num_steps, clone_every, seed=0, episodic_life=False):
    """Play one env with random actions; clone its state every `clone_every` steps (until the game ends)."""
    envs = gb.make_vector_env(env_id, 1, seed, episodic_life=episodic_life, clip_rewards=False, num_workers=0)
    envs.reset()
    rng = np.random.default_rng(seed)
    states = []
    for t in range(1, num_steps + 1):
        _, _, _, _, info = envs.step(rng.integers(envs.single_action_space.n, size=1))
        if "episode" in info:
            break
        if t % clone_every == 0:
            states.append(envs.clone_states([0])[0])
    info = envs.env_info
    envs.close()
    return states, info


@pytest.fixture(scope="module")
def breakout_buffer(tmp_path_factory):
    states, env_info = _play_and_clone(BREAKOUT, 400, 25)
    assert len(states) >= 4
    buf = me.MementoBuffer.from_states(states, [s["game_score"] for s in states], env_info,
                                       {"checkpoint": "none", "column": 1, "epsilon": 0.0, "seed": 0})
    path = tmp_path_factory.mktemp("buf") / "breakout_buffer.npz"
    buf.save(path)
    return path


# ---------------------------------------------------------------------------------------------------------------
# the vector env


def test_spaces_env_info_and_unknown_ids():
    envs = gb.make_vector_env(BREAKOUT, 3, seed=0, num_workers=2)
    try:
        obs, infos = envs.reset()
        assert obs.shape == (3, 4, 84, 84) and obs.dtype == np.uint8 and infos == {}
        assert envs.single_observation_space.shape == (4, 84, 84)
        assert envs.single_action_space.n == 4 and envs.num_envs == 3
        assert envs.metadata["autoreset_mode"].value == "SameStep"
        info = json.loads(json.dumps(envs.env_info))
        assert info["rom"] == "breakout" and info["action_meanings"] == ["NOOP", "FIRE", "RIGHT", "LEFT"]
        assert info["preprocessing"]["fire_reset"] is True and info["preprocessing"]["frame_skip"] == 4
        assert (obs[:, 0] == obs[:, 3]).all()  # reset frame repeated over the stack
        for _ in range(30):
            envs.step(np.ones(3, np.int64))
        assert np.array_equal(envs.reset(seed=0)[0], obs)  # reset(seed=) reseeds the emulators and no-ops
        assert not np.array_equal(envs.reset(seed=1)[0], obs)
        procs = list(envs._procs)
        assert len(procs) == 2 and all(p.is_alive() for p in procs)
    finally:
        envs.close()
    assert not any(p.is_alive() for p in procs)  # no zombie workers
    envs.close()  # idempotent
    for bad in ("NoSuchGameNoFrameskip-v4", "NoSuchEnv-v0"):
        with pytest.raises(me.EnvError) as e:
            gb.make_vector_env(bad, 2, seed=0)
        assert bad in str(e.value) and "\n" not in str(e.value)


def test_cartpole_same_info_contract():
    envs = gb.make_vector_env("CartPole-v1", 4, seed=0)
    obs, _ = envs.reset()
    assert obs.shape == (4, 4) and obs.dtype == np.float32
    assert envs.env_info["preprocessing"] == {} and envs.env_info["rom"] is None
    assert not hasattr(envs, "clone_states")  # only Atari states can be cloned
    rets = []
    for _ in range(200):
        obs, r, te, tr, info = envs.step(np.zeros(4, np.int64))  # always left: episodes end fast
        if "episode" in info:
            m = info["_episode"]
            assert (info["episode"]["r"][m] == info["episode"]["l"][m]).all()
            assert (info["episode"]["score"][m] == info["episode"]["r"][m]).all()
            assert (te | tr)[m].all()
            rets += list(info["episode"]["r"][m])
    assert len(rets) >= 4
    envs.close()


@pytest.mark.parametrize("env_id", [BREAKOUT, PHOENIX])
def test_replay_is_exact_in_a_fresh_vector_env(env_id):
    n_act = 4 if env_id == BREAKOUT else 8
    a = gb.make_vector_env(env_id, 2, seed=3, clip_rewards=False)
    b = gb.make_vector_env(env_id, 2, seed=99, clip_rewards=False)
    try:
        rng = np.random.default_rng(0)
        a.reset()
        for _ in range(40):
            a.step(rng.integers(n_act, size=2))
        state = a.clone_states([1])[0]
        actions = rng.integers(n_act, size=(150, 2))
        rec = [a.step(act) for act in actions]
        b.reset()
        obs0 = b.restore_states([0], [state])
        assert np.array_equal(obs0[0], state["observation"])
        assert b.clone_states([0])[0]["agent_step"] == state["agent_step"]
        compared = 0
        for act, (obs_a, r_a, te_a, tr_a, info_a) in zip(actions, rec):
            obs_b, r_b, te_b, tr_b, info_b = b.step(np.array([act[1], act[0]]))
            assert np.array_equal(obs_a[1], obs_b[0]) and r_a[1] == r_b[0]
            assert te_a[1] == te_b[0] and tr_a[1] == tr_b[0]
            compared += 1
            if "episode" in info_a and info_a["_episode"][1]:  # a new game: its no-ops differ by design
                assert info_b["_episode"][0]
                for k in ("r", "score", "l", "frames"):
                    assert info_a["episode"][k][1] == info_b["episode"][k][0]
                break
        assert compared >= 50
    finally:
        a.close()
        b.close()


def test_episodic_life_continues_the_game_and_memento_reset_after_game_over(breakout_buffer):
    buf = me.MementoBuffer.load(breakout_buffer)
    envs = gb.make_vector_env(BREAKOUT, 1, seed=5, memento_buffer=breakout_buffer, clip_rewards=False,
                              num_workers=0)
    obs, _ = envs.reset()
    rng = np.random.default_rng(1)
    k = next(k for k in range(len(buf)) if np.array_equal(obs[0], buf.observations[k]))
    before = envs.clone_states([0])[0]
    assert before["lives"] == buf.lives[k] and before["agent_step"] == buf.agent_steps[k]
    assert before["game_score"] == buf.game_scores[k] and before["episode_return"] == 0.0
    life_losses, raw_sum = 0, 0.0
    for _ in range(2000):
        prev = envs.clone_states([0])[0]
        obs, r, te, tr, info = envs.step(rng.integers(4, size=1))
        raw_sum += float(r[0])
        if "episode" in info:
            break
        now = envs.clone_states([0])[0]
        if te[0]:  # life lost: same game continues
            life_losses += 1
            assert now["lives"] == prev["lives"] - 1
            assert now["agent_step"] == prev["agent_step"] + 1 and now["frame"] > prev["frame"]
            assert now["game_score"] >= prev["game_score"] and now["start_game_score"] == buf.game_scores[k]
            assert (obs[0] == obs[0, -1]).all()  # fresh stack after the soft reset
    else:
        raise AssertionError("no game over in 2000 steps")
    assert life_losses == buf.lives[k] - 1 and te[0]
    # episode stats: return since the start state, game score = start score + return, raw rewards
    assert info["episode"]["r"][0] == pytest.approx(raw_sum)
    assert info["episode"]["score"][0] == pytest.approx(buf.game_scores[k] + raw_sum)
    assert info["episode"]["l"][0] > buf.agent_steps[k]
    # after game over the env resets into a buffer state, with that state's bookkeeping
    j = [j for j in range(len(buf)) if np.array_equal(obs[0], buf.observations[j])]
    assert j, "obs after game over is not a stored stack"
    after = envs.clone_states([0])[0]
    assert after["agent_step"] in buf.agent_steps[j] and after["lives"] in buf.lives[j]
    envs.close()


def test_memento_first_obs_is_the_stored_stack(breakout_buffer):
    buf = me.MementoBuffer.load(breakout_buffer)
    plain = gb.make_vector_env(BREAKOUT, 1, seed=0, num_workers=0)
    start_obs, _ = plain.reset()
    plain.close()
    envs = gb.make_vector_env(BREAKOUT, 6, seed=11, memento_buffer=breakout_buffer)
    again = gb.make_vector_env(BREAKOUT, 6, seed=11, memento_buffer=breakout_buffer, num_workers=0)
    try:
        obs, _ = envs.reset()
        assert np.array_equal(obs, again.reset()[0])  # sampling seeded from (seed, env index), not workers
        picked = set()
        for i in range(6):
            ks = [k for k in range(len(buf)) if np.array_equal(obs[i], buf.observations[k])]
            assert ks, f"env {i}: first obs is not a stored stack"
            assert not np.array_equal(obs[i], start_obs[0])
            picked.add(ks[0])
            st = envs.clone_states([i])[0]
            assert st["frame"] == buf.frames[ks[0]] and st["lives"] == buf.lives[ks[0]]
        assert len(picked) >= 2  # uniform sampling, not always one state
        # first step continues the stored game: its frame count continues, no no-ops / FIRE inserted
        envs.step(np.zeros(6, np.int64))
        st = envs.clone_states(list(range(6)))
        for i in range(6):
            k = [k for k in range(len(buf)) if np.array_equal(obs[i], buf.observations[k])][0]
            assert st[i]["frame"] == buf.frames[k] + 4 and st[i]["agent_step"] == buf.agent_steps[k] + 1
    finally:
        envs.close()
        again.close()


def test_reward_clipping_is_for_training_only():
    runs = {}
    for clip in (True, False):
        envs = gb.make_vector_env(ASTERIX, 1, seed=2, clip_rewards=clip, max_episode_frames=1200, num_workers=0)
        envs.reset()
        rng = np.random.default_rng(0)
        rewards, stats = [], None
        for _ in range(400):
            _, r, _, _, info = envs.step(rng.integers(9, size=1))
            rewards.append(r)
            if "episode" in info:
                stats = info["episode"]
                break
        runs[clip] = (np.array(rewards), stats)
        envs.close()
    clipped, raw = runs[True][0], runs[False][0]
    assert raw.max() >= 50  # Asterix pays 50 a pot
    assert np.array_equal(clipped, np.sign(raw))
    assert runs[True][1] is not None
    for k in ("r", "score", "l", "frames"):
        assert np.array_equal(runs[True][1][k], runs[False][1][k])  # stats are raw either way
    assert runs[True][1]["r"].max() >= 50 and np.allclose(runs[True][1]["r"], raw.sum(0))


def test_frame_cap_truncates():
    envs = gb.make_vector_env(ASTERIX, 1, seed=4, max_episode_frames=400, num_workers=0)
    envs.reset()
    for t in range(1, 200):
        _, _, te, tr, info = envs.step(np.zeros(1, np.int64))
        if tr.any():
            break
    assert tr.all() and not te.any() and info["_episode"].all()
    frames, steps = info["episode"]["frames"], info["episode"]["l"]
    assert (frames >= 400).all() and (frames < 404).all() and (steps == t).all()
    assert ((frames - 4 * steps) >= 1).all() and ((frames - 4 * steps) <= 30).all()  # 1..30 no-op frames
    assert all(s["agent_step"] == 0 and s["frame"] < 31 for s in envs.clone_states([0]))  # a new game
    envs.close()


def test_worker_errors_are_one_line_and_do_not_hang():
    envs = gb.make_vector_env(BREAKOUT, 2, seed=0)
    envs.reset()
    good = envs.clone_states([1])[0]
    bad = dict(good, ale_state=b"not an ALE state")
    with pytest.raises(me.WorkerError) as e:
        envs.restore_states([0], [bad])
    assert "\n" not in str(e.value) and "worker 0" in str(e.value)
    envs.step(np.zeros(2, np.int64))  # the worker survived the bad command
    os.kill(envs._procs[1].pid, signal.SIGKILL)
    envs._procs[1].join(timeout=5.0)  # dead before the send: the pipe is broken, not just silent
    with pytest.raises(me.WorkerError) as e:
        envs.step(np.zeros(2, np.int64))
    assert "died" in str(e.value) and "\n" not in str(e.value)
    envs.close()
    assert not any(p.is_alive() for p in envs._procs)


# ---------------------------------------------------------------------------------------------------------------
# the buffer file


def test_buffer_round_trip(breakout_buffer, tmp_path):
    buf = me.MementoBuffer.load(breakout_buffer, expect_env_info=gb.make_vector_env(BREAKOUT, 1, 0,
                                                                                   num_workers=0).env_info)
    assert len(buf) >= 4 and buf.metadata["format_version"] == me.FORMAT_VERSION
    assert buf.metadata["provenance"]["column"] == 1 and buf.metadata["rom"] == "breakout"
    raw = np.load(breakout_buffer, allow_pickle=False)  # plain numpy can read it
    assert raw["observations"].shape == (len(buf), 4, 84, 84)
    path = tmp_path / "copy_without_suffix"
    buf.save(path)
    assert sorted(os.listdir(tmp_path)) == ["copy_without_suffix"]  # exact name, no temp file left
    back = me.MementoBuffer.load(path)
    assert back.ale_states == buf.ale_states and back.metadata == buf.metadata
    for f in ("observations", "max_returns", "game_scores", "start_game_scores", "agent_steps", "frames", "lives"):
        assert np.array_equal(getattr(back, f), getattr(buf, f)) and getattr(back, f).dtype == getattr(buf, f).dtype
    for i in range(len(buf)):
        s = back.state(i)
        assert s["game_score"] == buf.game_scores[i] and s["ale_state"] == buf.ale_states[i]


def _rewrite(src, dst, change=None, drop=None):
    with np.load(src, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    if drop:
        del d[drop]
    if change:
        d.update(change(d))
    with open(dst, "wb") as f:
        np.savez(f, **d)  # np.save pickles object arrays by default: the "pickled_object" case


def _meta(d, **kw):
    m = json.loads(str(d["metadata"][()]))
    for k, v in kw.items():
        m[k] = v
    return {"metadata": np.array(json.dumps(m))}


BAD_CASES = {
    "missing_field": (dict(drop="lives"), "lives"),
    "wrong_dtype": (dict(change=lambda d: {"max_returns": d["max_returns"].astype(np.float32)}), "max_returns"),
    "wrong_shape": (dict(change=lambda d: {"observations": d["observations"][:, :, :, :80].copy()}), "observations"),
    "format_version": (dict(change=lambda d: _meta(d, format_version=99)), "format_version"),
    "provenance_not_dict": (dict(change=lambda d: _meta(d, provenance="x")), "provenance"),
    "metadata_not_json": (dict(change=lambda d: {"metadata": np.array("{nope")}), "metadata"),
    "empty": (dict(change=lambda d: {k: v[:0] for k, v in d.items() if k != "metadata"}), "ale_states"),
    "pickled_object": (dict(change=lambda d: {"game_scores": np.array([{"x": 1}] * len(d["game_scores"]),
                                                                     dtype=object)}), "game_scores"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_buffer_files_give_one_line_errors(breakout_buffer, tmp_path, case):
    kwargs, field = BAD_CASES[case]
    path = tmp_path / f"{case}.npz"
    _rewrite(breakout_buffer, path, **kwargs)
    with pytest.raises(me.BufferError) as e:
        me.MementoBuffer.load(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and field in msg, msg


def test_missing_truncated_corrupt_and_other_game(breakout_buffer, tmp_path):
    data = Path(breakout_buffer).read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "corrupt.npz").write_bytes(os.urandom(5000))
    for name in ("missing.npz", "trunc.npz", "corrupt.npz"):
        with pytest.raises(me.BufferError) as e:
            me.MementoBuffer.load(tmp_path / name)
        assert "\n" not in str(e.value) and str(tmp_path / name) in str(e.value)
    good = me.MementoBuffer.load(breakout_buffer).metadata
    asterix = atari_env.atari_env_info(atari_env.atari_spec(ASTERIX))
    cases = [(asterix, "env_id"), (dict(good, num_actions=6), "num_actions"),
             (dict(good, preprocessing=dict(good["preprocessing"], frame_skip=3)), "preprocessing.frame_skip")]
    for expect, field in cases:
        with pytest.raises(me.BufferError) as e:
            me.MementoBuffer.load(breakout_buffer, expect_env_info=expect)
        assert isinstance(e.value, me.IncompatibleError)
        assert "\n" not in str(e.value) and str(breakout_buffer) in str(e.value) and field in str(e.value)
    with pytest.raises(me.BufferError) as e:  # a Memento env refuses another game's buffer
        gb.make_vector_env(ASTERIX, 1, 0, memento_buffer=breakout_buffer, num_workers=0)
    assert "env_id" in str(e.value)
    with pytest.raises(me.IncompatibleError) as e:
        me.check_same_game(good, asterix, "ckpt.pt")
    assert str(e.value).startswith("ckpt.pt: field 'env_id'")


# ---------------------------------------------------------------------------------------------------------------
# restore fidelity


def test_restore_fidelity_check(breakout_buffer):
    buf = me.MementoBuffer.load(breakout_buffer)
    gb.check_restore_fidelity(BREAKOUT, [buf.state(i) for i in range(len(buf))])  # Breakout round-trips: no error
    states, _ = _play_and_clone("QbertNoFrameskip-v4", 60, 30)  # Q*bert does not round-trip in ale-py 0.12
    with pytest.raises(me.RestoreFidelityError) as e:
        gb.check_restore_fidelity("QbertNoFrameskip-v4", states)
    assert "qbert" in str(e.value).lower() and "\n" not in str(e.value)


def test_memento_episodes_get_the_full_frame_budget_from_their_start_state(tmp_path):
    """Issue 12.1: a state at or past the cap must not end its Memento episode after one step (Pong: a random
    agent's game lasts far longer than the 200-frame cap used here)."""
    pong = "PongNoFrameskip-v4"
    late, env_info = _play_and_clone(pong, 120, 60)  # states at frames ~250 and ~490, both past a 200-frame cap
    assert len(late) == 2 and all(s["frame"] > 200 for s in late)
    path = tmp_path / "late.npz"
    me.MementoBuffer.from_states(late, [0.0] * len(late), env_info, {"source": "test"}).save(path)
    envs = gb.make_vector_env(pong, 2, seed=0, memento_buffer=path, max_episode_frames=200, num_workers=0)
    try:
        assert envs.env_info["max_episode_frames"] == 200
        assert envs.env_info["frame_cap_counts"] == me.FRAME_CAP_COUNTS
        envs.reset()
        ended = []
        for _ in range(120):
            _, _, term, trunc, info = envs.step(np.zeros(2, np.int64))
            for i in np.flatnonzero(info.get("_episode", np.zeros(2, bool))):
                ended.append((bool(trunc[i]), int(info["episode"]["episode_frames"][i]),
                              int(info["episode"]["frames"][i]), int(info["episode"]["l"][i])))
        assert len(ended) >= 2
        starts = {int(s["frame"]) for s in late}
        for truncated, episode_frames, frames, _ in ended:
            assert truncated and episode_frames == 200  # 50 agent steps of 4 frames from the start state
            assert frames - episode_frames in starts  # "frames" stays the game's absolute frame number
    finally:
        envs.close()
