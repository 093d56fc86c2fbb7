"""analyze.py on a tiny real pipeline (MinAtar Breakout: a base run, its buffer, a Memento-PNN column trained from
it, with the real trainer and evaluator): the files of the command, the AFS and APS definitions (Rusu et al. 2016
Sec. 3) checked against closed forms and against adapters that are switched off, the classifier's shuffled-label
control on real observations, an Atari checkpoint's frames, and the one-line errors."""

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import analyze
import evaluate_memento_buffer as ev
from evaluation import transfer_analysis
from games import game_backends as gb
import memento_env as me
from pnn import PNN
from ppo_pnn_memento import Args as TrainArgs, train

GAME = "MinAtar/Breakout-v1"
TINY_TRAIN = dict(env_id=GAME, num_envs=4, num_steps=16, num_minibatches=2, update_epochs=1, total_timesteps=256,
                  score_window_episodes=4, save_every_updates=1, wandb_mode="disabled")


@pytest.fixture(scope="module")
def tiny_pipeline(tmp_path_factory):
    """The layout pipeline.py writes (runs/, buffers/, every path relative to the folder), made by the stage
    functions themselves in one process: base run, stage 2 (16 games), a Memento-PNN column from that buffer and its
    random_column_pnn twin (the same new column over the base column reset to its initialisation)."""
    folder = tmp_path_factory.mktemp("analyze") / "tiny_pipeline"
    (folder / "buffers").mkdir(parents=True)
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        train(TrainArgs(**TINY_TRAIN, seed=1, run_name="c1_base_s1"))
        code = ev.main(["--checkpoint", "runs/c1_base_s1/best.pt", "--num-episodes", "16", "--output",
                        "buffers/c1_buffer.npz", "--num-envs", "4", "--allow-large-epsilon", "--epsilon", "0.5",
                        "--device", "cpu"])
        assert code == 0
        train(TrainArgs(**TINY_TRAIN, seed=1, run_name="c2_memento_pnn_s1", init_checkpoint="runs/c1_base_s1/best.pt",
                        memento_buffer="buffers/c1_buffer.npz"))
        train(TrainArgs(**TINY_TRAIN, seed=1, run_name="c2_random_column_pnn_s1",
                        init_checkpoint="runs/c1_base_s1/best.pt", memento_buffer="buffers/c1_buffer.npz",
                        untrained_earlier_columns=True))
    finally:
        os.chdir(cwd)
    return folder


def agent_of(folder: Path, zero_alpha_layers: tuple[str, ...] = ()) -> analyze.Agent:
    """The pipeline's Memento-PNN agent, optionally with the adapters of some of column 2's layers switched off
    (alpha = 0: the layer no longer reads column 1)."""
    args = analyze.Args(paths=(str(folder / "runs" / "c2_memento_pnn_s1"),), max_episode_frames=200, num_envs=4)
    agents, _ = analyze.find_agents(args)
    (agent,) = agents
    column2 = agent.model.columns[1]
    blocks = {"conv2": column2.blocks[1], "policy_head": column2.policy_head, "value_head": column2.value_head}
    with torch.no_grad():
        for name in zero_alpha_layers:
            blocks[name].alpha.zero_()
    return agent


def buffer_states(folder: Path) -> np.ndarray:
    return me.MementoBuffer.load(folder / "buffers" / "c1_buffer.npz").observations


def test_command_writes_every_file_of_both_analyses(tiny_pipeline, tmp_path, monkeypatch):
    out = tmp_path / "analysis"
    # a pipeline folder is found by its pipeline.json; its selections name the chosen seed
    (tiny_pipeline / "pipeline.json").write_text(json.dumps({"stages": {}, "selections": {
        "c2": {"chosen": "c2_memento_pnn_s1"}}}))
    argv = [str(tiny_pipeline), "--out", str(out), "--pool-size", "120", "--samples-per-class", "30",
            "--umap-epochs", "10", "--tsne-iterations", "250", "--whole-games", "4", "--transfer-games", "4",
            "--fisher-states", "200", "--max-episode-frames", "200", "--num-envs", "4", "--bootstrap-resamples",
            "100", "--regions", "2", "--samples-per-region", "2", "--aps-noise-std", "1", "--probe-epochs", "50",
            "--note", "A tiny test pipeline."]
    # numba compiles UMAP's kernels for ~50 s per process; interpreted, 60 points take a second (same algorithm).
    # The switch acts on the functions numba decorates from now on, i.e. when umap is first imported.
    monkeypatch.setenv("NUMBA_DISABLE_JIT", "1")
    if "numba" in sys.modules:
        sys.modules["numba"].config.DISABLE_JIT = True
    assert analyze.main(argv) == 0
    for name in ("embedding_umap.png", "embedding_tsne.png", "samples.png", "transfer.png", "alphas.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    obs = json.loads((out / "observations.json").read_text())
    assert [c["name"] for c in obs["classes"]] == ["base agent", "Memento buffer", "Memento-PNN agent"]
    assert [c["n"] for c in obs["classes"]] == [30, 16, 30]  # the buffer holds 16 states: all of them
    assert obs["classes"][0]["pool"] == 120 and obs["classes"][1]["pool"] == 16
    for key in "abc":
        acc = obs["accuracy"][key]
        assert len(acc["columns"]) == 2 and 0 <= acc["raw"]["balanced_accuracy"] <= 1
        assert 0.2 <= acc["raw_shuffled_control"]["balanced_accuracy"] <= 0.8  # no signal in shuffled labels
    assert obs["embedding_settings"]["umap"] == {"n_epochs": 10, "n_neighbors": 15}
    sel = obs["selector"]
    assert sel["score_selector"]["score"]["n"] == 4 and sel["learned_selector"]["score"]["n"] == 4
    transfer = json.loads((out / "transfer.json").read_text())
    res, untrained = transfer["checkpoints"]  # Memento-PNN first, then its twin over the untrained column
    assert (res["run"], untrained["run"]) == ("c2_memento_pnn_s1", "c2_random_column_pnn_s1")
    assert (res["mode"], untrained["mode"]) == ("memento_pnn", "random_column_pnn")
    assert res["games"] == 4 and res["layers"] == ["conv1", "fc"]  # MinAtar's fully connected layer
    for checkpoint in (res, untrained):
        for layer in checkpoint["layers"]:
            shares = [r["afs"] for r in checkpoint["rows"] if r["layer"] == layer]
            assert len(shares) == 2 and abs(sum(shares) - 1) < 1e-9
    assert {(a["run"], a["adapter"]) for a in transfer["alphas"]} == {
        (run, adapter) for run in (res["run"], untrained["run"])
        for adapter in ("fc <- column 1", "policy head <- column 1", "value head <- column 1")}
    md = (out / "analysis.md").read_text()
    assert md.startswith("# Observation space and transfer: Breakout (MinAtar)\n\nA tiny test pipeline.")
    assert f"python analyze.py {tiny_pipeline}" in md and "git HEAD" in md and "![umap](embedding_umap.png)" in md
    column1 = {r["layer"]: r["afs"] for r in res["rows"] if r["column"] == 1}
    column1_untrained = {r["layer"]: r["afs"] for r in untrained["rows"] if r["column"] == 1}
    assert (f"Column 1's AFS share, trained base column (c2_memento_pnn_s1) against the same column untrained "
            f"(c2_random_column_pnn_s1): conv1 {column1['conv1']:.2f} [") in md
    assert f" vs {column1_untrained['fc']:.2f} [" in md


def test_afs_of_a_two_column_checkpoint_sums_to_one_per_layer(tiny_pipeline):
    agent = agent_of(tiny_pipeline)
    obs = buffer_states(tiny_pipeline)
    games = np.arange(len(obs)) % 4
    sums = transfer_analysis.fisher_sums(agent.model, obs, games, 4, batch=5)  # batches that cut across games
    for layer in transfer_analysis.afs(sums) + transfer_analysis.afs(sums, np.array([0, 0, 3, 1])):  # all games, and a resample
        assert layer["per_column"].shape == (2,) and abs(layer["per_column"].sum() - 1) < 1e-9
        assert (layer["per_feature"] >= 0).all() and np.allclose(layer["per_feature"].sum(0), 1)


def test_fisher_of_the_last_hidden_layer_matches_its_closed_form(tiny_pipeline):
    """The heads are linear: d logits_2 / d h_1 = A alpha V (column 1 through the head adapter) and
    d logits_2 / d h_2 = W, so E_a[(d log pi(a) / d h)^2] has a closed form to check the autograd result against."""
    model = agent_of(tiny_pipeline).model
    obs = buffer_states(tiny_pipeline)[:6]
    terms = transfer_analysis.fisher_terms(model, obs)
    with torch.no_grad():
        logits, _, _ = model.forward_all_columns(torch.from_numpy(obs))
        pi = torch.softmax(logits[-1].double(), 1)  # (B, A)
        head = model.columns[1].policy_head
        own = head.W.weight.double()  # (A, F)
        lateral = head.A.weight.double() @ (head.alpha[0].double() * head.V[0].weight.double())  # (A, F)
        for column, jac in ((0, lateral), (1, own)):
            # d log pi(a) / d h = (e_a - pi)^T J for each state and action a
            grad = (torch.eye(pi.shape[1], dtype=torch.float64)[None] - pi[:, None, :]) @ jac  # (B, A, F)
            expected = (pi[:, :, None] * grad.pow(2)).sum(1).numpy()
            assert np.allclose(terms[-1]["g2"][column], expected, rtol=1e-4, atol=1e-10)


def test_switched_off_adapters_leave_the_earlier_column_no_fisher_information(tiny_pipeline):
    obs = buffer_states(tiny_pipeline)
    games = np.zeros(len(obs), np.int64)
    # every adapter of column 2 off: column 1 cannot reach column 2's policy, AFS = (0, 1) in every layer
    off = transfer_analysis.afs(transfer_analysis.fisher_sums(agent_of(tiny_pipeline, ("conv2", "policy_head", "value_head")).model,
                                          obs, games, 1))
    for layer in off:
        assert layer["per_column"].tolist() == [0.0, 1.0]
    # only conv2's adapter off: column 1's conv1 still reaches the policy through column 1's own conv2 and the head
    # adapter (the gradient flows through both columns, not only along the direct adapter)
    partly = transfer_analysis.fisher_sums(agent_of(tiny_pipeline, ("conv2",)).model, obs, games, 1)
    assert partly.g2[0][0, 0].sum() > 0 and transfer_analysis.afs(partly)[0]["per_column"][0] > 0


def test_aps_is_zero_with_zero_noise_and_for_a_layer_the_policy_does_not_read(tiny_pipeline):
    def study(agent, noise):
        args = analyze.Args(paths=("unused",), transfer_games=6, num_envs=3, max_episode_frames=200,
                            aps_noise_std=(noise,), bootstrap_resamples=50, fisher_states=100)
        return analyze.transfer_study(agent, args)

    quiet = study(agent_of(tiny_pipeline), 0.0)
    assert len(quiet["rows"]) == 4
    for row in quiet["rows"]:  # the same games, seeds and start states: the same scores, game by game
        (aps,) = row["aps"]
        assert aps["drop"] == 0.0 and aps["ci"] == [0.0, 0.0]
        assert aps["perturbed_score"]["mean"] == quiet["clean_score"]["mean"]
    # column 2 reads nothing of column 1 (every alpha 0): noise in column 1 leaves every game as it was
    noisy = study(agent_of(tiny_pipeline, ("conv2", "policy_head", "value_head")), 1.0)
    untouched = [r for r in noisy["rows"] if r["column"] == 1]
    assert len(untouched) == 2 and all(r["aps"][0]["drop"] == 0.0 and r["aps"][0]["ci"] == [0.0, 0.0]
                                       for r in untouched)
    assert all(r["afs"] == 0.0 for r in untouched)


def test_the_shuffled_label_control_is_near_chance_where_the_labels_are_clear():
    """Real Breakout observations of random play in 20 games, labelled by a linear fact of the grid: the paddle
    in the left or the right half. The real labels are learned; the shuffled ones must stay near chance."""
    envs = gb.make_vector_env(GAME, 20, seed=3)
    obs, _ = envs.reset()
    rng = np.random.default_rng(0)
    x, groups = [], []
    for _ in range(30):
        obs, *_ = envs.step(rng.integers(0, 3, 20))
        x.append(obs), groups.append(np.arange(20))  # a game's observations stay in one fold
    envs.close()
    x, groups = np.concatenate(x), np.concatenate(groups)
    y = (np.argmax(x[:, 0, 9], axis=1) >= 5).astype(np.int64)  # channel 0, row 9: the paddle
    assert 0.2 < y.mean() < 0.8
    real = analyze.held_out_accuracy(analyze.flat(x), y, groups, 5, 1, 200)
    control = analyze.held_out_accuracy(analyze.flat(x), y, groups, 5, 1, 200, shuffle_labels=True)
    assert real["balanced_accuracy"] >= 0.95 and real["ci"][0] <= real["balanced_accuracy"] <= real["ci"][1]
    assert abs(control["balanced_accuracy"] - 0.5) <= 0.1


def test_atari_frames_are_played_embedded_and_drawn_as_grey_images(tmp_path):
    info, backend = gb.env_info_for("BreakoutNoFrameskip-v4")
    model = PNN((4, 84, 84), info["num_actions"], 2, seed=0).eval()
    agent = analyze.Agent(run="atari", run_dir=tmp_path, checkpoint=tmp_path / "none.pt", sha256="", mode="memento_pnn",
                          model=model, env_id="BreakoutNoFrameskip-v4", start_buffer=None, context_buffers=[],
                          env_kwargs={"episodic_life": False, "clip_rewards": False, "max_episode_frames": 400,
                                      **backend})
    args = analyze.Args(paths=("unused",), pool_size=60, samples_per_class=20, num_envs=2, max_steps_per_game=30,
                        tsne_iterations=250, regions=2, samples_per_region=1, epsilon=0.5)
    sample = analyze.play_sample(agent, 0, None, "base agent", args, 1)
    assert sample.obs.shape == (20, 4, 84, 84) and sample.obs.dtype == np.uint8 and sample.pool_games == 2
    assert sample.obs.max() > 1  # frames, not a grid
    sums = transfer_analysis.fisher_sums(model, sample.obs, sample.groups, 2)
    assert [len(layer["per_column"]) for layer in transfer_analysis.afs(sums)] == [2, 2, 2]  # conv1..conv3
    other = analyze.Sample("Memento-PNN agent", sample.obs[::-1].copy(), sample.groups, sample.scores, 60, 2)
    y, _ = analyze.embed(analyze.flat(np.concatenate([sample.obs, other.obs])), "tsne", args)
    analyze.plot_samples(tmp_path / "samples.png", y, [sample, other], 0, 1, args, "Atari")
    assert (tmp_path / "samples.png").stat().st_size > 0
    image = analyze.render(sample.obs[0])
    assert image.shape == (168, 168, 3) and (image[..., 0] == image[..., 1]).all()  # grey


def test_bad_inputs_are_one_line_errors(tiny_pipeline, tmp_path):
    cases = {
        "folder not found": [str(tmp_path / "missing")],
        "no run with a latest.pt of >= 2 columns": [str(tiny_pipeline / "runs" / "c1_base_s1")],
        "--samples-per-class 1: expected >= 2": [str(tiny_pipeline), "--samples-per-class", "1"],
    }
    for needle, argv in cases.items():
        with pytest.raises(SystemExit) as e:
            analyze.main([*argv, "--out", str(tmp_path / "o")])
        message = str(e.value.code)
        assert message.startswith("error: ") and "\n" not in message and needle in message, message
