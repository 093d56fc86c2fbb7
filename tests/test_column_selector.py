"""Whole-game play with a K-column agent: the score and learned column selectors (column_selector.py) and the
evaluator's --policy score|learned, on MinAtar games with real checkpoints and buffers."""

from pathlib import Path

import numpy as np
import pytest
import torch

import evaluate_memento_buffer as ev
from evaluation import column_selector as cs
from games import game_backends as gb
import memento_env as me
from pnn import PNN, save_checkpoint

BREAKOUT, FREEWAY = "MinAtar/Breakout-v1", "MinAtar/Freeway-v1"


def buffer_of_states(path: Path, env_id: str, actions, num_envs: int = 4, seed: int = 0, game_score=None) -> Path:
    """States reached by playing `actions` (one per step, all envs); `game_score` overrides their scores."""
    envs = gb.make_vector_env(env_id, num_envs, seed, clip_rewards=False)
    envs.reset(seed=seed)
    for a in actions:
        envs.step(np.full(num_envs, a))
    states = envs.clone_states(list(range(num_envs)))
    if game_score is not None:
        states = [{**s, "game_score": float(game_score)} for s in states]
    me.MementoBuffer.from_states(states, [0.0] * num_envs, envs.env_info, {"source": "test"}).save(path)
    envs.close()
    return path


def two_column_checkpoint(path: Path, env_id: str, buffer1: Path, seed: int = 0) -> Path:
    envs = gb.make_vector_env(env_id, 1, 0)
    info = envs.env_info
    model = PNN(envs.single_observation_space.shape, envs.single_action_space.n, 2, seed=seed)
    envs.close()
    lineage = {"mode": "memento_pnn", "memento_buffer": str(buffer1), "memento_buffer_sha256": me.sha256_file(buffer1),
               "parent_lineage": {"mode": "base"}}
    save_checkpoint(path, model, env=info, column=2, lineage=lineage)
    return path


def test_score_selector_switches_at_the_boundaries_and_never_back():
    selector = cs.ScoreSelector([5.0, 10.0], num_slots=2)
    selector.begin([0, 1])
    active = np.ones(2, bool)
    seen = [selector.choose(None, np.array([s, 0.0]), active).copy() for s in (0, 3, 5, 4, 9, 12, 2)]
    assert [a[0] for a in seen] == [0, 0, 1, 1, 1, 2, 2]  # never back, even when the score were to drop
    assert all(a[1] == 0 for a in seen)
    selector.begin([0])  # a new game starts in context 1
    assert selector.choose(None, np.array([0.0, 0.0]), active)[0] == 0


def test_learned_selector_hysteresis():
    probe = {"weight": torch.tensor([[1.0], [-1.0]]), "bias": torch.zeros(2), "mean": torch.zeros(1),
             "std": torch.ones(1)}
    selector = cs.LearnedSelector(probe, patience=3, num_slots=1)
    selector.begin([0])
    active = np.ones(1, bool)
    # the probe says column 2 (feature < 0) twice, then column 1, then column 2 three times in a row
    out = [int(selector.choose(torch.tensor([[f]]), None, active)[0]) for f in (-1, -1, 1, -1, -1, -1, 1)]
    assert out == [0, 0, 0, 0, 0, 1, 1]


@pytest.fixture(scope="module")
def freeway(tmp_path_factory):
    work = tmp_path_factory.mktemp("selector")
    # context 2 = states after 60 steps of UP: the chicken far up the road; context 1 = game starts (bottom)
    buffer1 = buffer_of_states(work / "freeway_b1.npz", FREEWAY, [1] * 60, num_envs=6)
    return work, buffer1, two_column_checkpoint(work / "freeway_c2.pt", FREEWAY, buffer1)


@pytest.fixture(scope="module")
def freeway_selector(freeway):
    """The probe of the Freeway checkpoint, trained once by column_selector.py's own entry point."""
    work, _, ckpt = freeway
    args = cs.Args(checkpoint=str(ckpt), output=str(work / "selector.pt"), episodes_per_context=12,
                   max_steps_per_episode=15, num_envs=4, epochs=300, max_episode_frames=15)
    return cs.train_selector(args), work / "selector.pt"


def test_learned_selector_separates_two_clearly_different_contexts(freeway, freeway_selector):
    work, buffer1, ckpt = freeway
    provenance, _ = freeway_selector
    assert provenance["held_out_balanced_accuracy"] >= 0.9
    assert provenance["shuffled_label_control_accuracy"] <= 0.75  # the labels, not the probe's capacity
    assert provenance["buffers"][0]["sha256"] == me.sha256_file(buffer1)
    probe = cs.load_probe(work / "selector.pt", me.sha256_file(ckpt))
    assert probe["num_columns"] == 2


def test_whole_game_play_with_the_score_selector(tmp_path):
    buffer1 = buffer_of_states(tmp_path / "b1.npz", BREAKOUT, [0] * 5, game_score=1.0)  # boundary: score 1
    ckpt = two_column_checkpoint(tmp_path / "c2.pt", BREAKOUT, buffer1)
    setup = ev.prepare(ev.Args(checkpoint=str(ckpt), output=str(tmp_path / "whole.npz"), policy="score",
                               num_episodes=32, num_envs=4, epsilon=1.0, allow_large_epsilon=True, device="cpu",
                               max_episode_frames=400, fidelity_states=2))
    results, stats = ev.evaluate(setup, record_trajectories=True, progress=False)
    path, summary = ev.finish(setup, results, stats)
    assert summary["column_policy"] == "score" and len(summary["per_episode"]) == 32
    switched = 0
    for r, row in zip(results, summary["per_episode"]):
        assert sum(r.column_steps) == r.agent_steps and abs(sum(row["column_share"]) - 1.0) < 1e-9
        score = np.concatenate([[0.0], np.cumsum(r.rewards)])  # game score after t steps
        first = int(np.argmax(score >= 1.0)) if (score >= 1.0).any() else None
        if first is None or first >= r.agent_steps:  # never reached the boundary while acting: column 1 only
            assert r.switches == [] and r.column_steps[1] == 0
        else:  # one switch, at the first step whose score reached the boundary, and never back
            assert r.switches == [{"agent_step": first, "column": 2, "frame": first}]
            assert r.column_steps == [first, r.agent_steps - first]
            switched += 1
    assert switched >= 1  # a random Breakout agent scores 1 in some of 32 independent games


def test_bad_selector_inputs_are_one_line_errors(freeway, freeway_selector, tmp_path):
    work, buffer1, ckpt = freeway
    other = two_column_checkpoint(tmp_path / "other.pt", FREEWAY, buffer1, seed=1)  # other weights, other sha256
    _, selector = freeway_selector
    out = str(tmp_path / "o.npz")
    cases = {  # each refused before any episode (--num-episodes 2 bounds a regression)
        "names another checkpoint": ["--checkpoint", str(other), "--policy", "learned", "--selector",
                                     str(selector), "--output", out],  # a probe of another checkpoint
        "needs --selector": ["--checkpoint", str(ckpt), "--policy", "learned", "--output", out],
        "not found": ["--checkpoint", str(ckpt), "--policy", "score", "--context-buffers",
                      str(tmp_path / "missing.npz"), "--output", out],
        "drop --memento-buffer": ["--checkpoint", str(ckpt), "--policy", "score", "--memento-buffer",
                                  str(buffer1), "--output", out],
    }
    for needle, argv in cases.items():
        with pytest.raises(SystemExit) as e:
            ev.main([*argv, "--num-episodes", "2"])
        message = str(e.value.code)
        assert message.startswith("error: ") and "\n" not in message and needle in message, message
        assert not Path(out).exists()


def test_capture_video_writes_the_first_episodes_with_one_frame_per_step(tmp_path):
    buffer1 = buffer_of_states(tmp_path / "b1.npz", BREAKOUT, [0] * 5, game_score=1.0)
    ckpt = two_column_checkpoint(tmp_path / "c2.pt", BREAKOUT, buffer1)
    setup = ev.prepare(ev.Args(checkpoint=str(ckpt), output=str(tmp_path / "v.npz"), policy="score", num_episodes=3,
                               num_envs=2, epsilon=1.0, allow_large_epsilon=True, device="cpu",
                               max_episode_frames=100, fidelity_states=1, capture_video=2))
    results, stats = ev.evaluate(setup, progress=False)
    written = sorted((tmp_path / "videos").glob("*.mp4"))
    assert [p.name for p in written] == ["episode_0000.mp4", "episode_0001.mp4"]  # the first N episodes only
    from evaluation import videos

    for path, r in zip(written, results):
        assert videos.count_frames(path) == r.agent_steps  # one frame per agent step, reopened from disk
