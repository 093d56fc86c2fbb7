"""The two controls that separate what the laterals transfer from width (issue 39): fresh_memento_wide (a fresh
network without laterals, as many trainable weights as Memento-PNN's new column with its adapters) and
random_column_pnn (Memento-PNN over the base column reset to its initialisation). Unit checks of pnn.py, then one
small real pipeline with --baselines on MinAtar Breakout: both controls get Memento-PNN's budget, buffer, seed and
score switch, and their whole-game agents compute what their trained models compute."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from memento_env import MementoBuffer
from pnn import (PNN, capacity_matched_layers, column_parameter_count, count_parameters, default_layers,
                 load_checkpoint, stack_columns, stack_over_untrained)

ROOT = Path(__file__).resolve().parents[1]
GAME = "MinAtar/Breakout-v1"
# (obs_shape, actions): MinAtar's five games (channels, 10, 10), Atari's Table 4.2 stack, an MLP column
SHAPES = [((4, 10, 10), 3), ((10, 10, 10), 6), ((6, 10, 10), 4), ((7, 10, 10), 3), ((4, 10, 10), 5),
          ((4, 84, 84), 4), ((4, 84, 84), 18), ((8,), 2)]


@pytest.mark.parametrize("obs_shape,actions", SHAPES)
@pytest.mark.parametrize("column", [2, 3])
def test_the_wide_column_trains_as_many_weights_as_memento_pnns_new_column(obs_shape, actions, column):
    pnn = PNN(obs_shape, actions, column)
    target = count_parameters(pnn).trainable
    wide = PNN(obs_shape, actions, 0)
    wide.add_column(layers=capacity_matched_layers(wide.arch, column))
    trainable = count_parameters(wide).trainable
    assert abs(trainable - target) <= 0.05 * target, (trainable, target)
    assert wide.num_columns == 1 and not wide.columns[0].policy_head.V  # no laterals
    # the analytic count is the built model's (it is what the width is solved from)
    assert column_parameter_count(pnn.arch, default_layers(pnn.arch), [default_layers(pnn.arch)] * (column - 1)) \
        == target


def test_seaquests_counts_are_the_issues():
    # 133,559 for the fresh network and 298,958 for Memento-PNN's column 2 with its adapters (MinAtar Seaquest)
    assert count_parameters(PNN((10, 10, 10), 6, 1)).trainable == 133_559
    assert count_parameters(PNN((10, 10, 10), 6, 2)).trainable == 298_958
    assert capacity_matched_layers(PNN((10, 10, 10), 6, 0).arch, 2)[-1][0] == 288  # fc 128 -> 288


def test_the_stacks_compute_what_their_models_compute():
    torch.manual_seed(0)
    shape, actions = (10, 10, 10), 6
    obs = (torch.rand(7, *shape) > 0.7).to(torch.uint8)
    base = PNN(shape, actions, 1, seed=1)
    with torch.no_grad():  # a trained base: not its initialisation
        for p in base.parameters():
            p.add_(0.05 * torch.randn_like(p))
    wide = PNN(shape, actions, 0)
    wide.add_column(seed=2, layers=capacity_matched_layers(wide.arch, 2))
    logits, values, _ = stack_columns(base, wide).forward_all_columns(obs)
    torch.testing.assert_close(logits[0], base(obs, 0)[0])
    torch.testing.assert_close(logits[1], wide(obs, 0)[0])

    top = PNN.from_checkpoint({"model": {"architecture": base.architecture(), "state_dict": base.state_dict()}})
    top.reinitialise_columns(seed=1)
    assert all(torch.equal(a, b) for a, b in zip(top.parameters(), PNN(shape, actions, 1, seed=1).parameters()))
    assert not torch.equal(top.columns[0].blocks[1].W.weight, base.columns[0].blocks[1].W.weight)
    top.add_column(seed=1, alpha_init=1.0)
    with torch.no_grad():
        for p in top.columns[1].parameters():
            p.add_(0.05 * torch.randn_like(p))
    stacked = stack_over_untrained(base, top)
    logits, values, features = stacked.forward_all_columns(obs)
    assert logits.shape[0] == 2 and len(features) == 2 and stacked.acting_columns == [0, 2]
    torch.testing.assert_close(logits[0], base(obs, 0)[0])
    torch.testing.assert_close(logits[1], top(obs, 1)[0])
    torch.testing.assert_close(values[1], top(obs, 1)[1])
    again = PNN.from_checkpoint({"model": {"architecture": stacked.architecture(), "state_dict": stacked.state_dict()}})
    assert again.acting_columns == [0, 2]


def test_the_control_flags_are_refused_outside_their_mode(tmp_path):
    for flags, says in ((["--capacity-of-column", "2"],
                         "--capacity-of-column 2: expected K >= 2 with --memento-buffer"),
                        (["--untrained-earlier-columns"], "--untrained-earlier-columns needs --init-checkpoint")):
        run = subprocess.run([sys.executable, str(ROOT / "ppo_pnn_memento.py"), "--env-id", GAME, *flags,
                              "--total-timesteps", "64", "--wandb-mode", "disabled"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
        assert run.returncode != 0 and says in run.stderr, run.stderr[-1000:]
        assert "Traceback" not in run.stderr and not (tmp_path / "runs").exists()


TRAIN_ARGS = ("--num-envs 4 --num-steps 16 --num-minibatches 2 --update-epochs 1 --score-window-episodes 4 "
              "--save-every-updates 1 --wandb-mode disabled --torch-threads 1")


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    out = tmp_path_factory.mktemp("controls") / "breakout"
    argv = [sys.executable, str(ROOT / "pipeline.py"), "--env-id", GAME, "--contexts", "2", "--baselines",
            "--base-timesteps", "256", "--context-timesteps", "192", "--eval-episodes", "4", "--select-episodes", "2",
            "--whole-games", "4", "--out", str(out), f"--train-args={TRAIN_ARGS}", "--no-report",
            "--context-train-args=--alpha-init 1", "--controls", "fresh_memento_wide", "random_column_pnn",
            "--probe-args=--episodes-per-context 4 --max-steps-per-episode 20 --epochs 20 --num-envs 2",
            "--eval-args=--num-envs 2 --allow-large-epsilon --epsilon 0.5 --torch-threads 1"]
    run = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    return out, json.loads((out / "pipeline.json").read_text())


def flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_the_controls_get_memento_pnns_budget_buffer_seed_and_adapters_start(pipeline):
    out, record = pipeline
    command = {name: stage["argv"] for name, stage in record["stages"].items() if stage.get("argv")}
    pnn = command["c2_memento_pnn_s1"]
    for control in ("c2_fresh_memento_wide_s1", "c2_random_column_pnn_s1"):
        cmd = command[control]
        for name in ("--total-timesteps", "--memento-buffer", "--seed", "--alpha-init", "--env-id"):
            assert flag(cmd, name) == flag(pnn, name), (control, name)
        args = json.loads((out / "runs" / control / "args.json").read_text())
        assert args["total_timesteps"] == 192 and args["seed"] == 1
    assert flag(command["c2_random_column_pnn_s1"], "--init-checkpoint") == flag(pnn, "--init-checkpoint")
    assert flag(command["c2_fresh_memento_wide_s1"], "--init-checkpoint") is None

    memento_pnn = load_checkpoint(out / "runs/c2_memento_pnn_s1/latest.pt")
    wide = load_checkpoint(out / "runs/c2_fresh_memento_wide_s1/latest.pt")
    random_pnn = load_checkpoint(out / "runs/c2_random_column_pnn_s1/latest.pt")
    for ckpt in (wide, random_pnn):  # the same Memento states, the same agent steps
        assert ckpt["lineage"]["memento_buffer_sha256"] == memento_pnn["lineage"]["memento_buffer_sha256"]
        assert ckpt["train_state"]["global_step"] == memento_pnn["train_state"]["global_step"]
    assert wide["mode"] == "fresh_memento_wide" and random_pnn["mode"] == "random_column_pnn"
    target = count_parameters(PNN.from_checkpoint(memento_pnn)).trainable
    widened = PNN.from_checkpoint(wide)
    assert abs(widened.num_columns - 1) == 0 and abs(count_parameters(widened).trainable - target) <= 0.05 * target


def test_the_untrained_column_is_the_bases_initialisation_not_the_base(pipeline):
    out, record = pipeline
    chosen = record["selections"]["c1"]["checkpoint"]
    base = PNN.from_checkpoint(load_checkpoint(out / chosen))
    random_pnn = PNN.from_checkpoint(load_checkpoint(out / "runs/c2_random_column_pnn_s1/latest.pt"))
    memento_pnn = PNN.from_checkpoint(load_checkpoint(out / "runs/c2_memento_pnn_s1/latest.pt"))
    untrained = random_pnn.columns[0].state_dict()
    trained = base.columns[0].state_dict()
    assert any(not torch.equal(untrained[k], trained[k]) for k in trained), "the untrained column is the base's"
    initial = PNN(base.obs_shape, base.num_actions, 1, seed=1).columns[0].state_dict()
    assert all(torch.equal(untrained[k], initial[k]) for k in initial)  # seed 1's initialisation, never trained
    assert all(torch.equal(v, trained[k]) for k, v in memento_pnn.columns[0].state_dict().items())


def test_the_controls_whole_games_use_memento_pnns_switch(pipeline):
    out, _ = pipeline
    switch = {a: MementoBuffer.load(out / f"whole_games/{a}_s1.npz").metadata["provenance"]
              for a in ("memento_pnn_score", "fresh_memento_wide_score", "random_column_pnn_score")}
    for agent in ("fresh_memento_wide_score", "random_column_pnn_score"):
        assert switch[agent]["column_policy"] == "score"
        assert switch[agent]["switch_scores"] == switch["memento_pnn_score"]["switch_scores"]
        assert ([b["sha256"] for b in switch[agent]["context_buffers"]]
                == [b["sha256"] for b in switch["memento_pnn_score"]["context_buffers"]])
        assert switch[agent]["seed"] == switch["memento_pnn_score"]["seed"]
    stacked = load_checkpoint(out / "whole_games/random_column_pnn_score_s1.pt")
    assert stacked["model"]["architecture"]["acting_columns"] == [1, 3]
    shares = json.loads((out / "whole_games/random_column_pnn_score_s1.summary.json").read_text())["column_share"]
    assert len(shares) == 2  # the base column and the new one: the untrained column never acts
    games = json.loads((out / "whole_games.json").read_text())
    text = json.dumps(games)
    assert "fresh_memento_wide_score" in text and "random_column_pnn_score" in text
