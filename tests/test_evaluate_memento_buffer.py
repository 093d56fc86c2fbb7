"""Tests of evaluate_memento_buffer.py on real ROMs with real checkpoints (tiny budgets: few short episodes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate_memento_buffer as ev
from evaluation import buffer_summary
from games.game_backends import make_vector_env
from memento_env import MementoBuffer
from pnn import PNN, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
ASTERIX, BREAKOUT = "AsterixNoFrameskip-v4", "BreakoutNoFrameskip-v4"
FRAMES = 1200  # frame cap per test episode: 300 agent steps


def env_info(game: str) -> dict:
    envs = make_vector_env(game, 1, 0, num_workers=0)
    try:
        return envs.env_info
    finally:
        envs.close()


def write_checkpoint(path: Path, game: str, columns: int = 1, trained_on: Path | None = None) -> Path:
    """A checkpoint as the trainer writes it; `trained_on`: the buffer its last column trained on (lineage)."""
    info = env_info(game)
    lineage = {"mode": "memento_pnn", "memento_buffer_sha256": ev.sha256_file(trained_on),
               "parent_lineage": {"mode": "base"}} if trained_on else {"mode": "base"}
    save_checkpoint(path, PNN(info["preprocessing"].get("obs_shape", (4, 84, 84)), info["num_actions"],
                              num_columns=columns, seed=0), env=info, column=columns, lineage=lineage)
    return path


def replay_env(game: str):
    return make_vector_env(game, 1, 0, episodic_life=False, clip_rewards=False, max_episode_frames=FRAMES,
                           num_workers=0)


def run_eval(output: Path, checkpoint: Path, record: bool = False, **kwargs):
    """prepare -> evaluate -> finish, in-process (the CLI's path without argument parsing)."""
    kwargs = {"num_envs": 2, "max_episode_frames": FRAMES, "device": "cpu", "fidelity_states": 2, **kwargs}
    setup = ev.prepare(ev.Args(checkpoint=str(checkpoint), output=str(output), **kwargs))
    results, stats = ev.evaluate(setup, record_trajectories=record, progress=False)
    assert not stats.interrupted
    written = ev.finish(setup, results, stats)
    return results, written


def same_buffer(a: MementoBuffer, b: MementoBuffer) -> None:
    assert a.ale_states == b.ale_states
    for name in ("observations", "max_returns", "game_scores", "start_game_scores", "agent_steps", "frames",
                 "lives"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("evaluator")


@pytest.fixture(scope="module")
def asterix_ckpt(work):
    return write_checkpoint(work / "asterix_col1.pt", ASTERIX)


@pytest.fixture(scope="module")
def breakout_ckpt(work):
    return write_checkpoint(work / "breakout_col1.pt", BREAKOUT)


@pytest.fixture(scope="module")
def random_run(work, asterix_ckpt):
    """Asterix, epsilon = 1 (uniform random actions: many rewards in few steps), trajectories recorded."""
    results, written = run_eval(work / "asterix_random.npz", asterix_ckpt, record=True, num_episodes=4,
                                epsilon=1.0, allow_large_epsilon=True, seed=3)
    return results, written


# ----- eqs. 3.2-3.3: the saved state ----------------------------------------------------------------------------
def test_memento_state_is_earliest_max_of_replayed_trajectory(random_run):
    results, (path, summary) = random_run
    assert [r.episode for r in results] == [0, 1, 2, 3]
    assert any(r.max_agent_step > 0 for r in results), "no episode scored: the test would prove nothing"
    envs = replay_env(ASTERIX)
    try:
        for r in results:
            # independent replay of the recorded trajectory from the episode's start state
            envs.restore_states([0], [r.start_state])
            returns, states, rewards = [float(r.start_state["episode_return"])], [r.start_state], []
            for t, a in enumerate(r.actions):
                _, rew, term, trunc, info = envs.step(np.array([a]))
                rewards.append(float(rew[0]))
                if t < len(r.actions) - 1:
                    assert "episode" not in info  # the episode ends on its last recorded step, not before
                    returns.append(returns[-1] + float(rew[0]))
                    states.append(envs.clone_states([0])[0])
            assert "episode" in info and info["episode"]["score"][0] == r.score
            assert rewards == r.rewards
            assert r.score == r.start_game_score + sum(rewards)
            r_max = max(returns)  # eq. 3.2 over the states the game continues from (step 0 = start state)
            t_star = returns.index(r_max)  # eq. 3.3: the earliest one
            assert (r.max_return, r.max_agent_step) == (r_max, t_star)
            assert r.memento_state["ale_state"] == states[t_star]["ale_state"]
            np.testing.assert_array_equal(r.memento_state["observation"], states[t_star]["observation"])
    finally:
        envs.close()


def test_written_states_restore_to_their_recorded_max_return(random_run):
    results, (path, summary) = random_run
    buf = MementoBuffer.load(path, expect_env_info=env_info(ASTERIX))
    assert len(buf) == len(results)
    np.testing.assert_array_equal(buf.max_returns, [r.max_return for r in results])
    envs = replay_env(ASTERIX)
    try:
        for i in range(len(buf)):
            envs.restore_states([0], [buf.state(i)])
            s = envs.clone_states([0])[0]  # the env's own bookkeeping after the restore
            assert s["episode_return"] == buf.max_returns[i]
            assert s["game_score"] == buf.start_game_scores[i] + buf.max_returns[i] == buf.game_scores[i]
            assert s["agent_step"] == results[i].max_agent_step + results[i].start_state["agent_step"]
    finally:
        envs.close()
    prov = buf.metadata["provenance"]
    assert prov["partial"] is False and prov["epsilon"] == 1.0 and prov["column"] == 1
    assert prov["checkpoint_sha256"] == ev.sha256_file(prov["checkpoint"])
    assert prov["episodes"]["index"] == [0, 1, 2, 3]
    on_disk = json.loads(ev.summary_path(path).read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert on_disk["episodes_max_at_step_0"] == sum(r.max_agent_step == 0 for r in results)
    assert on_disk["episodes_truncated"] == sum(r.truncated for r in results)
    assert on_disk["score"]["max"] == max(r.score for r in results)


# ----- the policy: epsilon-greedy / sampling -------------------------------------------------------------------
def test_epsilon_one_plays_uniform_random_actions(random_run):
    results, _ = random_run
    actions = np.concatenate([r.actions for r in results])
    counts = np.bincount(actions, minlength=9)
    expected = len(actions) / 9
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert len(actions) > 500 and chi2 < 27.9  # chi-square, 8 dof, p = 0.0005


def test_select_actions_greedy_random_and_sampled():
    logits = torch.tensor([[0.0, 2.0, 1.0, -1.0]]).repeat(20_000, 1)
    rng = np.random.default_rng(0)
    u, v = rng.random(20_000), rng.random(20_000)
    assert (ev.select_actions(logits, u, v, 0.0, False) == 1).all()  # epsilon 0: always the argmax
    counts = np.bincount(ev.select_actions(logits, u, v, 1.0, False), minlength=4)
    assert np.abs(counts / 20_000 - 0.25).max() < 0.015  # epsilon 1: uniform
    counts = np.bincount(ev.select_actions(logits, u, v, 0.0, True), minlength=4)
    np.testing.assert_allclose(counts / 20_000, torch.softmax(logits[0], 0).numpy(), atol=0.015)  # Categorical


def test_epsilon_zero_is_deterministic_cli_and_in_process(work, breakout_ckpt):
    """A user's CLI run and an in-process run with the same seed write identical buffers; another seed differs."""
    common = ["--checkpoint", str(breakout_ckpt), "--num-episodes", "3", "--num-envs", "2", "--epsilon", "0",
              "--max-episode-frames", str(FRAMES), "--fidelity-states", "2", "--device", "cpu", "--seed", "5"]
    out_cli = work / "det_cli.npz"
    proc = subprocess.run([sys.executable, str(ROOT / "evaluate_memento_buffer.py"), *common, "--output",
                           str(out_cli)], cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "game score: mean" in proc.stdout and f"wrote {out_cli}" in proc.stdout
    assert "episodes 3/3" in proc.stderr  # the progress line
    summary = json.loads(ev.summary_path(out_cli).read_text())
    assert summary["episodes"] == 3 and summary["epsilon"] == 0.0

    out_api = work / "det_api.npz"
    assert ev.main([*common, "--output", str(out_api)]) == 0
    a, b = MementoBuffer.load(out_cli), MementoBuffer.load(out_api)
    same_buffer(a, b)
    assert a.metadata["provenance"]["episodes"] == b.metadata["provenance"]["episodes"]

    out_other = work / "det_seed6.npz"
    run_eval(out_other, breakout_ckpt, num_episodes=3, epsilon=0.0, seed=6)
    c = MementoBuffer.load(out_other)
    assert c.ale_states != a.ale_states  # other seed: other no-ops, other start states


# ----- column 2 from a first buffer ----------------------------------------------------------------------------
def test_column_2_starts_every_episode_in_a_state_of_the_first_buffer(work, random_run):
    _, (buffer1_path, _) = random_run
    buffer1 = MementoBuffer.load(buffer1_path)
    ckpt2 = write_checkpoint(work / "asterix_col2.pt", ASTERIX, columns=2, trained_on=buffer1_path)
    results, (path, summary) = run_eval(work / "asterix_col2.npz", ckpt2, record=True, num_episodes=4,
                                        memento_buffer=str(buffer1_path), seed=11)
    for r in results:
        row = buffer1.ale_states.index(r.start_state["ale_state"])  # ValueError if not a buffer-1 state
        assert r.start_state["start_game_score"] == buffer1.game_scores[row]  # score offset kept
        assert r.start_state["episode_return"] == 0.0
        np.testing.assert_array_equal(r.start_state["observation"], buffer1.observations[row])
        assert r.score == r.start_game_score + r.episode_return >= r.start_game_score
    buffer2 = MementoBuffer.load(path)
    assert (buffer2.game_scores >= buffer2.start_game_scores).all()
    np.testing.assert_array_equal(buffer2.start_game_scores, [r.start_game_score for r in results])
    assert set(buffer2.start_game_scores) <= set(buffer1.game_scores)
    prov = buffer2.metadata["provenance"]
    assert prov["column"] == 2 and prov["source_buffer_sha256"] == ev.sha256_file(buffer1_path)
    assert summary["start_game_score"]["min"] >= float(buffer1.game_scores.min())


def test_column_2_needs_the_buffer_its_lineage_names_or_an_explicit_override(work, random_run, asterix_ckpt):
    _, (buffer1_path, _) = random_run
    ckpt2 = write_checkpoint(work / "asterix_col2_lineage.pt", ASTERIX, columns=2, trained_on=buffer1_path)
    other = work / "other_buffer.npz"
    run_eval(other, asterix_ckpt, num_episodes=2, epsilon=1.0, allow_large_epsilon=True, seed=5)  # not in lineage
    base = ["--checkpoint", str(ckpt2), "--num-episodes", "2", "--output", str(work / "refused.npz")]
    for needle, argv in {"--from-reset to play it from game starts": base,  # Sec. 3.3.1: no fresh starts
                         "was not trained on it": [*base, "--memento-buffer", str(other)]}.items():
        with pytest.raises(SystemExit) as e:
            ev.main(argv)
        assert str(e.value.code).startswith("error: ") and needle in str(e.value.code), e.value.code
    assert not (work / "refused.npz").exists()
    # the overrides are accepted and recorded
    _, (_, _) = run_eval(work / "from_reset.npz", ckpt2, num_episodes=2, from_reset=True)
    assert MementoBuffer.load(work / "from_reset.npz").metadata["provenance"]["from_reset"] is True
    _, (_, _) = run_eval(work / "foreign.npz", ckpt2, num_episodes=2, memento_buffer=str(other),
                         allow_foreign_buffer=True)
    prov = MementoBuffer.load(work / "foreign.npz").metadata["provenance"]
    assert prov["foreign_buffer"] is True and prov["from_reset"] is False


# ----- sharding -------------------------------------------------------------------------------------------------
def test_shards_merged_equal_the_unsharded_run_and_mismatches_are_refused(work, breakout_ckpt):
    # one group of 2 slots (the serial path): episodes land on different slots sharded and unsharded
    settings = {"num_episodes": 4, "sample": True, "seed": 2, "max_episode_frames": 800, "env_groups": 1}
    _, (full, full_summary) = run_eval(work / "full.npz", breakout_ckpt, **settings)
    shards = []
    for i in range(2):
        _, (p, _) = run_eval(work / f"shard{i}.npz", breakout_ckpt, num_shards=2, shard_index=i, **settings)
        assert MementoBuffer.load(p).metadata["provenance"]["episodes"]["index"] == [i, i + 2]
        shards.append(p)
    merged = work / "merged.npz"
    assert ev.main(["--merge", str(shards[1]), str(shards[0]), "--output", str(merged)]) == 0
    a, b = MementoBuffer.load(full), MementoBuffer.load(merged)
    same_buffer(a, b)
    pa, pb = a.metadata["provenance"], b.metadata["provenance"]
    volatile = {"created_at", "wall_s", "agent_steps_per_s", "merged_from", "source_num_shards"}
    assert {k: v for k, v in pa.items() if k not in volatile} == {k: v for k, v in pb.items() if k not in volatile}
    merged_summary = json.loads(ev.summary_path(merged).read_text())
    assert {k: v for k, v in merged_summary.items() if k != "buffer"} == \
        {k: v for k, v in json.loads(json.dumps(full_summary)).items() if k != "buffer"}

    # refused: a duplicated shard, a missing shard, a shard of another run (other seed), a partial shard
    bad = MementoBuffer.load(shards[1])
    bad.metadata["provenance"]["seed"] = 99
    bad.save(work / "shard1_other_seed.npz")
    part = MementoBuffer.load(shards[1])
    part.metadata["provenance"]["partial"] = True
    part.save(work / "shard1_partial.npz")
    cases = {"also in": [shards[0], shards[0]], "missing": [shards[0]],
             "provenance.seed": [shards[0], work / "shard1_other_seed.npz"],
             "partial": [shards[0], work / "shard1_partial.npz"]}
    for needle, inputs in cases.items():
        out = work / "refused.npz"
        with pytest.raises(SystemExit) as e:
            ev.main(["--merge", *map(str, inputs), "--output", str(out)])
        assert str(e.value.code).startswith("error: ") and needle in str(e.value.code), e.value.code
        assert not out.exists() and not ev.summary_path(out).exists()


def test_shard_episode_sets_are_disjoint_and_complete():
    shares = [ev.shard_episodes(10, 3, i) for i in range(3)]
    assert sorted(sum(shares, [])) == list(range(10))


# ----- bad input ------------------------------------------------------------------------------------------------
def test_bad_inputs_give_one_line_errors_and_no_output(work, breakout_ckpt, random_run):
    corrupt = work / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    asterix_buffer = random_run[1][0]
    out = work / "bad.npz"
    base = ["--checkpoint", str(breakout_ckpt), "--num-episodes", "2", "--output", str(out)]
    cases = {
        "checkpoint file not found": ["--checkpoint", str(work / "missing.pt"), "--output", str(out)],
        "not a readable checkpoint": ["--checkpoint", str(corrupt), "--output", str(out)],
        "--column 2 does not exist": [*base, "--column", "2"],
        "field 'env_id'": [*base, "--memento-buffer", str(asterix_buffer)],  # a buffer of another game
        "does not exist": ["--checkpoint", str(breakout_ckpt), "--output", str(work / "no_such_dir" / "b.npz")],
        "is a directory": ["--checkpoint", str(breakout_ckpt), "--output", str(work / "dir.npz")],
        "expected < 0.002": [*base, "--epsilon", "0.01"],
        "--shard-index is 2": [*base, "--num-shards", "2", "--shard-index", "2"],
    }
    (work / "dir.npz").mkdir()
    for needle, argv in cases.items():
        with pytest.raises(SystemExit) as e:
            ev.main(argv)
        message = str(e.value.code)
        assert message.startswith("error: ") and "\n" not in message and needle in message, message
        assert not out.exists() and not ev.summary_path(out).exists()
    # the same as a user sees it: exit code 1, one line on stderr, nothing written
    proc = subprocess.run([sys.executable, str(ROOT / "evaluate_memento_buffer.py"), *base, "--column", "3"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stderr.strip().count("\n") == 0
    assert proc.stderr.startswith("error: ") and "--column 3 does not exist" in proc.stderr
    assert not out.exists()


# ----- interrupts -----------------------------------------------------------------------------------------------
def test_ctrl_c_writes_finished_episodes_as_partial_and_leaves_output_untouched(work, breakout_ckpt):
    out = work / "interrupted.npz"
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "evaluate_memento_buffer.py"), "--checkpoint", str(breakout_ckpt),
         "--num-episodes", "1000", "--num-envs", "2", "--max-episode-frames", "200", "--fidelity-states", "2",
         "--device", "cpu", "--progress-interval-s", "0.1", "--output", str(out)],
        cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.time() + 120
        for line in proc.stderr:
            if line.startswith("episodes ") and int(line.split()[1].split("/")[0]) >= 3:
                break
            assert time.time() < deadline
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-2000:]
    assert not out.exists() and not ev.summary_path(out).exists()
    buf = MementoBuffer.load(ev.partial_path(out))
    prov = buf.metadata["provenance"]
    assert prov["partial"] is True and 3 <= len(buf) < 1000
    index = prov["episodes"]["index"]
    assert index == sorted(set(index)) and index[0] == 0  # finished episodes, sorted by episode index
    assert json.loads(ev.summary_path(ev.partial_path(out)).read_text())["partial"] is True


def test_every_summary_key_is_documented_and_paths_are_absolute(random_run):
    _, (path, summary) = random_run
    documented = {k.strip() for keys in buffer_summary.SUMMARY_KEYS for k in keys.split(",")}
    assert set(summary) <= documented, set(summary) - documented
    assert Path(summary["buffer"]).is_absolute() and Path(summary["checkpoint"]).is_absolute()
    assert Path(summary["buffer"]) == Path(path).resolve()


def test_fire_after_life_loss_relaunches_the_ball_of_an_agent_that_never_fires(work, breakout_ckpt):
    """Issue 17.5: a NOOP-only Breakout agent idles to the frame cap after its first lost life (App. B); with
    --fire-after-life-loss its games end by game over, and the summary counts the idle time of capped games."""
    outcomes = {}
    for fire in (False, True):
        envs = make_vector_env(BREAKOUT, 1, 0, episodic_life=False, clip_rewards=False, max_episode_frames=8000,
                               num_workers=0, fire_after_life_loss=fire)
        envs.reset()
        summed = 0.0
        for _ in range(2500):
            _, reward, term, trunc, info = envs.step(np.zeros(1, np.int64))
            summed += float(reward[0])
            if "episode" in info:
                outcomes[fire] = (bool(term[0]), bool(trunc[0]), float(info["episode"]["r"][0]), summed)
                break
        envs.close()
    assert outcomes[False][:2] == (False, True)  # never relaunched: truncated at the cap
    assert outcomes[True][:2] == (True, False)  # FIRE pressed for it: all lives lost, game over
    assert outcomes[True][2] == outcomes[True][3]  # the injected steps' rewards are in the step rewards
    _, (_, summary) = run_eval(work / "idle.npz", breakout_ckpt, num_episodes=2, max_episode_frames=2000)
    if summary["episodes_truncated"]:
        assert summary["truncated_idle_agent_steps"]["max"] > 0
