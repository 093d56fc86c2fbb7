"""Bases as replicates (pipeline.py --replicates) on a real MinAtar game with tiny budgets: one pipeline per base
seed, each with its own selection and buffer, compared agents (the no-laterals control included) at a budget that
is a multiple of the base checkpoint's steps, the same whole games for every agent and replicate; a base without a
plateau left out (exit 3); replicates.py's paired tables from those files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from memento_env import MementoBuffer
from pnn import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
GAME = "MinAtar/Breakout-v1"
# 64 agent steps per update; a plateau check every 64 steps that always passes (an improvement of 1000% would
# still count as a plateau), checked from the second window on, so each base stops at its second check: 192 steps
PLATEAU_ARGS = "--plateau-window-steps 64 --plateau-min-improvement 10 --plateau-min-games 2 --candidate-every-steps -1"
TRAIN_ARGS = ("--num-envs 4 --num-steps 16 --num-minibatches 2 --update-epochs 1 --score-window-episodes 4 "
              "--save-every-updates 1 --wandb-mode disabled --torch-threads 1")
EVAL_ARGS = "--num-envs 2 --allow-large-epsilon --epsilon 0.5 --torch-threads 1"


def pipeline_argv(out: Path, *extra: str, train_args: str = f"{TRAIN_ARGS} {PLATEAU_ARGS}") -> list[str]:
    return [sys.executable, str(ROOT / "pipeline.py"), "--env-id", GAME, "--contexts", "2", "--baselines",
            "--base-timesteps", "1024", "--context-budget-multiple", "1.5", "--eval-episodes", "4",
            "--select-episodes", "2", "--whole-games", "5", "--out", str(out), f"--train-args={train_args}",
            "--probe-args=--episodes-per-context 4 --max-steps-per-episode 20 --epochs 20 --num-envs 2",
            f"--eval-args={EVAL_ARGS}", *extra]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("replicates") / "breakout"
    run = subprocess.run(pipeline_argv(out, "--replicates", "--base-seeds", "1", "2", "--games-at-once", "2",
                                       "--no-report"), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    report = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(out), "--bootstrap-resamples", "200"],
                            capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stdout[-2000:] + report.stderr[-2000:]
    return out, report


def test_each_base_has_its_own_checkpoint_buffer_and_compared_agents(sweep):
    out, _ = sweep
    record = json.loads((out / "replicates_sweep.json").read_text())
    assert {k: v["status"] for k, v in record["games"].items()} == {"1": "done", "2": "done"}
    buffers = []
    for seed in (1, 2):
        sub = out / f"base_s{seed}"
        p = json.loads((sub / "pipeline.json").read_text())
        assert p["args"]["base_seeds"] == [seed] and p["args"]["seeds"] == [seed] and p["args"]["require_plateau"]
        c1 = p["selections"]["c1"]
        assert c1["chosen"] == f"c1_base_s{seed}" and c1["plateau_steps"][f"c1_base_s{seed}"] == 192
        buffer = MementoBuffer.load(sub / "buffers" / "c1_buffer.npz")
        assert buffer.metadata["provenance"]["checkpoint"].endswith(c1["checkpoint"])
        buffers.append(buffer)
        # every compared agent of the context gets 1.5x the base checkpoint's agent steps
        budget = int(round(1.5 * c1["checkpoint_agent_steps"]))
        for agent in ("memento_pnn", "memento", "base_final", "pnn_normal", "fresh_memento"):
            argv = p["stages"][f"c2_{agent}_s{seed}"]["argv"]
            assert argv[argv.index("--total-timesteps") + 1] == str(budget), agent
        # the no-laterals control: a fresh single column on the same Memento buffer, no checkpoint it starts from
        fresh = load_checkpoint(sub / "runs" / f"c2_fresh_memento_s{seed}" / "latest.pt")
        assert fresh["mode"] == "fresh_memento" and fresh["model"]["architecture"]["num_columns"] == 1
        assert fresh["lineage"]["parent_checkpoint"] is None
        assert fresh["lineage"]["memento_buffer_sha256"] == p["stages"]["c1_eval"]["outputs"]["buffers/c1_buffer.npz"]
        stacked = load_checkpoint(sub / "whole_games" / f"fresh_memento_score_s{seed}.pt")
        assert stacked["mode"] == "stacked" and stacked["model"]["architecture"]["num_columns"] == 2
    # two bases, two checkpoints: each buffer was made from its own base's checkpoint
    assert buffers[0].metadata["provenance"]["checkpoint_sha256"] != buffers[1].metadata["provenance"]["checkpoint_sha256"]


def test_the_report_pairs_the_same_games_across_agents_and_replicates(sweep):
    out, report = sweep
    result = json.loads((out / "replicates.json").read_text())
    assert result["replicate_seeds"] == [1, 2]
    assert "fresh_memento_score" in result["agents"]
    assert "memento_pnn_score_minus_fresh_memento_score" in result["pairs"]
    for agent, a in result["agents"].items():
        assert a["n_replicates"] == 2 and a["games_per_replicate"] == 5
        scores = [json.loads((out / f"base_s{s}" / "whole_games.json").read_text())["agents"][agent]["seeds"][str(s)]
                  for s in (1, 2)]
        assert a["replicate_means"] == pytest.approx([np.mean(x) for x in scores])
        assert a["mean"][1] <= a["mean"][0] <= a["mean"][2]
    pair = result["pairs"]["memento_pnn_score_minus_base_final"]
    x = np.array([result["agents"]["memento_pnn_score"]["replicate_means"]])
    y = np.array([result["agents"]["base_final"]["replicate_means"]])
    assert pair["difference"][0] == pytest.approx(float((x - y).mean()))
    assert pair["verdict"] in ("higher", "lower", "not distinguishable")
    md = (out / "replicates.md").read_text()
    assert "| 1 | done | 192 |" in md and "1.50x" in md and "fresh_memento_score" in md
    assert (out / "replicates.png").stat().st_size > 10_000
    curve = json.loads((out / "curves" / "base_s1" / "c2_memento_pnn_s1.json").read_text())
    assert any(k.startswith("pnn/alpha/") for k in curve) and len(curve["global_step"]) >= 2
    assert "memento_pnn_score - base_final" in report.stdout


def test_a_base_without_a_plateau_is_left_out(tmp_path):
    # the default plateau window (10M steps) is never reached in 256 steps: no plateau, nothing after the base
    out = tmp_path / "no_plateau"
    run = subprocess.run([*pipeline_argv(out, "--require-plateau", train_args=TRAIN_ARGS), "--base-timesteps", "256"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 3, run.stdout[-3000:] + run.stderr[-2000:]
    p = json.loads((out / "pipeline.json").read_text())
    assert p["stages"]["c1_base_s1"]["status"] == "done" and p["stages"]["c1_eval"]["status"] == "left_out"
    assert p["selections"]["c1"]["left_out"] == ["c1_base_s1"]
    assert not (out / "runs" / "c2_memento_pnn_s1").exists()
    assert "no base seed plateaued" in run.stdout


def test_context_3_pairs_memento_pnn_with_its_one_column_fewer_self_on_the_same_games(sweep, tmp_path):
    """replicates.py --context 3 reads whole_games_c3.json beside whole_games.json: context 2's Memento-PNN joins
    as memento_pnn_score_c2 (and C as base_checkpoint), paired game by game; another whole-game seed is refused."""
    import shutil

    out = tmp_path / "k3"
    shutil.copytree(sweep[0], out, ignore=shutil.ignore_patterns("runs", "whole_games", "buffers", "logs"))
    for s in (1, 2):
        c2 = json.loads((out / f"base_s{s}" / "whole_games.json").read_text())
        c3 = {**c2, "context": 3, "agents": {a: v for a, v in c2["agents"].items()
                                             if a not in ("base_checkpoint", "memento_pnn_learned")}}
        pnn = c3["agents"]["memento_pnn_score"]
        c3["agents"]["memento_pnn_score"] = {**pnn, "seeds": {k: [x + 1.0 for x in v] for k, v in pnn["seeds"].items()}}
        (out / f"base_s{s}" / "whole_games_c3.json").write_text(json.dumps(c3))
    run = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(out), "--context", "3",
                          "--bootstrap-resamples", "200"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads((out / "replicates_c3.json").read_text())
    assert result["context"] == 3 and {"memento_pnn_score_c2", "base_checkpoint"} <= set(result["agents"])
    pair = result["pairs"]["memento_pnn_score_minus_memento_pnn_score_c2"]
    assert pair["difference"] == pytest.approx([1.0, 1.0, 1.0]) and pair["verdict"] == "higher"
    assert result["agents"]["memento_pnn_score_c2"]["replicate_means"] == pytest.approx(
        json.loads((sweep[0] / "replicates.json").read_text())["agents"]["memento_pnn_score"]["replicate_means"])
    assert "context 3 (3 PNN columns)" in (out / "replicates_c3.md").read_text()
    assert (out / "replicates_c3.png").stat().st_size > 10_000
    c3_path = out / "base_s2" / "whole_games_c3.json"
    c3_path.write_text(json.dumps({**json.loads(c3_path.read_text()), "eval_seed": 7}))
    bad = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(out), "--context", "3"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "field 'eval_seed' is 1000, expected 7" in bad.stderr
