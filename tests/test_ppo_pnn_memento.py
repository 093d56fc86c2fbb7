"""ppo_pnn_memento.py on real ROMs: the four modes, refusal of mismatched inputs, best.pt, run settings, resume,
and PPO learning."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from games.game_backends import make_vector_env
from memento_env import MementoBuffer, sha256_file
from pnn import PNN, load_checkpoint
import ppo_pnn_memento
from ppo_pnn_memento import Args, train

ROOT = Path(__file__).resolve().parents[1]
GAME = "BreakoutNoFrameskip-v4"
# tiny Atari budget: 2 updates of 2 envs x 32 steps, games capped at 600 frames so that some end
TINY = dict(env_id=GAME, num_envs=2, num_steps=32, num_minibatches=2, update_epochs=2, total_timesteps=128,
            max_episode_frames=600, wandb_mode="disabled", save_every_updates=1)


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # runs/ lands in the test's folder, as in a user's working directory


def random_play_buffer(path, env_id=GAME, num_states=4, steps=40, seed=3, made_from=None, column=1):
    """A Memento buffer of mid-game states reached by random play; with `made_from` (a checkpoint path) its
    provenance names that checkpoint and `column`, as evaluate_memento_buffer.py writes it."""
    envs = make_vector_env(env_id, num_states, seed=seed)
    try:
        envs.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for _ in range(steps):
            envs.step(rng.integers(0, envs.single_action_space.n, num_states))
        states = envs.clone_states(list(range(num_states)))
        provenance = {"source": "test random play"}
        if made_from is not None:
            provenance.update(checkpoint=str(made_from), checkpoint_sha256=sha256_file(made_from), column=column)
        MementoBuffer.from_states(states, [s["episode_return"] for s in states], envs.env_info,
                                  provenance).save(path)
    finally:
        envs.close()
    return str(path)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("base"))
    try:
        summary = train(Args(**TINY, exp_name="base"))
        return {**summary, "run_dir": str(Path(summary["run_dir"]).resolve())}
    finally:
        os.chdir(cwd)


def test_base_run_writes_checkpoints_metrics_and_args(base_run):
    run_dir = Path(base_run["run_dir"])
    assert base_run["mode"] == "base" and base_run["global_step"] == 128 and base_run["updates"] == 2
    ckpt = load_checkpoint(run_dir / "latest.pt")
    assert ckpt["column"] == 1 and ckpt["global_step"] == 128 and ckpt["update"] == 2
    assert ckpt["env"]["env_id"] == GAME and ckpt["model"]["architecture"]["num_columns"] == 1
    assert {"optimizer", "kl_coeff", "rng", "lineage", "args", "env_states"} <= ckpt.keys()
    assert len(ckpt["env_states"]) == 2
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    updates = [r for r in records if "losses/policy_loss" in r]
    assert len(updates) == 2 and [r["global_step"] for r in updates] == [64, 128]
    for key in ("losses/value_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
                "losses/explained_variance", "ppo/kl_coeff", "charts/SPS", "pnn/column"):
        assert key in updates[0]
    assert json.loads((run_dir / "args.json").read_text())["num_envs"] == 2


def test_memento_pnn_adds_a_column_and_keeps_the_parent_bit_identical(base_run):
    buffer = random_play_buffer("buffer.npz", made_from=f"{base_run['run_dir']}/latest.pt")
    parent = load_checkpoint(Path(base_run["run_dir"]) / "latest.pt")
    summary = train(Args(**TINY, exp_name="mpnn", init_checkpoint=f"{base_run['run_dir']}/latest.pt",
                         memento_buffer=buffer))
    assert summary["mode"] == "memento_pnn" and summary["column"] == 2 and summary["frozen_columns_unchanged"]
    ckpt = load_checkpoint(Path(summary["run_dir"]) / "latest.pt")
    model = PNN.from_checkpoint(ckpt)
    assert model.num_columns == 2 and ckpt["column"] == 2
    for k, v in model.columns[0].state_dict().items():
        assert torch.equal(v, parent["model"]["state_dict"][f"columns.0.{k}"]), k
    # the new column was trained: it differs from a fresh column with the same seed
    fresh = PNN.from_checkpoint(parent)
    fresh.add_column(seed=1)
    assert not all(torch.equal(v, fresh.columns[1].state_dict()[k]) for k, v in model.columns[1].state_dict().items())
    assert ckpt["lineage"]["mode"] == "memento_pnn" and len(ckpt["lineage"]["memento_buffer_sha256"]) == 64
    assert ckpt["lineage"]["foreign_buffer"] is False  # the buffer was made from the parent's column 1
    records = [json.loads(line) for line in (Path(summary["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
    assert any(k.startswith("pnn/alpha/") for k in records[-1])


def test_memento_agent_and_continued_base_keep_one_column(base_run):
    buffer = random_play_buffer("buffer.npz")  # no checkpoint provenance: a deliberate foreign buffer
    memento = train(Args(**TINY, exp_name="memento", init_checkpoint=f"{base_run['run_dir']}/latest.pt",
                         memento_buffer=buffer, add_column=False, allow_foreign_buffer=True))
    assert load_checkpoint(Path(memento["run_dir"]) / "latest.pt")["lineage"]["foreign_buffer"] is True
    continued = train(Args(**TINY, exp_name="cont", init_checkpoint=f"{base_run['run_dir']}/latest.pt"))
    parent = load_checkpoint(Path(base_run["run_dir"]) / "latest.pt")["model"]["state_dict"]
    for summary, mode in ((memento, "memento"), (continued, "continued_base")):
        ckpt = load_checkpoint(Path(summary["run_dir"]) / "latest.pt")
        assert summary["mode"] == mode and ckpt["model"]["architecture"]["num_columns"] == 1
        state = ckpt["model"]["state_dict"]
        assert not all(torch.equal(state[k], parent[k]) for k in parent)  # the one column kept training
        assert ckpt["lineage"]["parent_checkpoint"].endswith("latest.pt")
        assert ckpt["lineage"]["optimizer_and_kl_coeff"] == "continued"  # both keep the parent's column: its Adam
        assert ckpt["args"]["add_column"] is False  # what the unset --add-column resolved to


def run_script(*flags):
    return subprocess.run([sys.executable, str(ROOT / "ppo_pnn_memento.py"), *flags], capture_output=True,
                          text=True, timeout=300)


def test_mismatched_checkpoint_and_buffer_are_refused_before_any_step(base_run):
    pong_buffer = random_play_buffer("pong.npz", env_id="PongNoFrameskip-v4", num_states=2, steps=5)
    result = run_script("--init-checkpoint", f"{base_run['run_dir']}/latest.pt", "--memento-buffer", pong_buffer,
                        "--wandb-mode", "disabled", "--num-envs", "2")
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "pong.npz" in last and "env_id" in last
    assert not Path("runs").exists()  # refused before a run folder (or any step) was made
    result = run_script("--init-checkpoint", f"{base_run['run_dir']}/latest.pt", "--env-id", "PongNoFrameskip-v4",
                        "--wandb-mode", "disabled")
    assert result.returncode != 0 and "env.env_id" in result.stderr.strip().splitlines()[-1]


def test_new_column_starts_from_alpha_init(base_run):
    # Sec. 3.1 sweeps alpha in {1, 0.1, 0.01}: --alpha-init must reach the column added to a 0.01 parent
    buffer = random_play_buffer("buffer.npz", made_from=f"{base_run['run_dir']}/latest.pt")
    summary = train(Args(**{**TINY, "total_timesteps": 64}, exp_name="alpha1", alpha_init=1.0,
                         init_checkpoint=f"{base_run['run_dir']}/latest.pt", memento_buffer=buffer))
    ckpt = load_checkpoint(Path(summary["run_dir"]) / "latest.pt")
    assert ckpt["model"]["architecture"]["column_alpha_inits"] == [0.01, 1.0]
    update1 = [json.loads(line) for line in (Path(summary["run_dir"]) / "metrics.jsonl").read_text().splitlines()
               if "losses/loss" in line][0]
    alphas = [v for k, v in update1.items() if k.startswith("pnn/alpha/")]
    assert alphas and all(abs(a - 1.0) < 0.01 for a in alphas), alphas  # after 4 Adam steps of lr 5e-5


def test_buffer_must_come_from_the_checkpoints_last_column_or_its_lineage(base_run):
    base = f"{base_run['run_dir']}/latest.pt"
    other = Path("other.pt")
    other.write_bytes(b"another checkpoint")
    cases = [("foreign.npz", dict(made_from=other), "provenance.checkpoint_sha256"),
             ("column2.npz", dict(made_from=base, column=2), "provenance.column"),
             ("random.npz", {}, "provenance.checkpoint_sha256")]
    for name, made, field in cases:
        buffer = random_play_buffer(name, num_states=2, steps=5, **made)
        with pytest.raises(SystemExit) as refused:
            train(Args(**TINY, init_checkpoint=base, memento_buffer=buffer))
        message = str(refused.value)
        assert message.startswith("error: ") and "\n" not in message, message
        assert name in message and base in message and field in message and "--allow-foreign-buffer" in message
    assert not Path("runs").exists()  # refused before a run folder (or any step) was made
    # a continued base run descends from `base`: base's buffer belongs to it (its column 1 plateaued there)
    continued = train(Args(**{**TINY, "total_timesteps": 64}, exp_name="continued", init_checkpoint=base))
    buffer = random_play_buffer("base.npz", num_states=2, steps=5, made_from=base)
    summary = train(Args(**{**TINY, "total_timesteps": 64}, exp_name="from_continued", memento_buffer=buffer,
                         init_checkpoint=f"{continued['run_dir']}/latest.pt", add_column=False))
    assert load_checkpoint(Path(summary["run_dir"]) / "latest.pt")["lineage"]["foreign_buffer"] is False


def read_records(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def test_best_pt_waits_for_a_full_score_window():
    # games capped at 200 frames (50 agent steps): each of the 2 envs finishes 2 to 3 games in 128 steps
    cfg = {**TINY, "max_episode_frames": 200}
    never_full = train(Args(**cfg, exp_name="never_full", score_window_episodes=1000))
    run_dir = Path(never_full["run_dir"])
    assert [r for r in read_records(run_dir) if "charts/game_score" in r]  # games did finish ...
    assert not (run_dir / "best.pt").exists() and never_full["best_update"] is None  # ... but no best.pt
    full = train(Args(**cfg, exp_name="full", score_window_episodes=2))
    best = load_checkpoint(Path(full["run_dir"]) / "best.pt")
    assert len(best["train_state"]["recent_scores"]) == 2


def test_run_settings_reach_torch_wandb_and_the_env(monkeypatch, capsys):
    import wandb
    seen = {}
    real_init = wandb.init
    monkeypatch.setattr(wandb, "init", lambda **kw: seen.update(kw) or real_init(**kw))
    threads = torch.get_num_threads()
    torch.set_num_threads(3)  # not the run's 1 (tests/conftest.py starts every test process with 1)
    used = []  # torch's thread count inside the update (GAE runs between the rollout and the SGD)
    real_gae = ppo_pnn_memento.compute_gae
    monkeypatch.setattr(ppo_pnn_memento, "compute_gae", lambda *a: used.append(torch.get_num_threads()) or real_gae(*a))
    # offline: --wandb-mode disabled starts no wandb run at all (tests/test_minatar.py: not even its import)
    train(Args(**{**TINY, "total_timesteps": 64, "wandb_mode": "offline"}, torch_threads=1, wandb_group="asterix",
               wandb_job_type="train_c1"))
    restored = torch.get_num_threads()
    torch.set_num_threads(threads)
    assert set(used) == {1} and restored == 3  # set for the run, restored after it
    assert seen["group"] == "asterix" and seen["job_type"] == "train_c1"
    out = capsys.readouterr().out
    assert "/100 ep, " in out and " ep done)" in out  # the window and the episodes done, not one number
    assert "this session 64 agent steps" in out and "run total 64 of 64 agent steps" in out
    # MinAtar's benchmark settings go to MinAtar ids only (Atari envs take no such arguments)
    calls = []

    def spy(env_id, *args, **kwargs):
        calls.append(kwargs)
        raise RuntimeError("stop after make_vector_env")
    monkeypatch.setattr(ppo_pnn_memento, "make_vector_env", spy)
    for env_id in ("MinAtar/Breakout-v1", GAME):
        with pytest.raises(RuntimeError):
            train(Args(env_id=env_id, wandb_mode="disabled", minatar_sticky_action_prob=0.0,
                       minatar_difficulty_ramping=False))
    assert calls[0]["sticky_action_prob"] == 0.0 and calls[0]["difficulty_ramping"] is False
    assert "sticky_action_prob" not in calls[1] and "difficulty_ramping" not in calls[1]


@pytest.fixture
def one_torch_thread():
    # a 64-unit MLP: a second thread only spin-waits (10,240 steps took 9.8 s with 1 thread, 142 s with 2 on a
    # loaded 2-core VM), and the learning check must not depend on what else the machine runs
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def test_ppo_learns_cartpole(one_torch_thread):
    summary = train(Args(env_id="CartPole-v1", num_envs=8, num_steps=128, num_minibatches=4, update_epochs=10,
                         total_timesteps=98_304, learning_rate=2.5e-3, anneal_lr=True, clip_coef=0.2,
                         kl_coeff=0.0, ent_coef=0.0, vf_coef=0.5, vf_clip=10.0, max_grad_norm=0.5,
                         clip_rewards=False, score_window_episodes=20, wandb_mode="disabled", seed=1))
    assert summary["global_step"] <= 100_000
    records = [json.loads(line) for line in (Path(summary["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
    returns = np.array([r["charts/episodic_return"] for r in records if "charts/episodic_return" in r])
    mean_of_20 = np.convolve(returns, np.ones(20) / 20, mode="valid")  # mean return of 20 consecutive episodes
    assert mean_of_20[:10].max() < 100  # it starts near random play (~22) ...
    assert mean_of_20.max() >= 400, mean_of_20.max()  # ... and reaches a mean return >= 400 within 100k steps


# ----- the command line -------------------------------------------------------------------------------------------
def test_help_shows_the_sections_the_description_and_what_differs_from_cleanrl():
    result = subprocess.run([sys.executable, str(ROOT / "ppo_pnn_memento.py"), "--help"], capture_output=True,
                            text=True, timeout=120, env={**os.environ, "COLUMNS": "120"})
    assert result.returncode == 0, result.stderr
    out = result.stdout
    headings = ["run options", "stage options", "ppo options", "checkpoints options"]
    assert all(h in out for h in headings)
    assert [out.index(h) for h in headings] == sorted(out.index(h) for h in headings)
    assert "One script, eight modes" in out.split(headings[0])[0]  # the docstring is the description
    assert "{None}" not in out and "(default: None)" not in out  # no None types or defaults shown for unset flags
    assert out.count("(default: {env_id}__{exp_name}__{seed}__{unix time}") == 1
    section_of = {h: out.split(h)[1].split("options ─")[0] for h in headings}
    assert "--num-envs INT" in section_of["ppo options"]
    assert "--init-checkpoint PATH" in section_of["stage options"]
    assert "--stop-on-plateau" in section_of["checkpoints options"] and "--track" in section_of["run options"]
    text = " ".join(out.replace("│", " ").split())  # the help's words, without the boxes and line breaks
    assert "not CleanRL's --target-kl" in text  # a CleanRL-like name with another meaning says so
    # --add-column is a flag pair whose unset value depends on --memento-buffer, and the help says which
    assert "--add-column add a new PNN column" in text and "--no-add-column keep training" in text
    assert "(default: yes with --memento-buffer (Memento-PNN), no without (base final))" in text
    assert "{None,True,False}" not in out
    assert "Welch's t" in text and "two passing checks in a row" in text  # the plateau rule, in its flag's help
    for f in dataclasses.fields(Args):  # every field is a flag under its flat name (pipeline.py, README use them)
        assert f"--{f.name.replace('_', '-')}" in out, f.name


def test_command_line_keeps_flat_flags_and_takes_cleanrls_track_and_the_evaluators_device():
    assert ppo_pnn_memento.parse_args([]) == Args()
    args = ppo_pnn_memento.parse_args(["--track", "--num-envs", "4", "--wandb-project-name", "p", "--no-cuda",
                                       "--device", "cpu", "--mlp-hidden", "3", "4"])
    assert args == Args(wandb_mode="online", num_envs=4, wandb_project="p", cuda=False, device="cpu",
                        mlp_hidden=(3, 4))
    with pytest.raises(SystemExit, match=r"^error: --track logs to wandb online, --wandb-mode disabled"):
        ppo_pnn_memento.parse_args(["--track", "--wandb-mode", "disabled"])
    cases = [(dict(device="tpu"), "^error: --device 'tpu': expected auto, cpu, cuda or cuda:N$"),
             (dict(device="cuda", cuda=False), r"^error: --device cuda contradicts --no-cuda")]
    if not torch.cuda.is_available():
        cases.append((dict(device="cuda"), "^error: --device cuda: CUDA is not available on this machine$"))
    for flags, message in cases:
        with pytest.raises(SystemExit, match=message):
            train(Args(**TINY, **flags))
    assert not Path("runs").exists()  # refused before any run folder


# ----- continuing a column: its Adam state and beta go on (issue 20.4) --------------------------------------------
def first_adam_step(monkeypatch) -> dict:
    """Records the optimizer's state and lr just before its first step() of the next run."""
    seen, real_step = {}, torch.optim.Adam.step

    def step(self, *a, **k):
        if not seen:
            seen["lr"] = self.param_groups[0]["lr"]
            seen["state"] = [{k: v.clone() for k, v in self.state[p].items()} for p in self.param_groups[0]["params"]]
        return real_step(self, *a, **k)
    monkeypatch.setattr(torch.optim.Adam, "step", step)
    return seen


def test_a_continued_column_continues_its_adam_state_and_beta_unless_reset(base_run, monkeypatch):
    latest = f"{base_run['run_dir']}/latest.pt"
    parent = load_checkpoint(latest)
    parent_state = parent["optimizer"]["state"]
    assert parent["kl_coeff"] != 0.5  # the parent's beta moved from --kl-coeff: a continued beta is visible
    one_update = {**TINY, "total_timesteps": 64, "learning_rate": 1e-4}  # the parent ran at 5e-5
    seen = first_adam_step(monkeypatch)
    continued = train(Args(**one_update, exp_name="continued", init_checkpoint=latest))
    # the first update's first Adam step starts from the parent's moments and step count, at this run's lr
    assert seen["lr"] == 1e-4 and len(seen["state"]) == len(parent_state)
    for i, state in enumerate(seen["state"]):
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(state[key].cpu(), parent_state[i][key]), (i, key)
    ckpt = load_checkpoint(Path(continued["run_dir"]) / "latest.pt")
    assert float(ckpt["optimizer"]["state"][0]["step"]) == float(parent_state[0]["step"]) + 4  # 2 epochs x 2
    update1 = [r for r in read_records(continued["run_dir"]) if "losses/loss" in r][0]
    assert update1["ppo/kl_coeff"] == parent["kl_coeff"] and update1["charts/learning_rate"] == 1e-4
    assert ckpt["lineage"]["optimizer_and_kl_coeff"] == "continued"
    assert ckpt["lineage"]["kl_coeff_start"] == parent["kl_coeff"]
    # --reset-optimizer: the old behaviour, a fresh Adam and beta = --kl-coeff
    seen.clear()
    reset = train(Args(**one_update, exp_name="reset", init_checkpoint=latest, reset_optimizer=True))
    assert seen["state"] == [{} for _ in parent_state]  # no moments before the first step
    ckpt = load_checkpoint(Path(reset["run_dir"]) / "latest.pt")
    assert float(ckpt["optimizer"]["state"][0]["step"]) == 4
    assert [r for r in read_records(reset["run_dir"]) if "losses/loss" in r][0]["ppo/kl_coeff"] == 0.5
    assert ckpt["lineage"]["optimizer_and_kl_coeff"] == "reset" and ckpt["args"]["reset_optimizer"] is True
    assert json.loads((Path(reset["run_dir"]) / "args.json").read_text())["reset_optimizer"] is True


def test_a_continued_adam_state_must_belong_to_the_columns_parameters(base_run):
    parent = load_checkpoint(f"{base_run['run_dir']}/latest.pt")
    wrong_shape = {**parent, "optimizer": {**parent["optimizer"], "state": {
        **parent["optimizer"]["state"], 0: {**parent["optimizer"]["state"][0], "exp_avg": torch.zeros(3)}}}}
    no_optimizer = {k: v for k, v in parent.items() if k != "optimizer"}
    for name, ckpt, field in (("wrong_shape.pt", wrong_shape, "optimizer.state.0.exp_avg"),
                              ("no_optimizer.pt", no_optimizer, "field 'optimizer' missing")):
        torch.save(ckpt, name)
        with pytest.raises(SystemExit) as refused:
            train(Args(**TINY, init_checkpoint=name))
        message = str(refused.value)
        assert message.startswith(f"error: --init-checkpoint {name}: ") and "\n" not in message, message
        assert field in message and "--reset-optimizer" in message, message
    assert not Path("runs").exists()  # refused before a run folder (or any step) was made


def test_pnn_normal_adds_a_column_with_a_fresh_adam_on_the_normal_game(base_run):
    latest = f"{base_run['run_dir']}/latest.pt"
    summary = train(Args(**{**TINY, "total_timesteps": 64}, exp_name="pnn_normal", init_checkpoint=latest,
                         add_column=True))
    assert summary["mode"] == "pnn_normal" and summary["column"] == 2 and summary["frozen_columns_unchanged"]
    ckpt = load_checkpoint(Path(summary["run_dir"]) / "latest.pt")
    assert ckpt["mode"] == "pnn_normal" and ckpt["model"]["architecture"]["num_columns"] == 2
    lineage = ckpt["lineage"]
    assert lineage["mode"] == "pnn_normal" and lineage["memento_buffer"] is None
    assert lineage["parent_checkpoint"] == latest
    assert lineage["optimizer_and_kl_coeff"] == "new" and lineage["kl_coeff_start"] == 0.5
    assert float(ckpt["optimizer"]["state"][0]["step"]) == 4  # a fresh Adam over the new column's parameters only
    assert len(ckpt["optimizer"]["param_groups"][0]["params"]) == len(
        list(PNN.from_checkpoint(ckpt).trainable_parameters()))
    assert json.loads((Path(summary["run_dir"]) / "args.json").read_text())["add_column"] is True
    with pytest.raises(SystemExit, match=r"^error: --add-column needs --init-checkpoint"):
        train(Args(**TINY, add_column=True))


# ----- candidate checkpoints and the plateau rule in a real run ---------------------------------------------------
MINATAR = dict(env_id="MinAtar/Breakout-v1", num_envs=4, num_steps=32, num_minibatches=2, update_epochs=1,
               wandb_mode="disabled", save_every_updates=1, score_window_episodes=2)


def test_candidates_are_full_checkpoints_at_each_boundary_and_start_a_continued_run():
    summary = train(Args(**MINATAR, total_timesteps=640, run_name="cand", candidate_every_steps=256))
    run_dir = Path(summary["run_dir"])
    names = ["candidates/step_000000256.pt", "candidates/step_000000512.pt"]
    assert sorted(str(p.relative_to(run_dir)) for p in (run_dir / "candidates").iterdir()) == names
    state = load_checkpoint(run_dir / "latest.pt")["train_state"]
    assert [c["path"] for c in state["candidates"]] == names
    assert summary["candidates"] == [str(run_dir / n) for n in names]
    candidate = load_checkpoint(run_dir / names[1])
    assert candidate["global_step"] == 512 and {"optimizer", "kl_coeff", "lineage", "args"} <= candidate.keys()
    assert candidate["env_states"] is None  # a start for a new stage, not a resume point
    continued = train(Args(**{**MINATAR, "env_id": None}, total_timesteps=128, run_name="from_cand",
                           init_checkpoint=str(run_dir / names[1])))
    assert load_checkpoint(Path(continued["run_dir"]) / "latest.pt")["lineage"]["optimizer_and_kl_coeff"] == "continued"
    # 0 (the default): every --plateau-window-steps; -1: none
    every_window = train(Args(**MINATAR, total_timesteps=384, run_name="w", plateau_window_steps=128))
    assert [c["global_step"] for c in load_checkpoint(Path(every_window["run_dir"]) / "latest.pt")["train_state"][
        "candidates"]] == [128, 256, 384]
    train(Args(**MINATAR, total_timesteps=256, run_name="none", plateau_window_steps=128, candidate_every_steps=-1))
    assert not Path("runs/none/candidates").exists()


def test_the_plateau_rule_runs_on_the_runs_per_game_scores(capsys):
    # a bar of +10000% per window: every check that counts passes, so the second such check in a row is the plateau
    summary = train(Args(**MINATAR, total_timesteps=1290, run_name="plateau", plateau_window_steps=256,
                         plateau_min_games=2, plateau_min_improvement=100.0, candidate_every_steps=-1))
    state = load_checkpoint(Path(summary["run_dir"]) / "latest.pt")["train_state"]
    games = [r for r in read_records(summary["run_dir"]) if "charts/game_score" in r]
    # every finished game, with the step it ended at, is the rule's input
    assert state["game_steps"] == [r["global_step"] for r in games] and len(games) == state["episodes"] > 0
    assert state["game_scores"] == [r["charts/game_score"] for r in games]
    checks = state["plateau_checks"]
    assert [c["boundary_step"] for c in checks] == [512, 768, 1024, 1280]  # from the second window on
    for c in checks:  # each recorded check is the rule applied to the stored games
        assert c == dataclasses.asdict(ppo_pnn_memento.plateau_check(state["game_steps"], state["game_scores"],
                                                                     c["boundary_step"], 256, 2, 100.0))
    assert all(c["passed"] is not False for c in checks)
    first_pair = next(b["boundary_step"] for a, b in zip(checks, checks[1:]) if a["passed"] and b["passed"])
    assert summary["plateau_step"] == first_pair  # the update that ends at that boundary (256 = 2 updates)
    logged = [r for r in read_records(summary["run_dir"]) if "plateau/boundary_step" in r]
    assert [r["plateau/boundary_step"] for r in logged] == [512, 768, 1024, 1280]
    out = capsys.readouterr().out
    assert "1,280 of 1,290 agent steps: the budget rounds down to whole updates of 128" in out
    assert f"plateau detected at step {first_pair:,}" in out


@pytest.mark.parametrize("flags,says", [
    (["--total-timesteps", "-100"], "--total-timesteps -100: expected a number >= 1"),
    (["--num-envs", "0"], "--num-envs 0: expected a number >= 1"),
    (["--gamma", "1.5"], "--gamma 1.5: expected a number in (0, 1]"),
    (["--learning-rate", "0"], "--learning-rate 0.0: expected a number > 0"),
    (["--gae-lambda", "-0.1"], "--gae-lambda -0.1: expected a number in [0, 1]"),
    (["--seed", "-1"], "--seed -1: expected a number >= 0")])
def test_a_number_out_of_range_is_a_one_line_error_and_writes_nothing(tmp_path, flags, says):
    # issue 43.5: `--total-timesteps -100` printed "-1 updates", exited 0 and wrote runs/<run>/latest.pt
    run = subprocess.run([sys.executable, str(ROOT / "ppo_pnn_memento.py"), "--env-id", "MinAtar/Breakout-v1",
                          "--wandb-mode", "disabled", *flags], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 1 and run.stderr.strip().splitlines() == [f"error: {says}"], run.stderr[-800:]
    assert not (tmp_path / "runs").exists()
