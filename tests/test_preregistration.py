"""preregistration.py: a pre-registration file is read field by field with one-line errors, disagrees with the
pipeline's flags where they differ, its stopping rule runs the planned seeds in order and stops at the first N that
plateau or M tried, and every departure from it is listed; pipeline.py --replicates --preregistration refuses a file
that disagrees with its flags before anything starts, and a tiny real sweep runs the planned seeds in order, stops
by the rule, exits 3 with no replicate left and records the file's sha256 in every record."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import pipeline_plan
from protocol import preregistration as prereg_mod
from test_replicates import EVAL_ARGS, GAME, TRAIN_ARGS, pipeline_argv

ROOT = Path(__file__).resolve().parents[1]


def design(**changes) -> dict:
    """The design of test_replicates.pipeline_argv's pipelines (tiny budgets)."""
    return {"env_id": GAME, "contexts": 2, "base_timesteps": 1024, "context_budget_multiple": 1.5, "baselines": True,
            "train_args": TRAIN_ARGS, "context_train_args": "", "eval_args": EVAL_ARGS, "eval_episodes": 4,
            "select_episodes": 2, "whole_games": 5, "whole_game_seed": 1000, **changes}


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    return "[" + ", ".join(toml_value(x) for x in v) + "]"


def write(path: Path, top: dict | None = None, **tables) -> Path:
    """A pre-registration: the defaults below, with tables[name] = {key: value or None (left out)} merged in."""
    defaults = {"design": design(),
                "seeds": {"base_seeds": [7, 8, 9, 10], "plateaued_bases_needed": 2, "max_bases_tried": 4},
                "analysis": {"agents": ["base_final", "fresh_memento_score", "memento_pnn_score"],
                             "primary": [["memento_pnn_score", "fresh_memento_score"]],
                             "secondary": [["memento_pnn_score", "base_final"]],
                             "test": "sign-flip exact paired over bases", "correction": "holm", "alpha": 0.05,
                             "exclusion": "only the plateau rule"}}
    top = {"expectation": "Memento-PNN above the fresh network: the laterals transfer the base's features.",
           **(top or {})}
    lines = [f"{k} = {toml_value(v)}" for k, v in top.items() if v is not None]
    for name, table in defaults.items():
        merged = {**table, **tables.get(name, {})}
        lines += ["", f"[{name}]", *(f"{k} = {toml_value(v)}" for k, v in merged.items() if v is not None)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_module_docstrings_example_is_a_valid_preregistration(tmp_path):
    import textwrap

    doc = prereg_mod.__doc__
    path = tmp_path / "example.toml"
    path.write_text(textwrap.dedent(doc[doc.index("    expectation = "):doc.index("Optional [design] keys")]))
    p = prereg_mod.load(path)
    assert p.base_seeds == tuple(range(7, 23)) and (p.plateaued_bases_needed, p.max_bases_tried) == (8, 16)
    assert ("memento_pnn_score", "random_column_pnn_score") in p.primary and set(p.design) == set(prereg_mod.DESIGN)


def test_load_reads_every_field(tmp_path):
    p = prereg_mod.load(write(tmp_path / "plan.toml"))
    assert p.env_id == GAME and p.design["context_budget_multiple"] == 1.5 and p.design["train_args"] == TRAIN_ARGS
    assert p.base_seeds == (7, 8, 9, 10) and (p.plateaued_bases_needed, p.max_bases_tried) == (2, 4)
    assert p.primary == (("memento_pnn_score", "fresh_memento_score"),) and p.alpha == 0.05
    assert p.sha256 == prereg_mod.sha256(tmp_path / "plan.toml") and len(p.sha256) == 64
    # an integer budget multiple is read as the number it is; the optional design keys are read when given
    p = prereg_mod.load(write(tmp_path / "int.toml", design={"context_budget_multiple": 2, "probe_args": "--x"}))
    assert p.design["context_budget_multiple"] == 2.0 and p.design["probe_args"] == "--x"


@pytest.mark.parametrize("top, tables, message", [
    ({}, {"analysis": {"alpha": None}}, "field 'analysis.alpha' is missing, expected a number"),
    ({}, {"design": {"contexts": "two"}}, "field 'design.contexts' is 'two', expected an integer"),
    ({}, {"design": {"baselines": 1}}, "field 'design.baselines' is 1, expected true or false"),
    ({}, {"design": {"base_timesteps": True}}, "field 'design.base_timesteps' is True, expected an integer"),
    ({}, {"design": {"num_envs": 8}}, "field 'design.num_envs' is not a design flag"),
    ({}, {"seeds": {"base_seeds": [7, 7]}}, "field 'seeds.base_seeds' is [7, 7], expected a non-empty list"),
    ({}, {"seeds": {"max_bases_tried": 9}}, "expected 1 <= needed <= tried <= 4"),
    ({}, {"analysis": {"primary": [["memento_pnn_score", "memento"]]}}, "field 'analysis.primary[0]' names 'memento'"),
    ({}, {"analysis": {"primary": ["memento_pnn_score"]}}, "field 'analysis.primary[0]' is 'memento_pnn_score'"),
    ({}, {"analysis": {"test": "welch"}}, "field 'analysis.test' is 'welch', expected 'sign-flip exact paired"),
    ({}, {"analysis": {"alpha": 5}}, "field 'analysis.alpha' is 5.0, expected a number in (0, 1)"),
    ({"expectation": " "}, {}, "field 'expectation' is empty, expected text"),
    ({"expectation": None}, {}, "field 'expectation' is missing, expected a string"),
])
def test_load_errors_are_one_line_naming_the_file_and_field(tmp_path, top, tables, message):
    path = write(tmp_path / "plan.toml", top, **tables)
    with pytest.raises(prereg_mod.PreregistrationError) as e:
        prereg_mod.load(path)
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value) and message in str(e.value), str(e.value)


def test_unreadable_files_are_one_line(tmp_path):
    with pytest.raises(prereg_mod.PreregistrationError, match="not found, expected a pre-registration"):
        prereg_mod.load(tmp_path / "none.toml")
    (tmp_path / "bad.toml").write_text("game = \n")
    with pytest.raises(prereg_mod.PreregistrationError, match=r"bad.toml: not readable TOML \(.*line 1"):
        prereg_mod.load(tmp_path / "bad.toml")
    (tmp_path / "flat.toml").write_text('design = "x"\n')
    with pytest.raises(prereg_mod.PreregistrationError, match="field 'design' is 'x', expected a table"):
        prereg_mod.load(tmp_path / "flat.toml")


def matching_args(**changes) -> pipeline_plan.Args:
    return dataclasses.replace(pipeline_plan.Args(**design(), replicates=True, base_seeds=(7, 8)), **changes)


def test_check_against_catches_a_differing_flag(tmp_path):
    p = prereg_mod.load(write(tmp_path / "plan.toml"))
    assert prereg_mod.check_against(p, matching_args()) == []
    # flag strings compare as words; settings the design does not fix (the compared agents' seeds) do not count
    assert prereg_mod.check_against(p, matching_args(train_args="  " + TRAIN_ARGS.replace(" ", "  "), seeds=(3,))) == []
    wrong = prereg_mod.check_against(p, matching_args(train_args=TRAIN_ARGS + " --learning-rate 1e-3",
                                                      context_budget_multiple=1.0))
    assert len(wrong) == 2 and wrong[0].startswith("--context-budget-multiple is 1.0, the pre-registration's "
                                                   "'design.context_budget_multiple' is 1.5")
    assert "--train-args is" in wrong[1] and "--learning-rate 1e-3" in wrong[1]
    assert prereg_mod.check_against(p, matching_args(base_seeds=(7, 8, 9, 10))) == []  # the whole plan
    assert prereg_mod.check_against(p, matching_args(base_seeds=(8, 9))) == [
        "--base-seeds 8 9 is not a prefix of the planned order 7 8 9 10 ('seeds.base_seeds')"]
    # a pipeline.json's args (lists, not tuples) compare the same way
    assert prereg_mod.check_against(p, json.loads(json.dumps(dataclasses.asdict(matching_args())))) == []


def run_rule(p, plateaus: dict[int, bool], slots: int = 1) -> tuple[list[int], str]:
    """The sweep's loop on known outcomes: start what the rule says, finish the oldest running base, repeat."""
    outcomes, started = {}, []
    while True:
        step = prereg_mod.next_seeds(p, outcomes, slots - sum(v is None for v in outcomes.values()))
        for s in step.start:
            outcomes[s] = None
            started.append(s)
        running = [s for s in started if outcomes[s] is None]
        if not running:
            return started, step.stop
        outcomes[running[0]] = plateaus[running[0]]


def test_the_stopping_rule_runs_the_planned_seeds_in_order_until_n_plateau_or_m_tried(tmp_path):
    seeds = list(range(7, 23))  # 16 planned seeds, 5 plateaued needed, at most 16 tried
    p = prereg_mod.load(write(tmp_path / "plan.toml", seeds={"base_seeds": seeds, "plateaued_bases_needed": 5,
                                                             "max_bases_tried": 16}))
    plateaus = {s: s in (7, 9, 10, 13, 16, 17, 20) for s in seeds}  # the 5th plateau is seed 16
    started, stop = run_rule(p, plateaus)
    assert started == list(range(7, 17)) and stop == "rule met: 5 bases plateaued (needed 5) after 10 tried"
    # two at a time: still in order, never a 6th plateaued base, and no more than one extra base tried
    started, stop = run_rule(p, plateaus, slots=2)
    assert started == sorted(started) and started[:10] == list(range(7, 17)) and len(started) <= 11
    assert sum(plateaus[s] for s in started) == 5 and stop.startswith("rule met: 5 bases plateaued")
    # too few plateaus: the rule stops after M tried
    few = prereg_mod.load(write(tmp_path / "few.toml", seeds={"base_seeds": seeds, "plateaued_bases_needed": 5,
                                                              "max_bases_tried": 12}))
    started, stop = run_rule(few, {s: s in (7, 9, 10, 13, 20) for s in seeds})
    assert started == seeds[:12] and stop == "12 bases tried (at most 12), 4 plateaued of the 5 needed"
    # a given prefix of the planned order ends the sweep early, and says so
    step = prereg_mod.next_seeds(p, {7: True, 8: False}, 1, order=(7, 8))
    assert step.start == () and step.stop.startswith("the given seeds are all tried (2 of at most 16)")
    # while a base runs and could be the last one needed, nothing more starts, and nothing is decided
    assert prereg_mod.next_seeds(p, {7: True, 8: True, 9: True, 10: True, 11: None}, 2) == prereg_mod.Next((), None)


def sweep_record(entries: dict[int, str], prereg, **extra) -> dict:
    return {"preregistration": {"path": prereg.path, "sha256": prereg.sha256},
            "games": {str(s): {"out": f"base_s{s}", "status": st, "started_at": f"2026-12-21T0{i}:00:00+00:00",
                               "history": [{"status": st}]} for i, (s, st) in enumerate(entries.items())}, **extra}


def base_record(seed: int, plateau: bool, prereg, **args) -> dict:
    a = json.loads(json.dumps(dataclasses.asdict(matching_args(base_seeds=(seed,), seeds=(seed,), **args))))
    return {"args": a, "preregistration": {"path": prereg.path, "sha256": prereg.sha256},
            "selections": {"c1": {"plateau_steps": {f"c1_base_s{seed}": 1000 if plateau else None}}},
            "stages": {f"c1_base_s{seed}": {"attempts": [{"action": "start"}, {"action": "resume"}]}}}


def test_departures_list_each_way_a_run_left_the_plan(tmp_path):
    p = prereg_mod.load(write(tmp_path / "plan.toml"))  # seeds 7 8 9 10, 2 plateaued needed, at most 4 tried
    clean = sweep_record({7: "done", 8: "left_out", 9: "done"}, p)
    records = {7: base_record(7, True, p), 8: base_record(8, False, p), 9: base_record(9, True, p)}
    assert prereg_mod.departures(p, clean, records) == []
    # seed 8 skipped, 10 run after the rule was met, 99 not planned, 7 re-run with another outcome and its base
    # restarted from scratch, base 9's flags and sha256 differ, the sweep's sha256 differs
    bad = sweep_record({7: "done", 9: "done", 10: "done", 99: "done"}, p)
    bad["preregistration"]["sha256"] = "0" * 64
    bad["games"]["7"]["history"] = [{"status": "left_out"}, {"status": "done"}]
    records = {7: base_record(7, True, p), 9: base_record(9, True, p, eval_episodes=8), 10: base_record(10, True, p)}
    records[7]["stages"]["c1_base_s7"]["attempts"].append({"action": "start"})
    records[9]["preregistration"] = {"path": "old.toml", "sha256": "f" * 64}
    got = prereg_mod.departures(p, bad, records)
    expected = ["replicates_sweep.json records pre-registration sha256 000000000000",
                "seed 99 was run but is not in the planned order",
                "seed 8 skipped: a seed after it in the planned order was run",
                "seed 10 was run after the stopping rule had stopped the sweep (rule met: 2 bases plateaued",
                "seed 7 re-run: it ended left_out, then done",
                "seed 7: its base run was started from scratch 2 times (base_s7/pipeline.json)",
                "base_s9/pipeline.json: --eval-episodes is 8, the pre-registration's 'design.eval_episodes' is 4",
                "base_s9/pipeline.json records pre-registration sha256 ffffffffffff (old.toml)"]
    assert len(got) == len(expected), got
    for message in expected:
        assert sum(g.startswith(message) for g in got) == 1, (message, got)
    # not finished: the rule is neither met nor exhausted; a base still running is not known; no record at all
    partial = sweep_record({7: "done", 8: "running"}, p)
    got = prereg_mod.departures(p, partial, {7: {**base_record(7, True, p), "preregistration": None}})
    assert got == ["seed 8 is running: whether it plateaued is not known",
                   "base_s7/pipeline.json records no pre-registration (run without --preregistration)"]
    got = prereg_mod.departures(p, sweep_record({7: "left_out"}, p), {7: base_record(7, False, p)})
    assert got == ["the stopping rule is not reached: 0 of 2 bases plateaued after 1 of at most 4 tried"]


def sweep_argv(out: Path, plan: Path, *extra: str, base_timesteps: str = "1024") -> list[str]:
    return [*pipeline_argv(out, "--replicates", "--preregistration", str(plan), *extra, train_args=TRAIN_ARGS),
            "--base-timesteps", base_timesteps]


def test_the_sweep_refuses_a_file_that_disagrees_and_dry_runs_a_matching_one(tmp_path):
    plan = write(tmp_path / "plan.toml")
    out = tmp_path / "sweep"
    for extra, file, message in (
            (("--context-budget-multiple", "2"), plan, "--context-budget-multiple is 2.0, the pre-registration's"),
            (("--base-seeds", "8", "7"), plan, "--base-seeds 8 7 is not a prefix of the planned order 7 8 9 10"),
            ((), tmp_path / "none.toml", "none.toml: not found, expected a pre-registration"),
            ((), write(tmp_path / "bad.toml", analysis={"alpha": "0.05"}), "field 'analysis.alpha' is '0.05'")):
        run = subprocess.run(sweep_argv(out, file, "--dry-run", *extra), capture_output=True, text=True, timeout=120)
        assert run.returncode not in (0, 3) and run.stderr.startswith("error: --preregistration" if file == plan
                                                                      else "error: "), run.stderr
        assert message in run.stderr and run.stderr.count("\n") == 1 and not out.exists(), run.stderr
    run = subprocess.run(sweep_argv(out, plan, "--dry-run", "--games-at-once", "2"), capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    digest = prereg_mod.sha256(plan)[:12]
    assert f"pre-registration {plan} (sha256 {digest}): base seeds in order 7 8 9 10" in run.stdout
    assert run.stdout.count("# dry run:") == 2 and "c1_base_s7" in run.stdout and "c1_base_s8" in run.stdout
    assert "c1_base_s9" not in run.stdout and not out.exists()  # the first two planned seeds, nothing written


def test_a_preregistered_sweep_runs_the_planned_seeds_in_order_and_stops_by_its_rule(tmp_path):
    """No base plateaus (the default window is never reached in 256 steps): seeds tried in the planned order 3 1 2
    until M = 2 were tried, then the sweep exits 3 (no replicate left). Base 3 ran before without the file: its done
    stages stay done with the field added."""
    plan = write(tmp_path / "plan.toml", design={"base_timesteps": 256},
                 seeds={"base_seeds": [3, 1, 2], "plateaued_bases_needed": 1, "max_bases_tried": 2})
    out = tmp_path / "sweep"
    first = subprocess.run([*pipeline_argv(out / "base_s3", "--require-plateau", "--base-seeds", "3", "--seeds", "3",
                                           train_args=TRAIN_ARGS), "--base-timesteps", "256"],
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 3, first.stdout[-3000:] + first.stderr[-2000:]
    run = subprocess.run(sweep_argv(out, plan, base_timesteps="256"), capture_output=True, text=True, timeout=600)
    assert run.returncode == 3, run.stdout[-4000:] + run.stderr[-2000:]
    assert "[base_s3] ==> [c1_base_s3] skip: done" in run.stdout
    assert "no further base started: 2 bases tried (at most 2), 0 plateaued of the 1 needed" in run.stdout
    assert "no replicate is left" in run.stdout
    record = json.loads((out / "replicates_sweep.json").read_text())
    assert list(record["games"]) == ["3", "1"] and not (out / "base_s2").exists()
    assert [g["status"] for g in record["games"].values()] == ["left_out", "left_out"]
    assert record["games"]["3"]["started_at"] <= record["games"]["1"]["started_at"]
    digest = prereg_mod.sha256(plan)
    assert record["preregistration"] == {"path": str(plan), "sha256": digest, "stop": record["preregistration"]["stop"]}
    for s in (3, 1):
        p = json.loads((out / f"base_s{s}" / "pipeline.json").read_text())
        assert p["preregistration"] == {"path": str(plan), "sha256": digest}
        assert p["args"]["preregistration"] == str(plan)
    report = subprocess.run([sys.executable, str(ROOT / "replicates.py"), str(out), "--bootstrap-resamples", "50"],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr[-2000:]
    result = json.loads((out / "replicates.json").read_text())
    assert result["preregistration"]["sha256"] == digest and result["departures"] == []
    md = (out / "replicates.md").read_text()
    assert "No replicate has whole games yet." in md and "## Departures from the pre-registration\n\nNone." in md
