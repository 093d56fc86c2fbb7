"""The whole Memento-PNN pipeline from the shell, as README.md runs it, with tiny budgets on a real ROM:

stage 1 base -> buffer 1 -> column 2 from buffer 1 -> buffer 2 (column 2 from buffer 1's states) -> column 3,
plus the two baselines (Memento agent, continued base) from the same base checkpoint.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from memento_env import MementoBuffer, sha256_file
from pnn import PNN, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
GAME = "BreakoutNoFrameskip-v4"
# games capped at 400 emulator frames (~100 agent steps), so that games end within each run's 128 steps per env
TRAIN = ["--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "2",
         "--total-timesteps", "256", "--max-episode-frames", "400"]
EVAL = ["--num-episodes", "3", "--num-envs", "2", "--max-episode-frames", "400"]
UPDATE_KEYS = {"global_step", "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl",
               "losses/clipfrac", "losses/explained_variance", "ppo/kl_coeff", "charts/SPS", "pnn/column"}
EPISODE_KEYS = {"global_step", "charts/episodic_return", "charts/game_score", "charts/episodic_length"}


def sh(cwd, script, *flags):
    result = subprocess.run([sys.executable, str(ROOT / script), *flags], cwd=cwd, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, f"{script} failed:\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    return result


def train(cwd, run_name, *flags):
    sh(cwd, "ppo_pnn_memento.py", "--env-id", GAME, "--run-name", run_name, *TRAIN, *flags)
    run_dir = cwd / "runs" / run_name
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    updates = [r for r in records if "losses/policy_loss" in r]
    assert len(updates) == 2 and all(UPDATE_KEYS <= r.keys() for r in updates)
    episodes = [r for r in records if "charts/game_score" in r]
    assert episodes and all(EPISODE_KEYS <= r.keys() for r in episodes)
    assert list((run_dir / "wandb").glob("offline-run-*")), "no offline wandb run directory"
    return run_dir


def evaluate(cwd, checkpoint, output, *flags):
    sh(cwd, "evaluate_memento_buffer.py", "--checkpoint", str(checkpoint), *EVAL, "--output", str(output), *flags)
    assert json.loads(Path(output).with_suffix(".summary.json").read_text())
    # the buffer file must load without pickle, as any downstream job would read it
    with np.load(output, allow_pickle=False) as npz:
        assert len(npz.files) > 1
    return MementoBuffer.load(output)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("pipeline")
    base = train(cwd, "base")
    buffer1 = evaluate(cwd, base / "latest.pt", cwd / "buffer1.npz")
    column2 = train(cwd, "column2", "--init-checkpoint", str(base / "latest.pt"),
                    "--memento-buffer", str(cwd / "buffer1.npz"))
    buffer2 = evaluate(cwd, column2 / "latest.pt", cwd / "buffer2.npz", "--memento-buffer", str(cwd / "buffer1.npz"))
    column3 = train(cwd, "column3", "--init-checkpoint", str(column2 / "latest.pt"),
                    "--memento-buffer", str(cwd / "buffer2.npz"))
    return {"cwd": cwd, "base": base, "column2": column2, "column3": column3, "buffer1": buffer1,
            "buffer2": buffer2}


def test_final_checkpoint_has_three_columns_with_parents_bit_identical(pipeline):
    final = load_checkpoint(pipeline["column3"] / "latest.pt")
    model = PNN.from_checkpoint(final)
    assert model.num_columns == 3 and final["column"] == 3
    base = PNN.from_checkpoint(pipeline["base"] / "latest.pt")
    column2 = PNN.from_checkpoint(pipeline["column2"] / "latest.pt")
    for c, parent in ((0, base.columns[0]), (0, column2.columns[0]), (1, column2.columns[1])):
        for k, v in parent.state_dict().items():
            assert torch.equal(model.columns[c].state_dict()[k], v), (c, k)
    lineage = final["lineage"]
    assert lineage["mode"] == "memento_pnn" and lineage["parent_checkpoint"].endswith("column2/latest.pt")
    assert lineage["parent_lineage"]["parent_lineage"]["mode"] == "base"


def test_buffer_2_was_recorded_from_buffer_1_start_states(pipeline):
    buffer1, buffer2 = pipeline["buffer1"], pipeline["buffer2"]
    assert len(buffer1) == len(buffer2) == 3
    assert buffer1.metadata["provenance"]["column"] == 1 and buffer2.metadata["provenance"]["column"] == 2
    assert buffer2.metadata["provenance"]["source_buffer_sha256"]
    # every episode of buffer 2 started from a state of buffer 1: its start score is one of buffer 1's scores
    assert set(buffer2.start_game_scores) <= set(buffer1.game_scores)
    assert np.all(buffer2.game_scores >= buffer2.start_game_scores)
    assert np.all(buffer1.start_game_scores == 0)


def test_baselines_from_the_same_base_checkpoint(pipeline):
    cwd, base = pipeline["cwd"], pipeline["base"]
    memento = train(cwd, "memento", "--init-checkpoint", str(base / "latest.pt"),
                    "--memento-buffer", str(cwd / "buffer1.npz"), "--no-add-column")
    continued = train(cwd, "continued", "--init-checkpoint", str(base / "latest.pt"))
    for run_dir, mode in ((memento, "memento"), (continued, "continued_base")):
        ckpt = load_checkpoint(run_dir / "latest.pt")
        assert ckpt["mode"] == mode and ckpt["model"]["architecture"]["num_columns"] == 1
        assert ckpt["lineage"]["parent_checkpoint_sha256"] == sha256_file(base / "latest.pt")
