"""pipeline.py and report.py with real stage scripts on a real (MinAtar) game: K = 3 contexts with the Table 4.4
baselines, interrupted by SIGINT in the middle of a training stage, rerun to completion, rerun once more (all
skipped); the lineage of every checkpoint against pipeline.json; the report from those runs; --dry-run's commands."""

import json
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from memento_env import MementoBuffer, sha256_file
from pnn import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
GAME = "MinAtar/Breakout-v1"
# MinAtar Breakout games last ~10 agent steps, so a 4-episode score window fills within the first update
TRAIN_ARGS = ("--num-envs 4 --num-steps 16 --num-minibatches 2 --update-epochs 1 --score-window-episodes 4 "
              "--save-every-updates 1 --wandb-mode disabled")
EVAL_ARGS = "--num-envs 2 --allow-large-epsilon --epsilon 0.5"


def pipeline_argv(out: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "pipeline.py"), "--env-id", GAME, "--contexts", "3", "--base-seeds", "1", "2",
            "--seeds", "1", "--baselines", "--base-timesteps", "256", "--context-timesteps", "256",
            # the four controls of K = 3 (the two of issue 39 have tests/test_controls.py): the suite's time
            "--controls", "memento", "base_final", "pnn_normal", "fresh_memento",
            "--eval-episodes", "4", "--select-episodes", "2", "--whole-games", "3", "--parallel", "2",
            "--out", str(out), f"--train-args={TRAIN_ARGS}",
            "--probe-args=--episodes-per-context 4 --max-steps-per-episode 20 --epochs 50 --num-envs 2",
            f"--eval-args={EVAL_ARGS}", *extra]


def read_record(out: Path) -> dict:
    return json.loads((out / "pipeline.json").read_text())


def updates_logged(metrics: Path) -> int:
    if not metrics.is_file():
        return 0
    return sum('"losses/policy_loss"' in line for line in metrics.read_text().splitlines())


def run_to_end(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def interrupted_then_finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe") / "breakout_pipeline"
    argv = pipeline_argv(out)
    log = open(out.parent / "first.log", "w")
    first = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, text=True)
    target = out / "runs" / "c2_memento_pnn_s1" / "metrics.jsonl"
    deadline = time.time() + 150
    while updates_logged(target) < 1:  # a training stage of context 2 is in the middle of its run
        assert first.poll() is None, (out.parent / "first.log").read_text()[-3000:]
        assert time.time() < deadline, "context 2 never started"
        time.sleep(0.05)
    first.send_signal(signal.SIGINT)
    first_rc = first.wait(timeout=120)
    log.close()
    after_first = read_record(out)
    partial_report = run_to_end([sys.executable, str(ROOT / "report.py"), str(out), "--out", str(out / "partial")])
    had_latest = {n for n in after_first["stages"] if (out / "runs" / n / "latest.pt").is_file()}
    files_before = {p: (p.stat().st_mtime_ns, sha256_file(p)) for p in (out / "runs").glob("*/*.pt")
                    if after_first["stages"][p.parent.name]["status"] == "done"}
    second = run_to_end(argv)
    after_second = read_record(out)
    third = run_to_end([*argv, "--no-report"])
    return {"out": out, "first_rc": first_rc, "first_log": (out.parent / "first.log").read_text(),
            "after_first": after_first, "partial_report": partial_report, "files_before": files_before,
            "had_latest": had_latest,
            "second": second, "after_second": after_second, "third": third, "after_third": read_record(out)}


def test_sigint_stops_the_pipeline_and_a_rerun_resumes_without_repeating_stages(interrupted_then_finished):
    r = interrupted_then_finished
    assert r["first_rc"] == 130, r["first_log"][-3000:]
    first = r["after_first"]["stages"]
    assert first["c1_base_s1"]["status"] == first["c1_base_s2"]["status"] == first["c1_eval"]["status"] == "done"
    interrupted = [n for n, s in first.items() if s["status"] == "pending" and s["starts"] == 1]
    assert "c2_memento_pnn_s1" in interrupted and all(s["status"] != "running" for s in first.values())
    assert "c2_memento_pnn_s1" in r["had_latest"]  # written on the forwarded Ctrl-C

    assert r["second"].returncode == 0, r["second"].stdout[-3000:] + r["second"].stderr[-2000:]
    second = r["after_second"]["stages"]
    # 2 base seeds and their selections, c1_eval, 2 x (5 agents + eval), whole games: base checkpoint + 10 stages of
    # context 2 + 8 of context 3 (no learned selector)
    assert len(second) == 2 + 2 + 1 + 2 * (5 + 1) + 1 + 10 + 8 and all(s["status"] == "done" for s in second.values())
    for name, s in second.items():
        if name in interrupted:
            # a run stopped after its first update resumes; one stopped before it had any checkpoint restarts
            again = "resume" if name in r["had_latest"] else "start"
            assert s["starts"] == 2 and [a["action"] for a in s["attempts"]] == ["start", again], name
            if again == "resume":
                assert f"ppo_pnn_memento.py --resume runs/{name}/latest.pt" in s["attempts"][1]["command"]
        else:  # finished stages did not run twice, and their files are untouched
            assert s["starts"] == 1, name
    for path, (mtime, digest) in r["files_before"].items():
        assert path.stat().st_mtime_ns == mtime and sha256_file(path) == digest, path
    assert "skip: done, files match pipeline.json" in r["second"].stdout
    assert (r["out"] / "table_4_4.md").is_file()  # the pipeline ran the report at the end
    # and ended with the answer: each agent's mean, the paired differences, the best agent, what the budget shows
    assert "headline (whole games from the real start" in r["second"].stdout
    assert "memento_pnn_score - base_final: " in r["second"].stdout and "best agent: " in r["second"].stdout
    assert "what this can show: " in r["second"].stdout
    # the first run said how much it would train before it started: 2 bases x 256 + 2 contexts x 5 agents x 256
    assert "planned: at most 3,072 agent steps in 12 training stage(s) left" in r["first_log"]

    assert r["third"].returncode == 0, r["third"].stderr[-2000:]
    assert r["third"].stdout.count("skip: done") == len(second)
    assert {n: s["starts"] for n, s in r["after_third"]["stages"].items()} == {n: s["starts"] for n, s in second.items()}


def test_every_checkpoint_and_buffer_lineage_agrees_with_pipeline_json(interrupted_then_finished):
    out, record = interrupted_then_finished["out"], interrupted_then_finished["after_second"]
    stages = record["stages"]
    recorded = {p: sha for s in stages.values() for p, sha in s["outputs"].items()}
    for name, s in stages.items():
        for p, sha in s["outputs"].items():
            assert sha256_file(out / p) == sha, p
        argv = s["argv"]
        flags = {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--")}
        if s["kind"] == "train":
            for file in ("best.pt", "latest.pt"):
                lineage = load_checkpoint(out / "runs" / name / file)["lineage"]
                assert lineage["mode"] == {"base": "base", "base_final": "continued_base", "memento": "memento",
                                           "memento_pnn": "memento_pnn", "pnn_normal": "pnn_normal",
                                           "fresh_memento": "fresh_memento"}[s["agent"]]
                if s["agent"] == "base":
                    assert lineage["parent_checkpoint"] is None
                    continue
                if s["agent"] == "fresh_memento":  # no checkpoint: a fresh network on the context's buffer
                    assert lineage["parent_checkpoint"] is None and "--init-checkpoint" not in flags
                    assert lineage["memento_buffer_sha256"] == recorded[flags["--memento-buffer"]]
                    continue
                assert lineage["parent_checkpoint"] == flags["--init-checkpoint"]
                assert lineage["parent_checkpoint_sha256"] == recorded[flags["--init-checkpoint"]]
                assert lineage["parent_checkpoint_sha256"] == s["inputs"][flags["--init-checkpoint"]]
                if s["agent"] in ("base_final", "pnn_normal"):
                    assert lineage["memento_buffer"] is None
                else:
                    assert flags["--memento-buffer"] == f"buffers/c{s['context'] - 1}_buffer.npz"
                    assert lineage["memento_buffer_sha256"] == recorded[flags["--memento-buffer"]]
        elif s["kind"] in ("eval", "whole_game"):
            prov = MementoBuffer.load(out / flags["--output"]).metadata["provenance"]
            assert prov["checkpoint_sha256"] == recorded[flags["--checkpoint"]]
            assert prov["seed"] == (1 if s["kind"] == "eval" else 1000)  # test games apart from buffer games
            if s["kind"] == "eval" and s["context"] >= 2:  # Sec. 4.2.2: column k evaluated from buffer k-1's states
                assert prov["source_buffer_sha256"] == recorded[f"buffers/c{s['context'] - 1}_buffer.npz"]
    # the compared agents of context 2 share one start checkpoint, chosen by the selection games; in context 3
    # Memento-PNN goes on from the chosen seed's latest.pt, each control from its own context-2 run's latest.pt
    for k in (2, 3):
        agents = ("memento_pnn", "memento", "base_final", "pnn_normal")
        starts = {a: stages[f"c{k}_{a}_s1"]["argv"][stages[f"c{k}_{a}_s1"]["argv"].index("--init-checkpoint") + 1]
                  for a in agents}
        chosen = record["selections"][f"c{k - 1}"]["chosen"]
        if k == 3:
            assert starts == {"memento_pnn": record["selections"]["c2"]["checkpoint"],
                              **{a: f"runs/c2_{a}_s1/latest.pt" for a in agents[1:]}}
            assert load_checkpoint(out / "runs/c3_memento_s1/latest.pt")["lineage"]["foreign_buffer"] is True
        starts = set(starts.values())
        if k == 2:
            assert starts == {record["selections"]["c1"]["checkpoint"]}
        if k == 2:
            selected = record["selections"]["c1"]["selected"]
            assert selected[chosen]["mean"] == max(v["mean"] for v in selected.values())
            selection = json.loads((out / f"selections/{chosen}.json").read_text())
            assert selection["chosen"] == record["selections"]["c1"]["checkpoint"]
            assert selection["chosen_mean"] == max(c["mean"] for c in selection["candidates"])
            assert all(len(c["scores"]) == 2 for c in selection["candidates"])
            continue
        assert record["selections"]["c2"]["checkpoint"] == f"runs/{chosen}/latest.pt"
        scores = record["selections"][f"c{k - 1}"]["best_scores"]
        assert scores[chosen] == max(scores.values())
        assert scores[chosen] == load_checkpoint(out / "runs" / chosen / "best.pt")["train_state"]["best_score"]


def test_memento_pnn_columns_keep_their_parents_columns_bit_identical(interrupted_then_finished):
    out, record = interrupted_then_finished["out"], interrupted_then_finished["after_second"]
    for k in (2, 3):  # column k trained; columns 1..k-1 frozen: bitwise the parent checkpoint's
        parent = load_checkpoint(out / record["selections"][f"c{k - 1}"]["checkpoint"])["model"]
        child = load_checkpoint(out / f"runs/c{k}_memento_pnn_s1/latest.pt")["model"]
        assert child["architecture"]["num_columns"] == parent["architecture"]["num_columns"] + 1 == k
        frozen = parent["state_dict"]  # all of the parent's columns
        assert frozen and all(torch.equal(child["state_dict"][n], t) for n, t in frozen.items())


def test_report_writes_the_tables_and_figures(interrupted_then_finished):
    out = interrupted_then_finished["out"]
    partial = interrupted_then_finished["partial_report"]
    assert partial.returncode == 0, partial.stderr[-2000:]
    assert "missing or incomplete" in partial.stdout and "c2_memento_pnn_s1" in partial.stdout
    assert (out / "partial" / "table_4_4.md").is_file()

    result = run_to_end([sys.executable, str(ROOT / "report.py"), str(out), "--final-steps", "128"])
    assert result.returncode == 0, result.stderr[-2000:]
    assert "missing" not in result.stdout
    table = json.loads((out / "table_4_4.json").read_text())
    assert [row["context"] for row in table["rows"]] == [2, 3]
    for row in table["rows"]:
        assert all(row["agents"][a]["n"] == 1 for a in ("base_final", "memento", "memento_pnn")), row
        assert row["checkpoint"]["score"] is not None and row["checkpoint"]["global_step"] > 0
        assert set(row["improvements"]) >= {"memento_vs_base_final", "memento_pnn_vs_base_final",
                                            "memento_pnn_vs_checkpoint"}
    record = read_record(out)
    assert table["rows"][0]["checkpoint"]["run"] == record["selections"]["c1"]["chosen"]
    assert table["rows"][1]["checkpoint"]["run"] == record["selections"]["c2"]["chosen"]
    md = (out / "table_4_4.md").read_text()
    assert "| Breakout (MinAtar) | 2 |" in md and "Memento-PNN" in md
    t45 = json.loads((out / "table_4_5.json").read_text())
    assert [c["context"] for c in t45["rows"][0]["contexts"]] == [1, 2, 3]
    for png in ("curves_MinAtar_Breakout-v1.png", "contexts_MinAtar_Breakout-v1.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, png


def parse_dry_run(stdout: str) -> dict[str, tuple[str, list[str]]]:
    commands = {}
    for line in stdout.splitlines():
        if line.startswith("==> ["):
            name = line[5:line.index("]")]
            shell = line.split(": ", 1)[1]
            cd, cmd = shell.split(" && ", 1)
            commands[name] = (shlex.split(cd)[1], shlex.split(cmd))
    return commands


def test_dry_run_prints_every_command_and_runs_nothing(tmp_path):
    out = tmp_path / "dry"
    argv = [sys.executable, str(ROOT / "pipeline.py"), "--env-id", GAME, "--contexts", "3", "--base-seeds", "3", "4",
            "--seeds", "1", "2", "--baselines", "--base-timesteps", "5000", "--context-timesteps", "7000",
            "--eval-episodes", "9", "--out", str(out), "--train-args=--num-envs 8 --wandb-mode disabled",
            "--eval-args=--num-envs 16", "--whole-game-args=--max-episode-frames 5000", "--dry-run"]
    result = run_to_end(argv)
    assert result.returncode == 0, result.stderr
    assert not out.exists()  # nothing written
    commands = parse_dry_run(result.stdout)
    # base seeds, selections, c1_eval, context 2 (7 agents x 2 seeds + eval), context 3 (6 x 2 + eval: no
    # random_column_pnn), whole games: 1 + 2 x 14 of context 2 and 2 x 10 of context 3
    assert len(commands) == 2 + 2 + 1 + (7 * 2 + 1) + (6 * 2 + 1) + 1 + 2 * 14 + 2 * 10
    assert {cwd for cwd, _ in commands.values()} == {str(out)}
    assert "assume the first seed" in result.stdout

    def flags(cmd):
        return {cmd[i]: (cmd[i + 1] if i + 1 < len(cmd) and not cmd[i + 1].startswith("--") else True)
                for i in range(len(cmd)) if cmd[i].startswith("--")}

    for name, (_, cmd) in commands.items():
        assert cmd[0] == sys.executable
        f = flags(cmd)
        if name.startswith("c1_select_s"):
            assert cmd[1] == str(ROOT / "protocol" / "select_checkpoint.py") and f["--run"] == f"runs/c1_base_s{name[-1]}"
            assert f["--seed"] == "100" and f["--num-envs"] == "16"
            continue
        if name.startswith(("wg_", "stack_", "probe_")):
            if name.startswith("wg_"):  # whole games: the test seed, never a buffer's
                assert f["--seed"] == "1000" and f["--num-episodes"] == "200"
                assert cmd[-4:] == ["--num-envs", "16", "--max-episode-frames", "5000"]  # --whole-game-args: here only
                assert f["--output"].startswith("whole_games/")
            if name.startswith("wg_memento_pnn_"):
                assert f["--checkpoint"] == f"runs/c2_memento_pnn_s{name[-1]}/latest.pt"
            if name.startswith("wg_c3_"):  # context 3's agents: their c3 runs, or stacks of columns 1..3
                assert f["--output"].startswith("whole_games/c3_")
                assert ("c3_" in f["--checkpoint"]) and f.get("--column") in (None, "3")
            if name.startswith("stack_c3_"):
                tops = cmd[cmd.index("--stack") + 2:cmd.index("--output")]
                top = ("memento" if "_memento_score_" in name and "fresh" not in name else "fresh_memento_wide"
                       if "_wide_" in name else "fresh_memento")
                assert tops == [f"runs/c{j}_{top}_s{name[-1]}/latest.pt" for j in (2, 3)], cmd
            continue
        if "_eval" in name:
            assert cmd[1] == str(ROOT / "evaluate_memento_buffer.py") and cmd[-2:] == ["--num-envs", "16"]
            k = int(name[1])
            assert f["--output"] == f"buffers/c{k}_buffer.npz" and f["--num-episodes"] == "9" and f["--seed"] == "1"
            chain = "runs/c1_base_s3/best.pt" if k == 1 else f"runs/c{k}_memento_pnn_s1/latest.pt"
            assert f["--checkpoint"] == chain  # dry run: the first seed stands in for the best one
            assert f.get("--memento-buffer") == (None if k == 1 else f"buffers/c{k - 1}_buffer.npz")
            continue
        assert cmd[1] == str(ROOT / "ppo_pnn_memento.py")
        assert cmd[-4:] == ["--num-envs", "8", "--wandb-mode", "disabled"]  # --train-args come last
        assert f["--run-name"] == name and f["--env-id"] == GAME and f["--seed"] == name.rsplit("_s", 1)[1]
        k, agent = int(name[1]), name[3:].rsplit("_s", 1)[0]
        if agent == "base":
            assert f["--total-timesteps"] == "5000" and f["--stop-on-plateau"] is True and "--init-checkpoint" not in f
            continue
        assert f["--total-timesteps"] == "7000" and "--stop-on-plateau" not in f
        if agent in ("fresh_memento", "fresh_memento_wide"):  # the no-laterals controls: the same buffer, no checkpoint
            assert "--init-checkpoint" not in f and f["--memento-buffer"] == f"buffers/c{k - 1}_buffer.npz"
            assert f.get("--capacity-of-column") == (str(k) if agent == "fresh_memento_wide" else None)
            continue
        if agent == "random_column_pnn":  # Memento-PNN's inputs, over the base column at its initialisation
            assert k == 2 and f["--init-checkpoint"] == "runs/c1_base_s3/best.pt"
            assert f["--memento-buffer"] == "buffers/c1_buffer.npz" and f["--untrained-earlier-columns"] is True
            continue
        assert f["--init-checkpoint"] == ("runs/c1_base_s3/best.pt" if k == 2 else "runs/c2_memento_pnn_s1/latest.pt"
                                          if agent == "memento_pnn" else f"runs/c2_{agent}_s{f['--seed']}/latest.pt")
        assert ("--allow-foreign-buffer" in f) == (k == 3 and agent == "memento")
        assert f.get("--memento-buffer") == (None if agent in ("base_final", "pnn_normal")
                                             else f"buffers/c{k - 1}_buffer.npz")
        assert ("--no-add-column" in f) == (agent == "memento")
        assert ("--add-column" in f) == (agent == "pnn_normal")


def test_whole_games_json_holds_every_agent_on_disjoint_seeds_with_the_code(interrupted_then_finished):
    from protocol import pipeline_plan

    out, record = interrupted_then_finished["out"], interrupted_then_finished["after_second"]
    data = json.loads((out / "whole_games.json").read_text())
    new_controls = ("fresh_memento_wide_score", "random_column_pnn_score")  # not in this pipeline's --controls
    assert list(data["agents"]) == [a for a in pipeline_plan.WHOLE_GAME_AGENTS if a not in new_controls]
    assert data["eval_seed"] == 1000 and 1000 not in data["buffer_seeds"] + data["probe_game_seeds"]
    assert data["eval_seed"] != data["select_seed"]
    for agent, entry in data["agents"].items():
        assert all(len(scores) == 3 for scores in entry["seeds"].values()), agent
        stage = "wg_base_checkpoint" if agent == "base_checkpoint" else f"wg_{agent}_s1"
        checkpoint = record["stages"][stage]["argv"][record["stages"][stage]["argv"].index("--checkpoint") + 1]
        assert set(entry["checkpoints"].values()) == {sha256_file(out / checkpoint)}
    assert data["agents"]["base_checkpoint"]["seeds"].keys() == {record["selections"]["c1"]["chosen"][-1]}
    for agent in ("memento_score", "memento_pnn_score", "memento_pnn_learned"):
        shares = data["agents"][agent]["column_shares"]["1"]
        assert len(shares) == 2 and abs(sum(shares) - 1) < 1e-9
    # context 3: the same games; Memento-PNN and the stacks play 3 columns by the same score switch
    data3 = json.loads((out / "whole_games_c3.json").read_text())
    assert data3["context"] == 3 and data3["eval_seed"] == 1000
    assert list(data3["agents"]) == [a for a in pipeline_plan.WHOLE_GAME_AGENTS
                                     if a not in ("base_checkpoint", "memento_pnn_learned", *new_controls)]
    for agent in ("memento_score", "fresh_memento_score", "memento_pnn_score"):
        stage = record["stages"][f"wg_c3_{agent}_s1"]
        prov = MementoBuffer.load(out / f"whole_games/c3_{agent}_s1.npz").metadata["provenance"]
        assert len(data3["agents"][agent]["column_shares"]["1"]) == 3
        assert [b["sha256"] for b in prov["context_buffers"]] == [
            record["stages"][f"c{k}_eval"]["outputs"][f"buffers/c{k}_buffer.npz"] for k in (1, 2)], stage["argv"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert record["code"]["commit"] == data["commit"] == head and isinstance(record["code"]["dirty"], bool)
    assert record["code"]["scripts"]["pipeline.py"] == sha256_file(ROOT / "pipeline.py")
    assert all(s["code"]["commit"] == head for s in record["stages"].values())


def test_a_run_whose_input_changed_is_not_resumed(tmp_path):
    import pipeline

    out = tmp_path / "p"
    args = pipeline.Args(env_id=GAME, out=str(out))
    p = pipeline.Pipeline(args, out, None, dry_run=False)
    run = out / "runs" / "c1_base_s1"
    run.mkdir(parents=True)
    (run / "latest.pt").write_bytes(b"x")
    (out / "input.pt").write_bytes(b"parent")
    p.rec("c1_base_s1")["inputs"] = {"input.pt": sha256_file(out / "input.pt")}
    assert p.decide(p.by_name["c1_base_s1"])[0] == "resume"
    (out / "input.pt").write_bytes(b"another parent")
    with pytest.raises(pipeline.PipelineError, match="cannot resume: its input input.pt changed"):
        p.decide(p.by_name["c1_base_s1"])


def test_parallel_stages_share_the_cores(tmp_path):
    import os

    import pipeline

    args = pipeline.Args(env_id=GAME, parallel=2, baselines=True, train_args="--num-envs 4")
    p = pipeline.Pipeline(args, tmp_path / "p", None, dry_run=True)
    threads = str(max(1, (os.cpu_count() or 1) // 2))
    cmd = p.commands.fresh_command(p.by_name["c1_base_s1"])
    assert cmd[cmd.index("--torch-threads") + 1] == threads
    args = pipeline.Args(env_id=GAME, parallel=2, train_args="--torch-threads 3")
    cmd = pipeline.Pipeline(args, tmp_path / "q", None, dry_run=True).commands.fresh_command(p.by_name["c1_base_s1"])
    assert cmd.count("--torch-threads") == 1 and cmd[cmd.index("--torch-threads") + 1] == "3"


def test_bad_input_is_one_line_error(tmp_path):
    for extra, message in ((["--contexts", "0"], "--contexts 0"), (["--seeds", "1", "1"], "a seed appears twice"),
                           (["--train-args=--num-envs '8"], "not shell syntax"),
                           (["--whole-game-seed", "1"], "--whole-game-seed 1: is also --buffer-seed"),
                           (["--whole-game-seed", "1500"], "is also --probe-seed"),
                           (["--eval-args=--seed 3"], "--eval-args sets --seed"),
                           (["--eval-args=--seed=3"], "--eval-args sets --seed"),  # the = form too (it overrode the seed)
                           (["--eval-args=--repeat-action-probability 0.25"], "expected it in --whole-game-args"),
                           (["--env-id", "MinAtar/Breakout-v1", "--whole-game-args=--repeat-action-probability 0.25"],
                            "MinAtar/Breakout-v1 is not an Atari game"),
                           (["--env-id", "MinAtar/Breakout-v1", "--whole-game-args=--repeat-action-probability=0.25"],
                            "MinAtar/Breakout-v1 is not an Atari game"),
                           (["--env-id", "MinAtar/Brekout-v1"], "expected 'MinAtar/<Game>-v1'"),
                           (["--train-args=--num-env 3"], "not flags of ppo_pnn_memento.py")):
        result = run_to_end([sys.executable, str(ROOT / "pipeline.py"), "--out", str(tmp_path / "x"), *extra])
        assert result.returncode != 0 and "Traceback" not in result.stderr
        assert result.stderr.strip().startswith("error:") and message in result.stderr, result.stderr
        assert not (tmp_path / "x").exists()  # nothing written before the input is known to be good
    result = run_to_end([sys.executable, str(ROOT / "report.py"), str(tmp_path)])
    assert result.returncode != 0 and result.stderr.strip().startswith("error:") and "Traceback" not in result.stderr


def test_a_done_stage_stays_done_when_only_its_interpreter_folder_or_threads_differ():
    # --parallel 2 gives each stage --torch-threads 1 where --parallel 1 gave none: a rerun with it must not refuse
    # the done stages (it did: "stage probe_s2 ran with `500`, this invocation plans `500 --torch-threads`")
    from pipeline import stage_settings

    ran = ["/venv/bin/python", "/old/clone/column_selector.py", "--checkpoint", "c.pt", "--seed", "500"]
    assert stage_settings(ran) == stage_settings(["python3", "/new/clone/column_selector.py", "--checkpoint", "c.pt",
                                                  "--seed", "500", "--torch-threads", "1"])
    assert stage_settings(ran) != stage_settings([*ran[:-1], "501"])
    assert stage_settings(ran) != stage_settings(["python", "/old/clone/select_checkpoint.py", *ran[2:]])
