"""report.py on small synthetic folders written by hand (args.json, metrics.jsonl, minimal checkpoints with the
fields report.py reads, pipeline.json, whole_games.json): Table 4.4's statistics and header, the PNN-normal column,
the gain over start states, Fig. 4.3's chosen base seed, two pipelines side by side (labels, no pooling unless
--pool, a folder of its own), the manifest that removes only the report's own stale files, the whole-game headline,
and one-line errors. No training run is needed."""

import contextlib
import io
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import trim_mean

from memento_env import sha256_file
from pnn import CHECKPOINT_FORMAT_VERSION
import report

ROOT = Path(__file__).resolve().parents[1]
GAME = "MinAtar/Breakout-v1"
STEPS = 4096  # agent steps of every synthetic run
WINDOW = 20  # score_window_episodes of the synthetic runs


def write_checkpoint(path: Path, *, name: str, mode: str, column: int, step: int, best_score: float,
                     parent_sha: str | None, recent_scores: tuple = ()) -> str:
    """A checkpoint with the fields report.py reads (no network weights: report.py never builds the model)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": {"architecture": {"format_version": CHECKPOINT_FORMAT_VERSION}, "state_dict": {}},
                "mode": mode, "column": column, "global_step": step, "env": {"env_id": GAME},
                "lineage": {"mode": mode, "parent_checkpoint_sha256": parent_sha, "tag": f"{name}:{path.name}"},
                "train_state": {"update": STEPS // 64, "global_step": step, "best_score": best_score,
                                "plateau_step": None, "recent_scores": list(recent_scores)},
                "args": {"total_timesteps": STEPS, "num_envs": 4, "num_steps": 16, "score_window_episodes": WINDOW,
                         "stop_on_plateau": mode == "base"}}, path)
    return sha256_file(path)


def write_run(pipe: Path, name: str, *, mode: str, column: int, seed: int, score, start: float = 0.0,
              parent: str | None = None) -> Path:
    """runs/<name>: one game every 32 agent steps with score(step), a smoothed record every 256 steps."""
    d = pipe / "runs" / name
    d.mkdir(parents=True)
    parent_sha = sha256_file(pipe / parent) if parent else None
    (d / "args.json").write_text(json.dumps({"seed": seed, "env_id": GAME, "init_checkpoint": parent,
                                             "score_window_episodes": WINDOW}))
    records = []
    for step in range(32, STEPS + 1, 32):
        s = float(score(step))
        records.append({"global_step": step, "charts/game_score": s, "charts/episodic_return": s - start})
        if step % 256 == 0:
            records.append({"global_step": step, "charts/smoothed_game_score": s, "losses/policy_loss": 0.0})
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    best_step = STEPS // 2
    write_checkpoint(d / "best.pt", name=name, mode=mode, column=column, step=best_step,
                     best_score=float(score(best_step)), parent_sha=parent_sha)
    write_checkpoint(d / "latest.pt", name=name, mode=mode, column=column, step=STEPS,
                     best_score=float(score(best_step)), parent_sha=parent_sha)
    if mode == "base":  # a candidate checkpoint (trainer: one per plateau window) with its moving-average games
        write_checkpoint(d / CANDIDATE, name=name, mode=mode, column=column, step=1024,
                         best_score=float(score(best_step)), parent_sha=parent_sha, recent_scores=(1.0, 2.0, 6.0))
    return d


# final means over the last 1024 steps (--final-steps 1024) are these constants (the scores are flat there)
BASE_FINAL = {1: 5.0, 2: 6.0, 3: 8.0}
PNN_NORMAL = {1: 6.5}
MEMENTO = {1: 9.0, 2: 10.0}
MEMENTO_PNN = {1: 12.0, 2: 13.0, 3: 15.0}
START_SCORE = 7.0  # the Memento states' score: a Memento agent's gain is its score minus this
CANDIDATE = "candidates/step_000001024.pt"


def make_pipeline(pipe: Path, chosen_seed: int = 2, start: str = "best.pt") -> Path:
    """A finished --contexts 2 --baselines pipeline with base seeds 1 and 2 (seed 2 chosen) and pnn_normal, the
    compared agents started from the chosen seed's `start` file."""
    pipe.mkdir(parents=True)
    base = {1: lambda s: 3.0 + s / 1000, 2: lambda s: 4.0 + s / 1000}
    for seed, fn in base.items():
        write_run(pipe, f"c1_base_s{seed}", mode="base", column=1, seed=seed, score=fn)
    parent = f"runs/c1_base_s{chosen_seed}/{start}"
    stages = {f"c1_base_s{s}": "base" for s in base}
    for agent, mode, column, table, start in (("base_final", "continued_base", 1, BASE_FINAL, 0.0),
                                              ("pnn_normal", "pnn_normal", 2, PNN_NORMAL, 0.0),
                                              ("memento", "memento", 1, MEMENTO, START_SCORE),
                                              ("memento_pnn", "memento_pnn", 2, MEMENTO_PNN, START_SCORE)):
        for seed, final in table.items():
            # below the final value before the last 1024 steps: a window that were too long would show it
            write_run(pipe, f"c2_{agent}_s{seed}", mode=mode, column=column, seed=seed, start=start, parent=parent,
                      score=lambda s, f=final: f if s > STEPS - 1024 else f - 3.0)
            stages[f"c2_{agent}_s{seed}"] = agent
    record = {"format_version": 1, "args": {"env_id": GAME},
              "selections": {"c1": {"chosen": f"c1_base_s{chosen_seed}", "checkpoint": parent,
                                    "selected": {f"c1_base_s{chosen_seed}": {"mean": 6.1, "ci95": [5.9, 6.3],
                                                                           "n_games": 100}}}},
              "stages": {n: {"kind": "train", "status": "done", "agent": a, "context": int(n[1])}
                         for n, a in stages.items()}}
    record["stages"]["c1_eval"] = {"kind": "eval", "status": "done", "agent": "eval", "context": 1}
    (pipe / "pipeline.json").write_text(json.dumps(record))
    return pipe


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def run_report(*argv, cwd=None) -> Result:
    """report.main in this process (the imports are paid once): its exit code, output and one-line error."""
    out, old_cwd = io.StringIO(), os.getcwd()
    try:
        os.chdir(cwd or old_cwd)
        with contextlib.redirect_stdout(out):
            return Result(report.main([str(a) for a in argv]), out.getvalue(), "")
    except SystemExit as e:
        return Result(1 if isinstance(e.code, str) else e.code, out.getvalue(), f"{e.code}\n")
    finally:
        os.chdir(old_cwd)


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    return make_pipeline(tmp_path_factory.mktemp("one") / "bo_pipeline")


def test_table_4_4_statistics_header_gain_and_pnn_normal(pipe, tmp_path):
    result = run_report(pipe, "--final-steps", "1024", "--out", tmp_path / "r")
    assert result.returncode == 0, result.stderr
    assert "(1 group of compared agents) from 1 source" in result.stdout  # not "1 groups"
    table = json.loads((tmp_path / "r" / "table_4_4.json").read_text())
    (row,) = table["rows"]
    agents = row["agents"]
    for name, values in (("base_final", BASE_FINAL), ("memento", MEMENTO), ("memento_pnn", MEMENTO_PNN)):
        v = list(values.values())
        assert agents[name]["n"] == len(v) and agents[name]["mean"] == pytest.approx(np.mean(v))
        assert agents[name]["std"] == pytest.approx(np.std(v, ddof=1))  # ddof 1, not the old ddof 0
    assert agents["pnn_normal"]["n"] == 1 and agents["pnn_normal"]["std"] is None
    assert agents["memento_pnn"]["gain"]["mean"] == pytest.approx(np.mean(list(MEMENTO_PNN.values())) - START_SCORE)
    assert agents["base_final"]["gain"]["mean"] == pytest.approx(agents["base_final"]["mean"])
    assert row["checkpoint"]["run"] == "c1_base_s2" and row["checkpoint"]["score_window_games"] == WINDOW
    assert row["improvements"]["memento_pnn_vs_pnn_normal"] == pytest.approx((13.333333 - 6.5) / 6.5, rel=1e-5)
    md = (tmp_path / "r" / "table_4_4.md").read_text()
    # the header names the real window: the last 1.0k of each run's 4.1k steps
    assert "final 1.0k of its 4.1k agent steps" in md and "1.0M" not in md
    assert "| Base final | PNN-normal | Memento | Memento-PNN |" in md
    assert "6.50 ± — (n=1)" in md and "± 0.00" not in md  # n = 1: no std
    assert f"13.3 ± 1.53 (n=3); gain {fmt(13.333333 - START_SCORE)} ± 1.53 (n=3)" in md
    assert "6.33 ± 1.53 (n=3) |" in md  # base final: no gain (it starts from the real start)
    assert f"best {WINDOW}-game average" in md
    assert "+110.5% (n=3 vs 3)" in md  # Memento-PNN vs base final shows both n


def fmt(x):
    return report.fmt(x)


def test_the_header_says_when_the_window_is_the_whole_run(pipe, tmp_path):
    assert run_report(pipe, "--out", tmp_path).returncode == 0
    md = (tmp_path / "table_4_4.md").read_text()
    assert "all 4.1k agent steps of each run (each is shorter than the final window of 1.0M steps)" in md  # the old header said "final 1.0M"


def test_fig_4_3_draws_the_chosen_base_seed_bold_not_the_mean_of_seeds(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pipe = make_pipeline(tmp_path / "p", chosen_seed=2)
    (source,) = report.find_sources((str(pipe),))
    report.read_runs(source)
    groups, _ = report.place(source.runs)
    (ch,) = report.chains(groups)
    base_runs = [r for r in source.runs if r.agent == "base"]
    chosen = report.chosen_base(ch, base_runs, source)
    assert chosen.name == "c1_base_s2"
    fig, ax = plt.subplots()
    report.draw_chain(ax, ch, base_runs, chosen, report.AGENTS, 50, "t")
    lines = {line.get_label(): line for line in ax.get_lines()}
    bold, faint = lines["Base c1_base_s2 (chosen, n=1)"], lines["Base, other seeds (n=1)"]
    assert bold.get_linewidth() > 2 * faint.get_linewidth() and faint.get_alpha() < 0.5
    assert np.allclose(bold.get_ydata(), chosen.smoothed[:, 1])  # the seed's own curve, not a mean over seeds
    other = next(r for r in base_runs if r is not chosen)
    assert np.allclose(faint.get_ydata(), other.smoothed[:, 1])
    # the compared agents start where the chosen seed's best.pt was taken
    pnn = lines["Memento-PNN, context 2 (n=3 seeds)"]
    assert pnn.get_xdata()[0] == pytest.approx(chosen.best_step + ch.root.agents["memento_pnn"][0].smoothed[0, 0])
    plt.close(fig)


def test_a_candidate_checkpoint_chosen_by_the_selection_games_is_the_start(tmp_path):
    pipe = make_pipeline(tmp_path / "p", start=CANDIDATE)
    result = run_report(pipe, "--final-steps", "1024")
    assert result.returncode == 0, result.stderr
    assert "missing" not in result.stdout  # the start checkpoint is found among the runs' files
    (row,) = json.loads((pipe / "table_4_4.json").read_text())["rows"]
    ck = row["checkpoint"]
    assert (ck["run"], ck["file"], ck["global_step"]) == ("c1_base_s2", f"c1_base_s2/{CANDIDATE}", 1024)
    assert ck["score"] == pytest.approx(3.0) and ck["score_window_games"] == 3 and ck["best"] is False
    assert ck["selection_games"] == {"mean": 6.1, "ci95": [5.9, 6.3], "n_games": 100}
    md = (pipe / "table_4_4.md").read_text()
    assert "3.00 (3-game average at that step, 1.0k steps; Base: c1_base_s2/candidates/" in md
    assert "selection games 6.10 [5.90, 6.30] (n=100, the max over candidates)" in md
    (source,) = report.find_sources((str(pipe),))
    report.read_runs(source)
    groups, _ = report.place(source.runs)
    assert {r.offset for rs in groups[0].agents.values() for r in rs} == {1024.0}  # the candidate's step


def test_two_pipelines_side_by_side_labelled_not_pooled_in_a_folder_of_their_own(tmp_path):
    a, b = make_pipeline(tmp_path / "a" / "bo"), make_pipeline(tmp_path / "b" / "bo")  # same names, same files
    result = run_report(a, b, "--final-steps", "1024", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert not (a / "table_4_4.md").exists() and not (b / "table_4_4.md").exists()  # inputs untouched
    (out,) = (tmp_path / "runs").glob("report__*")
    table = json.loads((out / "table_4_4.json").read_text())
    assert [row["source"] for row in table["rows"]] == ["a/bo", "b/bo"]  # same names: the parents tell them apart
    assert all(row["agents"]["base_final"]["n"] == 3 for row in table["rows"])  # not pooled into 6
    md = (out / "table_4_4.md").read_text()
    assert "| folder | game |" in md and "| a/bo | Breakout (MinAtar) | 2 |" in md and "| b/bo | Breakout" in md
    names = {p.name for p in out.glob("*.png")}
    assert names == {"curves_MinAtar_Breakout-v1__a_bo.png", "curves_MinAtar_Breakout-v1__b_bo.png",
                     "curves_MinAtar_Breakout-v1__side_by_side.png"}
    for png in names:
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    labelled = run_report(a, b, "--label", "old", "new", "--final-steps", "1024", "--out", tmp_path / "l")
    assert labelled.returncode == 0, labelled.stderr
    rows = json.loads((tmp_path / "l" / "table_4_4.json").read_text())["rows"]
    assert [row["source"] for row in rows] == ["old", "new"]

    pooled = run_report(a, b, "--pool", "--final-steps", "1024", "--out", tmp_path / "p")
    assert pooled.returncode == 0, pooled.stderr
    (row,) = json.loads((tmp_path / "p" / "table_4_4.json").read_text())["rows"]  # identical checkpoints: one group
    assert row["agents"]["base_final"]["n"] == 6 and row["source"] == "a/bo + b/bo"

    into_input = run_report(a, b, "--out", a)
    assert into_input.returncode != 0 and into_input.stderr.startswith("error: --out")
    assert "Traceback" not in into_input.stderr and not (a / "table_4_4.md").exists()
    wrong_labels = run_report(a, b, "--label", "x")
    assert wrong_labels.returncode != 0 and "--label: 1 label(s) for 2 source(s)" in wrong_labels.stderr


def test_the_manifest_removes_only_the_reports_own_stale_files(tmp_path):
    a, b = make_pipeline(tmp_path / "a"), make_pipeline(tmp_path / "b")
    out = tmp_path / "out"
    assert run_report(a, b, "--out", out).returncode == 0
    (out / "notes.txt").write_text("mine")
    (out / "curves_old_1.png").write_bytes(b"not the report's")  # e.g. an older report's file: not in the manifest
    second = run_report(a, "--out", out)
    assert second.returncode == 0, second.stderr
    names = {p.name for p in out.iterdir()}
    assert "curves_MinAtar_Breakout-v1.png" in names
    assert not any("__" in n for n in names)  # the two-source figures of the first report are gone
    assert {"notes.txt", "curves_old_1.png"} <= names  # what the report did not write stays
    manifest = json.loads((out / "report_manifest.json").read_text())
    assert set(manifest["files"]) == names - {"notes.txt", "curves_old_1.png", "report_manifest.json"}
    assert "removed (written by an earlier report, not now)" in second.stdout


def whole_games(path: Path, agents: dict) -> Path:
    """whole_games.json as pipeline.py writes it (its extra fields included: report.py ignores them)."""
    data = {"env_id": GAME, "eval_seed": 1000001, "buffer_seeds": [1], "select_seed": 100, "probe_game_seeds": [1500],
            "games_per_seed": 50, "commit": "ab" * 20, "dirty": False, "stage_commits": ["ab" * 20],
            "base_checkpoint": "runs/c1_base_s2/best.pt",
            "agents": {a: {"checkpoints": {}, "column_shares": {}, "command": {}} | e for a, e in agents.items()}}
    path.write_text(json.dumps(data))
    return path


def test_whole_games_headline_table_and_figure(tmp_path):
    rng = np.random.default_rng(0)
    pipe = make_pipeline(tmp_path / "pipe")
    seeds = lambda loc, n=3: {str(s): rng.normal(loc, 1.0, 50).round(1).tolist() for s in range(1, n + 1)}
    agents = {"base_checkpoint": {"seeds": seeds(5.0, 1), "checkpoints": {"1": "0" * 64}},
              "base_final": {"seeds": seeds(5.0)},
              "memento_score": {"seeds": seeds(19.5), "column_shares": {s: [1.0, 0.0] for s in ("1", "2", "3")}},
              "memento_pnn_score": {"seeds": seeds(20.0),
                                    "column_shares": {"1": [0.7, 0.3], "2": [0.8, 0.2], "3": [0.6, 0.4]}}}
    whole_games(pipe / "whole_games.json", agents)
    result = run_report(pipe, "--bootstrap-resamples", "500")
    assert result.returncode == 0, result.stderr
    head = json.loads((pipe / "headline.json").read_text())
    (src,) = head["sources"]
    assert src["label"] == "pipe" and src["eval_seed"] == 1000001 and head["bootstrap"]["resamples"] == 500
    pnn, base = src["agents"]["memento_pnn_score"], src["agents"]["base_checkpoint"]
    games = np.concatenate([np.asarray(v) for v in agents["memento_pnn_score"]["seeds"].values()])
    assert (pnn["n_seeds"], pnn["n_games"]) == (3, 150)
    assert pnn["mean"]["value"] == pytest.approx(games.mean()) and pnn["iqm"]["value"] == pytest.approx(
        trim_mean(games, 0.25))
    assert pnn["mean"]["ci95"][0] < pnn["mean"]["value"] < pnn["mean"]["ci95"][1]
    seed_means = [np.mean(v) for v in agents["memento_pnn_score"]["seeds"].values()]
    assert pnn["std_over_seed_means"] == pytest.approx(np.std(seed_means, ddof=1))
    assert pnn["column_shares"] == {"mean": pytest.approx([0.7, 0.3]), "n_seeds": 3}
    assert base["std_over_seed_means"] is None and base["n_seeds"] == 1
    p = src["probability_of_improvement"]
    assert p["memento_pnn_score_over_base_final"]["value"] == 1.0  # separated by 15 sd
    close = np.concatenate([np.asarray(v) for v in agents["memento_score"]["seeds"].values()])
    brute = np.mean((games[:, None] > close[None]) + 0.5 * (games[:, None] == close[None]))
    q = p["memento_pnn_score_over_memento_score"]
    assert q["value"] == pytest.approx(brute) and q["ci95"][0] < q["value"] < q["ci95"][1] and 0.5 < brute < 0.9
    assert p["memento_pnn_score_over_pnn_normal"] is None  # not in the file
    md = (pipe / "whole_games.md").read_text()
    # the legend names the file's agents only (issue 43.11: not pnn_normal, which this file does not have)
    assert "**memento_score**:" in md and "**pnn_normal**:" not in md
    assert "| base_checkpoint | 1 | 50 |" in md and "— (n=1)" in md
    assert "| memento_pnn_score over base_final | 1.000 [1.000, 1.000] | 150 / 150 | 3 / 3 |" in md
    assert "over pnn_normal" not in md  # no empty row for an agent the file does not have
    assert "c1 0.70, c2 0.30 (n=3)" in md
    # the table's text follows its n and shares: a selector that never hands over says so, the other does not
    rows = {line.split(" | ")[0].strip("| "): line for line in md.splitlines() if line.startswith("| ")}
    assert "never hands over" in rows["memento_score"] and "never hands over" not in rows["memento_pnn_score"]
    assert "Up to 3 training seeds from one base checkpoint" in md and "One training seed" not in md
    assert (pipe / "whole_games.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same file given with --whole-games only: the same numbers (same bootstrap seed), written beside it
    other = tmp_path / "elsewhere"
    other.mkdir()
    again = run_report("--whole-games", pipe / "whole_games.json", "--bootstrap-resamples", "500", "--out", other)
    assert again.returncode == 0, again.stderr
    assert json.loads((other / "headline.json").read_text())["sources"][0]["agents"] == src["agents"]
    assert not (other / "table_4_4.md").exists()


@pytest.mark.parametrize("agents, field", [
    ({"base_final": {"seeds": {}}}, "agents.base_final.seeds"),
    ({"best_agent": {"seeds": {"1": [1.0]}}}, "agents.best_agent"),
    ({"base_final": {"seeds": {"1": [1.0, "x"]}}}, "agents.base_final.seeds.1"),
    ({"base_final": {"seeds": {"one": [1.0]}}}, "agents.base_final.seeds.one"),
    ({}, "agents"),
])
def test_a_bad_whole_games_file_is_a_one_line_error(tmp_path, agents, field):
    f = whole_games(tmp_path / "whole_games.json", agents)
    result = run_report("--whole-games", f, "--out", tmp_path / "o")
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert result.stderr.startswith(f"error: {f}: field '{field}'") and len(result.stderr.strip().splitlines()) == 1


def test_the_command_line_error_is_one_line_without_a_traceback(tmp_path):
    f = whole_games(tmp_path / "whole_games.json", {"base_final": {"seeds": {"1": []}}})
    result = subprocess.run([sys.executable, str(ROOT / "report.py"), "--whole-games", str(f)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 1 and result.stderr == f"error: {f}: field 'agents.base_final.seeds.1' is not a " \
                                                       f"non-empty list of finite scores\n"


def test_a_run_without_a_checkpoint_is_placed_by_its_stage(tmp_path):
    pipe = make_pipeline(tmp_path / "p")
    d = pipe / "runs" / "c2_pnn_normal_s1"
    for f in ("best.pt", "latest.pt"):
        (d / f).unlink()  # just started: args.json and metrics only
    (d / "args.json").write_text(json.dumps({"seed": 1, "env_id": GAME, "init_checkpoint": "runs/c1_base_s2/best.pt",
                                             "add_column": True}))
    result = run_report(pipe, "--final-steps", "1024", "--out", tmp_path / "r")
    assert result.returncode == 0, result.stderr
    (row,) = json.loads((tmp_path / "r" / "table_4_4.json").read_text())["rows"]
    assert row["agents"]["pnn_normal"]["n"] == 1 and row["agents"]["base_final"]["n"] == 3
    assert "c2_pnn_normal_s1: incomplete (no checkpoint yet" in result.stdout


def test_a_committed_folder_without_its_runs_redraws_its_tables_from_their_json(pipe, tmp_path):
    """A results folder holds pipeline.json and the tables' json, not the run folders (issue 43.4): Table 4.4 and
    4.5 redraw from their rows to the markdown the runs gave; an earlier format stays as committed; a broken table is
    a one-line error naming the file and the field."""
    full = tmp_path / "from_runs"
    assert run_report(pipe, "--final-steps", "1024", "--out", full).returncode == 0
    committed = tmp_path / "committed"
    committed.mkdir()
    for name in ("pipeline.json", "table_4_4.json", "table_4_5.json"):
        (committed / name).write_bytes(((pipe if name == "pipeline.json" else full) / name).read_bytes())
    again = run_report(committed, "--out", tmp_path / "redrawn")
    assert again.returncode == 0, again.stderr
    for stem in ("table_4_4", "table_4_5"):
        assert (tmp_path / "redrawn" / f"{stem}.md").read_text() == (full / f"{stem}.md").read_text(), stem
        assert json.loads((tmp_path / "redrawn" / f"{stem}.json").read_text()) == json.loads(
            (full / f"{stem}.json").read_text())
    assert "the curves need the run folders, not redrawn" in again.stdout
    assert not (tmp_path / "redrawn" / "curves_MinAtar_Breakout-v1.png").exists()

    # into the folder itself: the markdown again, the json untouched (a redraw loses nothing)
    before = (committed / "table_4_4.json").read_bytes()
    assert run_report(committed).returncode == 0
    assert (committed / "table_4_4.json").read_bytes() == before
    assert (committed / "table_4_4.md").read_text() == (full / "table_4_4.md").read_text()

    # a table written before it held its window's text: the window from its rows' run lengths
    for stem in ("table_4_4", "table_4_5"):
        table = json.loads((full / f"{stem}.json").read_text())
        del table["window"]
        (committed / f"{stem}.json").write_text(json.dumps(table))
    assert run_report(committed).returncode == 0
    for stem in ("table_4_4", "table_4_5"):
        assert (committed / f"{stem}.md").read_text() == (full / f"{stem}.md").read_text(), stem
    (committed / "table_4_4.json").write_bytes(before)

    # a table written before its rows named their source: its committed markdown stands
    old = json.loads(before)
    del old["sources"]
    (committed / "table_4_4.json").write_text(json.dumps(old))
    (committed / "table_4_4.md").write_text("the committed table")
    kept = run_report(committed)
    assert kept.returncode == 0 and "written by an earlier report.py (no sources field)" in kept.stdout
    assert (committed / "table_4_4.md").read_text() == "the committed table"

    old = json.loads(before)
    del old["rows"][0]["checkpoint"]
    (committed / "table_4_4.json").write_text(json.dumps(old))
    broken = run_report(committed)
    assert broken.returncode == 1 and "table_4_4.json: field 'checkpoint' missing" in broken.stderr
    assert broken.stderr.count("\n") == 1
