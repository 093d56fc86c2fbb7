"""Resuming ppo_pnn_memento.py runs on a real ROM: which flags a resume may change, a larger budget, a second
Ctrl-C in the middle of an update and a kill -9. After each, the resumed run's updates and metrics.jsonl equal the
uninterrupted run's (CPU, one torch thread: bit-identical)."""

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest

from pnn import load_checkpoint
import ppo_pnn_memento
from ppo_pnn_memento import Args, train
from training.run_bookkeeping import resume_args

ROOT = Path(__file__).resolve().parents[1]
GAME = "BreakoutNoFrameskip-v4"
# 2 envs x 32 steps per update; games capped at 300 frames, so that the resumed updates contain real resets that
# draw seeded no-ops; one torch thread, so that a subprocess computes exactly what this process does; a plateau
# check and a candidate checkpoint at every update (64 agent steps), so that the resumed ones are compared too
TINY = dict(env_id=GAME, num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2, max_episode_frames=300,
            wandb_mode="disabled", save_every_updates=1, torch_threads=1, plateau_window_steps=64,
            plateau_min_games=2, candidate_every_steps=64)
LOSSES = ("losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl", "losses/loss")


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def read_records(run_dir) -> list[dict]:
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def without_timing(records: list[dict], up_to_step: int) -> list[dict]:
    # wall-clock fields differ between any two runs; everything else must be equal
    return [{k: v for k, v in r.items() if k != "charts/SPS" and not k.startswith("perf/")}
            for r in records if r["global_step"] <= up_to_step]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """4 updates (256 agent steps) in one go: what every interrupted and resumed run must reproduce."""
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("uninterrupted"))
    try:
        summary = train(Args(**TINY, total_timesteps=256, exp_name="uninterrupted"))
        records = read_records(summary["run_dir"])
        assert any("charts/game_score" in r and r["global_step"] > 128 for r in records)  # resets after update 2
        return records
    finally:
        os.chdir(cwd)


def assert_reproduces(run_dir, uninterrupted, up_to_step):
    records = read_records(run_dir)
    update_steps = [r["global_step"] for r in records if "losses/loss" in r]
    assert update_steps == sorted(set(update_steps)), update_steps  # each update once, in order
    assert without_timing(records, up_to_step) == without_timing(uninterrupted, up_to_step)
    assert records[-1]["global_step"] == up_to_step
    assert any("plateau/boundary_step" in r for r in records)  # the plateau checks were compared too
    # one candidate checkpoint per update, each listed once, none lost or left over from the interrupted session
    names = [f"candidates/step_{step:09d}.pt" for step in update_steps]
    state = load_checkpoint(Path(run_dir) / "latest.pt")["train_state"]
    assert [c["path"] for c in state["candidates"]] == names
    assert sorted(f"candidates/{p.name}" for p in (Path(run_dir) / "candidates").iterdir()) == names


# ----- which flags a resume may change --------------------------------------------------------------------------
def test_resume_takes_the_runs_flags_and_only_the_changes_a_resume_may_make():
    saved = asdict(Args(**TINY, total_timesteps=128, learning_rate=1e-3))
    args = resume_args(Args(resume="runs/r/latest.pt", total_timesteps=192, wandb_group="g", num_envs=2), saved)
    assert args.total_timesteps == 192 and args.wandb_group == "g"  # allowed changes applied
    assert args.learning_rate == 1e-3 and args.num_envs == 2  # the default and an unchanged value keep the run's
    assert args.resume == "runs/r/latest.pt"
    # the plateau rule's flags and the candidates' cadence may change; how the run started may not
    changed = resume_args(Args(resume="runs/r/latest.pt", plateau_min_games=50, plateau_min_improvement=0.1,
                               candidate_every_steps=-1), saved)
    assert (changed.plateau_min_games, changed.plateau_min_improvement, changed.candidate_every_steps) == (50, 0.1, -1)
    with pytest.raises(SystemExit, match="--reset-optimizer is True"):
        resume_args(Args(resume="runs/r/latest.pt", reset_optimizer=True), saved)
    with pytest.raises(SystemExit) as refused:
        resume_args(Args(resume="runs/r/latest.pt", learning_rate=2.5e-4), saved)
    message = str(refused.value)
    assert message.startswith("error: --resume runs/r/latest.pt: --learning-rate is 0.00025") and "\n" not in message
    assert "args.learning_rate" in message and "--total-timesteps" in message
    # a checkpoint written before --kl-adaptation existed resumes with the rule it ran with
    old = {k: v for k, v in saved.items() if k != "kl_adaptation"}
    assert resume_args(Args(resume="old.pt"), old).kl_adaptation == "eq2.32"
    with pytest.raises(SystemExit, match=r"^error: --resume old.pt: field 'args.no_such_flag'"):
        resume_args(Args(resume="old.pt"), {**saved, "no_such_flag": 1})


def test_resume_with_a_larger_budget_continues_to_it(uninterrupted, capsys):
    short = train(Args(**TINY, total_timesteps=128, exp_name="short"))
    latest = Path(short["run_dir"]) / "latest.pt"
    resumed = train(Args(resume=str(latest), total_timesteps=192))  # extend the run by one update
    assert resumed["run_dir"] == short["run_dir"] and resumed["global_step"] == 192 and resumed["updates"] == 3
    update3 = [r for r in uninterrupted if "losses/loss" in r][2]
    for key in LOSSES:
        assert resumed[key] == update3[key], key
    assert_reproduces(short["run_dir"], uninterrupted, 192)
    assert load_checkpoint(latest)["args"]["total_timesteps"] == 192
    assert json.loads((Path(short["run_dir"]) / "args.json").read_text())["total_timesteps"] == 192
    last = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("done:", "interrupted:"))][-1]
    assert "this session 64 agent steps" in last and "run total 192 of 192 agent steps" in last, last


# ----- interrupted in the middle of an update -------------------------------------------------------------------
def test_second_ctrl_c_mid_sgd_keeps_the_last_finished_update(uninterrupted, monkeypatch):
    real_take_rows, calls = ppo_pnn_memento.take_rows, []

    def take_rows(batch, rows):  # 4 minibatches per update: call 10 is update 3's second SGD step
        calls.append(1)
        if len(calls) == 10:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C ...
            os.kill(os.getpid(), signal.SIGINT)  # ... and again: abort now
        return real_take_rows(batch, rows)
    monkeypatch.setattr(ppo_pnn_memento, "take_rows", take_rows)
    with pytest.raises(KeyboardInterrupt):
        train(Args(**TINY, total_timesteps=256, run_name="aborted"))
    monkeypatch.setattr(ppo_pnn_memento, "take_rows", real_take_rows)  # (undo() would also undo the chdir)
    latest = Path("runs/aborted/latest.pt")
    ckpt = load_checkpoint(latest)
    assert ckpt["update"] == 2 and ckpt["global_step"] == 128  # not update 3's half-done state
    assert max(r["global_step"] for r in read_records("runs/aborted")) > 128  # update 3's episodes were logged
    train(Args(resume=str(latest)))
    assert_reproduces("runs/aborted", uninterrupted, 256)


# a trainer run that hangs in update 4 (after its rollout, at GAE) and says so, to be killed there
HANG_IN_UPDATE_4 = """
import sys, time, tyro
from pathlib import Path
import ppo_pnn_memento as trainer
real_gae, calls = trainer.compute_gae, []
def compute_gae(*args):
    calls.append(1)
    if len(calls) == 4:
        Path("in_update_4").touch()
        time.sleep(600)
    return real_gae(*args)
trainer.compute_gae = compute_gae
trainer.train(tyro.cli(trainer.Args, args=sys.argv[1:]))
"""


def test_kill_9_mid_update_then_resume_writes_each_record_once(uninterrupted, capsys):
    flags = ["--env-id", GAME, "--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2", "--update-epochs",
             "2", "--max-episode-frames", "300", "--wandb-mode", "disabled", "--torch-threads", "1",
             "--total-timesteps", "256", "--save-every-updates", "2", "--run-name", "killed",
             "--plateau-window-steps", "64", "--plateau-min-games", "2", "--candidate-every-steps", "64"]
    run = subprocess.Popen([sys.executable, "-c", HANG_IN_UPDATE_4, *flags], env={**os.environ, "PYTHONPATH": str(ROOT)},
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not Path("in_update_4").exists():
            assert run.poll() is None and time.time() < deadline, run.stderr.read() if run.poll() else "timeout"
            time.sleep(0.05)
    finally:
        os.kill(run.pid, signal.SIGKILL)
        run.wait()
    ckpt = load_checkpoint("runs/killed/latest.pt")
    assert ckpt["update"] == 2 and ckpt["global_step"] == 128
    updates_logged = [r["global_step"] for r in read_records("runs/killed") if "losses/loss" in r]
    assert updates_logged == [64, 128, 192]  # update 3 was logged after the last latest.pt: it is run again
    assert Path("runs/killed/candidates/step_000000192.pt").exists()  # and wrote a candidate that latest.pt lacks
    train(Args(resume="runs/killed/latest.pt"))
    assert "deleted 1 candidate checkpoint(s) past step 128 (candidates/step_000000192.pt" in capsys.readouterr().out
    assert_reproduces("runs/killed", uninterrupted, 256)
