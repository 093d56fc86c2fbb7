"""Bases as replicates (pipeline.py --replicates) on a real MinAtar game with tiny budgets: one pipeline per base
seed, each with its own selection and buffer, compared agents (the no-laterals control included) at a budget that
is a multiple of the base checkpoint's steps, the same whole games for every agent and replicate; a base without a
plateau left out (exit 3); replicates.py's paired tables from those files, its verdicts from the Holm-adjusted
sign-flip test over bases, a pre-registration's families, a redraw of a committed folder that loses nothing, and
records collected into results/ that name no path of the machine."""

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
    assert pair["verdict"] == "not testable with 2 bases" and pair["p_holm"] == 1.0  # 2 bases: p >= 0.5
    assert pair["sign_flip"]["n"] == 2 and pair["family"] == "all"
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
    # the reason, which names the flag, once: the other stages that needed the checkpoint point to it
    assert run.stdout.count("the rule checks every --plateau-window-steps of --train-args") == 1
    assert "left_out (no plateau, above)" in run.stdout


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
    assert pair["difference"] == pytest.approx([1.0, 1.0, 1.0]) and pair["interval_verdict"] == "higher"
    # +1 on both bases, but 2 bases give a sign-flip p of at least 2^(1-2) = 0.5: no verdict from the test
    assert pair["sign_flip"]["p_two_sided"] == 0.5 and pair["verdict"] == "not testable with 2 bases"
    assert result["agents"]["memento_pnn_score_c2"]["replicate_means"] == pytest.approx(
        json.loads((sweep[0] / "replicates.json").read_text())["agents"]["memento_pnn_score"]["replicate_means"])
    assert "context 3 (3 PNN columns)" in (out / "replicates_c3.md").read_text()
    assert (out / "replicates_c3.png").stat().st_size > 10_000
    c3_path = out / "base_s2" / "whole_games_c3.json"
    c3_path.write_text(json.dumps({**json.loads(c3_path.read_text()), "eval_seed": 7}))
    bad = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(out), "--context", "3"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "field 'eval_seed' is 1000, expected 7" in bad.stderr


def synthetic_matrices(n_bases: int, shift: float, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-base whole-game scores of the compared agents: memento_pnn_score = base_final + shift + per-base noise."""
    import replicates

    rng = np.random.default_rng(seed)
    games = rng.normal(10.0, 3.0, size=(1, 20)) + rng.normal(0.0, 2.0, size=(n_bases, 1))
    agents = {a: games + rng.normal(0.0, 0.1, size=(n_bases, 1)) for a in replicates.AGENTS}
    agents["memento_pnn_score"] = agents["base_final"] + shift + rng.normal(0.0, 0.2, size=(n_bases, 1))
    return agents


def test_the_verdict_is_the_holm_adjusted_sign_flip_test_over_bases():
    import replicates

    table = replicates.pair_table(synthetic_matrices(12, 1.0), 200, 0)
    assert len(table) == len(replicates.PAIRS) and {p["family_size"] for p in table.values()} == {len(table)}
    lift = table["memento_pnn_score_minus_base_final"]
    assert lift["sign_flip"]["p_two_sided"] == 2 / 4096 and lift["p_paired_over_bases"][0] == 1.0
    # the smallest of 9 p-values: Holm multiplies it by 9 (the others have no shift: their p are far larger)
    assert lift["p_holm"] == pytest.approx(9 * 2 / 4096) and lift["verdict"] == "higher"
    assert table["memento_score_minus_base_final"]["verdict"] == "not distinguishable"
    down = replicates.pair_table({k: -v for k, v in synthetic_matrices(12, 1.0).items()}, 200, 0)
    assert down["memento_pnn_score_minus_base_final"]["verdict"] == "lower"
    # 8 bases: p = 2/256 alone is below 0.05, but in a family of 9 Holm's smallest is 9 x 2/256 = 0.07: untestable
    eight = replicates.pair_table(synthetic_matrices(8, 1.0), 200, 0)["memento_pnn_score_minus_base_final"]
    assert eight["sign_flip"]["p_two_sided"] == 2 / 256 and eight["p_holm"] == pytest.approx(9 * 2 / 256)
    assert eight["verdict"] == "not testable with 8 bases in a family of 9 (Holm)"
    # 5 bases: the smallest p is 0.0625, never below 0.05, whatever the shift; with 1 base no verdict, no t-interval
    five = replicates.pair_table(synthetic_matrices(5, 5.0), 200, 0)["memento_pnn_score_minus_base_final"]
    assert five["sign_flip"]["p_two_sided"] == 0.0625 and five["verdict"] == "not testable with 5 bases"
    assert five["interval_verdict"] == "higher"
    one = replicates.pair_table(synthetic_matrices(1, 5.0), 200, 0)["memento_pnn_score_minus_base_final"]
    assert one["verdict"] == "no verdict over 1 base" and one["t_interval"] is None
    assert one["interval_verdict"].startswith("—")
    # an agent that the replicates lack drops its contrasts, nothing else
    some = {k: v for k, v in synthetic_matrices(8, 1.0).items() if k != "random_column_pnn_score"}
    assert "memento_pnn_score_minus_random_column_pnn_score" not in replicates.pair_table(some, 100, 0)


def committed_copy(tmp_path: Path, game: str) -> Path:
    import shutil

    folder = tmp_path / game
    shutil.copytree(ROOT / "results" / "minatar" / game / "replicates", folder)
    return folder


def same_numbers(old, new, path=""):
    """Every value of the committed report is in the redraw, equal (new keys may be added; the verdict's rule is
    new, the earlier one is kept as interval_verdict)."""
    if isinstance(old, dict):
        for k, v in old.items():
            assert k in new, f"{path}/{k} lost"
            if k == "verdict" and "interval_verdict" not in old:  # drawn before the sign-flip verdict
                assert new["interval_verdict"] == v, path
            elif k == "commits":  # the commits of every done stage: K = 3's stages were added after
                assert set(v) <= set(new[k]), path
            else:
                same_numbers(v, new[k], f"{path}/{k}")
    elif isinstance(old, list):
        assert len(old) == len(new), path
        for i, (a, b) in enumerate(zip(old, new)):
            same_numbers(a, b, f"{path}[{i}]")
    else:
        assert old == new, (path, old, new)


@pytest.mark.parametrize("context", [2, 3])
def test_a_redraw_of_a_committed_folder_keeps_everything(tmp_path, context):
    """Committed results have no run folders: the redraw keeps the curves it cannot recompute, every number, and
    reports without the agents those replicates lack."""
    folder = committed_copy(tmp_path, "breakout")
    stem = "replicates" if context == 2 else "replicates_c3"
    committed = json.loads((folder / f"{stem}.json").read_text())
    run = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(folder), "--context", str(context)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    redrawn = json.loads((folder / f"{stem}.json").read_text())
    same_numbers(committed, redrawn)
    assert redrawn["curves"] == committed["curves"] and all((folder / c).is_file() for c in redrawn["curves"])
    assert "fresh_memento_wide_score" not in redrawn["agents"] and "random_column_pnn_score" not in redrawn["agents"]
    md = (folder / f"{stem}.md").read_text()
    assert "fresh_memento_wide_score" not in md and "| — | — |" not in md.split("## Paired differences")[1]
    assert "not testable with 5 bases" in md and "IQM over runs" in md
    if context == 2:  # into another folder: the curves are copied there
        other = tmp_path / "redraw"
        run = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(folder), "--out", str(other)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stderr[-2000:]
        assert json.loads((other / "replicates.json").read_text())["curves"] == committed["curves"]
        assert all((other / c).read_text() == (folder / c).read_text() for c in committed["curves"])


def test_a_base_still_running_is_a_row_without_data(tmp_path):
    """An interim report of a sweep in progress: a base that replicates_sweep.json lists as running and that has no
    pipeline.json yet is a row of the bases table, not an error, and the statistics are those of the done bases."""
    folder = committed_copy(tmp_path, "breakout")
    sweep = json.loads((folder / "replicates_sweep.json").read_text())
    sweep["games"]["9"] = {**sweep["games"]["1"], "status": "running", "out": "base_s9"}
    (folder / "replicates_sweep.json").write_text(json.dumps(sweep))
    run = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(folder), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    md = (tmp_path / "out" / "replicates.md").read_text()
    assert "| 9 | running | — | — |" in md and "6 base seeds, 5 plateaued and completed, 5 in the statistics" in md
    assert json.loads((tmp_path / "out" / "replicates.json").read_text())["replicate_seeds"] == [1, 2, 3, 4, 5]


def test_a_preregistration_reports_its_primary_contrasts_first_and_every_departure(tmp_path):
    from test_preregistration import write

    folder = committed_copy(tmp_path, "seaquest")
    args = json.loads((folder / "base_s2" / "pipeline.json").read_text())["args"]
    design = {k: args[k] for k in ("env_id", "contexts", "base_timesteps", "context_budget_multiple", "baselines",
                                   "train_args", "context_train_args", "eval_args", "eval_episodes",
                                   "select_episodes", "whole_games", "whole_game_seed")}
    plan = write(tmp_path / "plan.toml", design=design,
                 seeds={"base_seeds": [1, 2, 3, 4, 5, 6], "plateaued_bases_needed": 3, "max_bases_tried": 6},
                 analysis={"agents": ["base_final", "fresh_memento_score", "pnn_normal", "memento_pnn_score",
                                      "fresh_memento_wide_score"],
                           "primary": [["memento_pnn_score", "fresh_memento_score"],
                                       ["memento_pnn_score", "fresh_memento_wide_score"]],
                           "secondary": [["memento_pnn_score", "base_final"], ["memento_pnn_score", "pnn_normal"]]})
    run = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(folder), "--preregistration", str(plan),
                          "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads((tmp_path / "out" / "replicates.json").read_text())
    pairs = list(result["pairs"].values())
    assert [p["family"] for p in pairs] == ["primary", "secondary", "secondary", *["exploratory"] * 4]
    primary = pairs[0]
    assert primary["y"] == "fresh_memento_score" and primary["family_size"] == 1
    assert primary["p_holm"] == primary["sign_flip"]["p_two_sided"] == 0.0625  # Holm over the primary family only
    secondary = stats_holm([p["sign_flip"]["p_two_sided"] for p in pairs[1:3]])
    assert [p["p_holm"] for p in pairs[1:3]] == pytest.approx(secondary)
    assert result["departures"][0].startswith("replicates_sweep.json records no pre-registration")
    assert any(d.startswith("seed 5 was run after the stopping rule had stopped the sweep (rule met: 3 bases")
               for d in result["departures"])
    assert any(d.startswith("primary contrast memento_pnn_score − fresh_memento_wide_score is not reported")
               for d in result["departures"])
    assert any(d.startswith("base_s2/pipeline.json records no pre-registration") for d in result["departures"])
    md = (tmp_path / "out" / "replicates.md").read_text()
    assert md.index("### Primary contrasts (pre-registered): Holm over 1") < md.index("### Secondary contrasts") < \
        md.index("### Exploratory contrasts (not pre-registered): Holm over 4") < md.index("## Departures")
    assert f"sha256 {result['preregistration']['sha256'][:12]}" in md


def stats_holm(p):
    from reporting import stats

    return stats.holm(p)


def test_collected_records_name_no_path_of_this_machine(sweep, tmp_path):
    """results/collect_records.py copies a finished base's records and its analyze.py folder into results/: every
    absolute path of the sweep becomes relative, the numbers and the figures stay byte for byte."""
    copy = tmp_path / "sweep"
    subprocess.run(["cp", "-r", str(sweep[0]), str(copy)], check=True)
    base = copy / "base_s1"
    analysis = base / "analysis"
    analysis.mkdir()
    (analysis / "analysis.md").write_text(f"start states: {base}/buffers/c1_buffer.npz; AFS 0.971\n"
                                          f"- `python analyze.py {base} --parts transfer`\n")
    (analysis / "transfer.json").write_text(json.dumps({"checkpoint": f"{base}/runs/c2/latest.pt", "afs": 0.971}))
    png = bytes(range(256))
    (analysis / "transfer.png").write_bytes(png)
    out = tmp_path / "results"
    run = subprocess.run([sys.executable, str(ROOT / "results" / "collect_records.py"), str(copy), "base_s1",
                          str(out)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    texts = [p for p in (out / "base_s1").rglob("*") if p.suffix in (".md", ".json")]
    assert out / "base_s1" / "pipeline.json" in texts and out / "base_s1" / "analysis" / "analysis.md" in texts
    assert not [p for p in texts if str(tmp_path) in p.read_text()]
    assert (out / "base_s1" / "analysis" / "analysis.md").read_text() == (
        "start states: buffers/c1_buffer.npz; AFS 0.971\n- `python analyze.py base_s1 --parts transfer`\n")
    assert json.loads((out / "base_s1" / "analysis" / "transfer.json").read_text()) == {
        "checkpoint": "runs/c2/latest.pt", "afs": 0.971}
    assert (out / "base_s1" / "analysis" / "transfer.png").read_bytes() == png
