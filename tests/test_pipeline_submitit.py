"""pipeline.py --launcher submitit-local / slurm: every stage a submitit job. A K = 2 MinAtar pipeline run as local
jobs: a terminal's Ctrl-C stops its running job cleanly; the pipeline killed while its job runs, then rerun, waits for
that job instead of starting the stage again; a job stopped by the scheduler's signal is resubmitted and resumes; a
killed job is reported as failed with its logs; then a sweep over that game and a second one (--env-ids) reruns the
failed stage and runs both pipelines to the end, one more rerun submits nothing, and report.py over the sweep folder
writes one combined table. In process (no stage runs): --launcher slurm --dry-run shows every job's resources and the
torchrun command, bad launcher input is a one-line error, and a sweep's per-game command reproduces every flag."""

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import tyro

from memento_env import sha256_file

pytest.importorskip("submitit")

import pipeline  # noqa: E402
from protocol import sweep  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
GAME, OTHER = "MinAtar/Breakout-v1", "MinAtar/Asterix-v1"
TRAIN_ARGS = ("--num-envs 4 --num-steps 16 --num-minibatches 2 --update-epochs 1 --score-window-episodes 4 "
              "--save-every-updates 1 --wandb-mode disabled")
EVAL_ARGS = "--num-envs 2 --allow-large-epsilon --epsilon 0.5"
BASE = "c1_base_s1"
STEP_S = 1800  # the longest wait for one step of the scenario (a shared machine: 15 min to the first update seen)
# K = 2, one seed, no baselines, no whole games: base, selection, c1_eval, c2 Memento-PNN, c2_eval
STAGES = 5


def flags(out: Path) -> list[str]:
    # the base run is long (128 updates) so that each signal of the scenario lands in its middle
    return ["--contexts", "2", "--base-seeds", "1", "--seeds", "1", "--base-timesteps", "8192",
            "--context-timesteps", "256", "--eval-episodes", "4", "--select-episodes", "2", "--whole-games", "0",
            "--launcher", "submitit-local", "--no-report", "--out", str(out), f"--train-args={TRAIN_ARGS}",
            f"--eval-args={EVAL_ARGS}"]


def pipeline_argv(out: Path) -> list[str]:
    return [sys.executable, str(ROOT / "pipeline.py"), "--env-id", GAME, *flags(out)]


def sweep_argv(out: Path) -> list[str]:
    return [sys.executable, str(ROOT / "pipeline.py"), "--env-ids", GAME, OTHER, *flags(out)]


def read_record(out: Path) -> dict:
    return json.loads((out / "pipeline.json").read_text())


def updates_logged(out: Path) -> int:
    metrics = out / "runs" / BASE / "metrics.jsonl"
    if not metrics.is_file():
        return 0
    return sum('"losses/policy_loss"' in line for line in metrics.read_text().splitlines())


def wait_for(what: str, condition, procs=()):
    deadline = time.time() + STEP_S
    while not condition():
        for proc, log in procs:
            assert proc.poll() is None, f"pipeline ended while waiting for {what}:\n" + log.read_text()[-3000:]
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def job_pids(out: Path, stage: str) -> list[tuple[str, int]]:
    """(job id, pid of the job's process group) of every job of a stage, from the lines the jobs write in its log."""
    log = out / "logs" / f"{stage}.log"
    text = log.read_text() if log.is_file() else ""
    return [(m[1], int(m[2])) for m in re.finditer(r"^# \S+ job (\d+) on \S+, pid (\d+) ", text, re.M)]


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def start(argv: list[str], log: Path) -> subprocess.Popen:
    # its own session: a killpg reaches it and everything in its process group, as a terminal's Ctrl-C would
    return subprocess.Popen(argv, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    folder = tmp_path_factory.mktemp("jobs") / "sweep"
    out = folder / sweep.game_folder(GAME)  # the game's pipeline, run alone first, then by the sweep
    argv = pipeline_argv(out)
    logs = [folder.parent / f"run{i}.log" for i in range(1, 6)]
    seen = {}

    # 1. a terminal's Ctrl-C (SIGINT to the pipeline's process group) while the base run trains in its job
    first = start(argv, logs[0])
    wait_for("the base run's first update", lambda: updates_logged(out) >= 1, [(first, logs[0])])
    os.killpg(first.pid, signal.SIGINT)
    seen["rc1"] = first.wait(timeout=STEP_S)
    seen["after1"] = read_record(out)
    seen["jobs1"] = job_pids(out, BASE)
    seen["updates1"] = updates_logged(out)

    # 2. the pipeline itself killed while the resumed run trains: its job goes on (frozen here until 3 waits for it)
    second = start(argv, logs[1])
    wait_for("a second job", lambda: len(job_pids(out, BASE)) == 2, [(second, logs[1])])
    wait_for("the resumed run's updates", lambda: updates_logged(out) > seen["updates1"], [(second, logs[1])])
    second.kill()
    second.wait()
    job2, pid2 = job_pids(out, BASE)[1]
    os.killpg(pid2, signal.SIGSTOP)
    seen["after2"] = read_record(out)

    # 3. the rerun waits for that job; the job then gets the scheduler's SIGTERM (resubmitted, it resumes); the
    #    resubmitted job is killed (SIGKILL to its process group)
    third = start(argv, logs[2])
    wait_for("the rerun to find the running job", lambda: "of the last invocation" in logs[2].read_text(),
             [(third, logs[2])])
    os.killpg(pid2, signal.SIGCONT)
    updates = updates_logged(out)
    wait_for("the found job's updates", lambda: updates_logged(out) > updates, [(third, logs[2])])
    os.kill(pid2, signal.SIGTERM)
    wait_for("the resubmitted job", lambda: len(job_pids(out, BASE)) == 3, [(third, logs[2])])
    updates = updates_logged(out)
    wait_for("the resubmitted job's updates", lambda: updates_logged(out) > updates, [(third, logs[2])])
    job3, pid3 = job_pids(out, BASE)[2]
    os.killpg(pid3, signal.SIGKILL)
    seen["rc3"] = third.wait(timeout=STEP_S)
    seen["after3"] = read_record(out)
    seen["jobs3"] = job_pids(out, BASE)

    # 4. the sweep over this game and another reruns the failed stage and runs both to the end; 5. one more rerun
    other = folder / sweep.game_folder(OTHER)
    fourth = start(sweep_argv(folder), logs[3])
    seen["rc4"] = fourth.wait(timeout=3 * STEP_S)
    seen["after4"], seen["other4"] = read_record(out), read_record(other)
    jobs = lambda: sorted(p.name for d in (out, other) for p in (d / "submitit").iterdir())  # noqa: E731
    submitted = jobs()
    fifth = start(sweep_argv(folder), logs[4])
    seen["rc5"] = fifth.wait(timeout=STEP_S)
    seen["submitted_before5"], seen["submitted_after5"] = submitted, jobs()
    seen["after5"], seen["other5"] = read_record(out), read_record(other)
    seen.update(out=out, other=other, folder=folder, logs=[p.read_text() for p in logs])
    return seen


def test_ctrl_c_stops_the_running_job_cleanly(scenario):
    assert scenario["rc1"] == 130, scenario["logs"][0][-3000:]
    base = scenario["after1"]["stages"][BASE]
    assert base["status"] == "pending" and "interrupted" in base["note"]
    attempt = base["attempts"][0]
    # the trainer's own exit code of a clean stop, and the one stop the pipeline sent: the terminal's SIGINT did not
    # reach the job (nor kill its controller, which would have SIGKILLed it)
    assert attempt["returncode"] == 130 and attempt["signals"] == ["SIGTERM"] and attempt["job_state"] == "FINISHED"
    assert base["job"]["id"] == attempt["job_id"] == scenario["jobs1"][0][0]
    assert not alive(int(base["job"]["id"])) and not alive(scenario["jobs1"][0][1])  # nothing of the job is left
    out = scenario["out"]
    assert (out / "runs" / BASE / "latest.pt").is_file()
    assert all(s["status"] == "pending" and s["starts"] == 0 for n, s in scenario["after1"]["stages"].items()
               if n != BASE)  # nothing started after the Ctrl-C


def test_a_rerun_waits_for_the_job_its_killed_pipeline_left_running(scenario):
    base2 = scenario["after2"]["stages"][BASE]
    assert base2["status"] == "running" and base2["starts"] == 2  # the killed pipeline could not record the end
    job2 = base2["job"]["id"]
    base3 = scenario["after3"]["stages"][BASE]
    # the rerun started no job of its own for it: its second attempt is that job's, finished by the rerun
    assert base3["attempts"][1]["job_id"] == job2 and "of the last invocation" in scenario["logs"][2]
    assert base3["attempts"][1]["signals"] == ["SIGTERM"] and base3["attempts"][1]["returncode"] == 130


def test_a_job_stopped_by_the_scheduler_is_resubmitted_and_resumes(scenario):
    base3 = scenario["after3"]["stages"][BASE]
    assert [a["action"] for a in base3["attempts"]] == ["start", "resume", "resume"]
    assert "stopped by the scheduler (SIGTERM" in scenario["logs"][2] and "resubmitted, it resumes" in scenario["logs"][2]
    assert base3["attempts"][2]["start_step"] > base3["attempts"][1]["start_step"] > 0
    assert len({a["job_id"] for a in base3["attempts"]}) == 3  # three jobs, no stage run twice at once


def test_a_killed_job_is_reported_failed_with_its_logs_and_a_rerun_redoes_it(scenario):
    assert scenario["rc3"] == 1, scenario["logs"][2][-3000:]
    out, base3 = scenario["out"], scenario["after3"]["stages"][BASE]
    job3 = base3["attempts"][2]["job_id"]
    assert base3["status"] == "failed" and base3["attempts"][2]["returncode"] is None
    assert f"job {job3}" in base3["note"] and "without a result" in base3["note"]
    assert f"logs/{BASE}.log" in base3["note"] and base3["job"]["stderr"] in base3["note"]
    assert (out / base3["job"]["stderr"]).is_file() and (out / base3["log"]).is_file()
    assert f"[{BASE}] failed" in scenario["logs"][2].replace("==> ", "")
    assert all(s["starts"] == 0 for n, s in scenario["after3"]["stages"].items() if n != BASE)
    base4 = scenario["after4"]["stages"][BASE]
    assert base4["status"] == "done" and [a["action"] for a in base4["attempts"]][-1] == "resume"
    assert base4["starts"] == 4


def test_the_sweep_runs_both_games_to_the_end_with_every_stage_recorded(scenario):
    assert scenario["rc4"] == 0, scenario["logs"][3][-3000:]
    for record, out in ((scenario["after4"], scenario["out"]), (scenario["other4"], scenario["other"])):
        stages = record["stages"]
        assert len(stages) == STAGES and all(s["status"] == "done" for s in stages.values())
        assert record["args"]["launcher"] == "submitit-local" and record["args"]["env_ids"] == []
        for name, s in stages.items():
            if not (name == BASE and out == scenario["out"]):
                assert s["starts"] == 1, name
            job = s["job"]
            assert job["launcher"] == "submitit-local" and job["state"] == "FINISHED" and job["id"]
            assert job["id"] == s["attempts"][-1]["job_id"] and (out / job["stdout"]).is_file()
            assert s["log"] == f"logs/{name}.log" and f"job {job['id']} on " in (out / s["log"]).read_text()
            for p, digest in s["outputs"].items():  # the same sha256 records as --launcher local
                assert sha256_file(out / p) == digest, p
    sweep_record = json.loads((scenario["folder"] / "sweep.json").read_text())
    assert list(sweep_record["games"]) == [GAME, OTHER]
    assert all(g["status"] == "done" and g["returncode"] == 0 for g in sweep_record["games"].values())
    assert scenario["other4"]["args"]["env_id"] == OTHER
    assert f"[{sweep.game_folder(OTHER)}] ==> [{BASE}]" in scenario["logs"][3]  # each game's lines, labelled


def test_a_rerun_after_the_end_submits_nothing(scenario):
    assert scenario["rc5"] == 0, scenario["logs"][4][-3000:]
    assert scenario["logs"][4].count("skip: done, files match pipeline.json") == 2 * STAGES
    assert "submitted" not in scenario["logs"][4]
    assert scenario["submitted_after5"] == scenario["submitted_before5"]
    for later, earlier in (("after5", "after4"), ("other5", "other4")):
        assert {n: s["starts"] for n, s in scenario[later]["stages"].items()} == \
               {n: s["starts"] for n, s in scenario[earlier]["stages"].items()}


def test_report_over_the_sweep_folder_writes_one_combined_table(scenario):
    folder = scenario["folder"]
    result = subprocess.run([sys.executable, str(ROOT / "report.py"), str(folder), "--final-steps", "64"],
                            capture_output=True, text=True, timeout=STEP_S)
    assert result.returncode == 0, result.stderr[-2000:]
    table = json.loads((folder / "table_4_4.json").read_text())  # into the sweep folder: one table, both games
    assert sorted(s["label"] for s in table["sources"]) == sorted(map(sweep.game_folder, (GAME, OTHER)))
    assert len(table["rows"]) == 2 and {r["context"] for r in table["rows"]} == {2}
    md = (folder / "table_4_4.md").read_text()
    assert "Breakout (MinAtar)" in md and "Asterix (MinAtar)" in md


# ----- in process: nothing runs ---------------------------------------------------------------------------------
def main_output(argv: list[str]) -> tuple[int | str, str, str]:
    """pipeline.main in this process: (exit code or error message, stdout, stderr)."""
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = pipeline.main(argv)
        except SystemExit as e:
            code = e.code
    return code, stdout.getvalue(), stderr.getvalue()


def dry_run_argv(out: Path, *extra: str) -> list[str]:
    return ["--env-id", GAME, "--contexts", "2", "--base-seeds", "1", "2", "--baselines", "--whole-games", "3",
            "--out", str(out), "--dry-run", *extra]


def test_slurm_dry_run_shows_each_jobs_resources_and_command(tmp_path):
    out = tmp_path / "slurm"
    train = ["--slurm-train.partition", "gpu", "--slurm-train.account", "lab", "--slurm-train.gpus", "2",
             "--slurm-train.cpus", "8", "--slurm-train.mem", "40G", "--slurm-train.time-min", "600"]
    code, stdout, stderr = main_output(dry_run_argv(out, "--launcher", "slurm", *train, "--slurm-eval.partition",
                                                    "cpu", "--slurm-eval.cpus", "4",
                                                    "--train-args=--num-envs 8 --num-minibatches 4"))
    assert code == 0, stderr
    assert not out.exists()  # nothing written, nothing submitted (there is no sbatch here)
    code, local, stderr = main_output(dry_run_argv(out, "--train-args=--num-envs 8 --num-minibatches 4"))
    assert code == 0, stderr
    commands = [line for line in stdout.splitlines() if line.startswith("==> [")]
    assert commands == [line for line in local.splitlines() if line.startswith("==> [")]  # the same stages
    names = [line[5:line.index("]")] for line in commands]
    plans = {m[1]: (m[2], m[3]) for m in re.finditer(r"^    \[(\S+)\] slurm (\w+) job: .*; sbatch (.*)$", stdout,
                                                       re.M)}
    assert set(plans) == set(names) and len(names) == 2 + 2 + 1 + 7 + 1 + 1 + 14
    for name, (kind, sbatch_flags) in plans.items():
        sbatch_flags = sbatch_flags.split()
        assert f"--job-name={sweep.game_folder(GAME)}:{name}" in sbatch_flags and "--signal=TERM@300" in sbatch_flags
        assert "--nodes=1" in sbatch_flags and "--ntasks-per-node=1" in sbatch_flags
        if kind == "train":
            assert name.startswith(("c1_base", "c2_")) and "_eval" not in name
            assert {"--partition=gpu", "--account=lab", "--gpus-per-node=2", "--cpus-per-task=8", "--mem=40G",
                    "--time=600"} <= set(sbatch_flags), sbatch_flags
        else:
            assert {"--partition=cpu", "--cpus-per-task=4", "--mem=32G", "--time=720"} <= set(sbatch_flags)
            assert not any(f.startswith(("--gpus", "--account")) for f in sbatch_flags), sbatch_flags
    torchrun = {m[1]: m[2] for m in re.finditer(r"^    \[(\S+)\] job command: cd \S+ && (.*)$", stdout, re.M)}
    assert set(torchrun) == {n for n, (kind, _) in plans.items() if kind == "train"}
    for name, cmd in torchrun.items():  # the trainer's flags, --train-args last, under torchrun on the 2 GPUs
        assert (f"-m torch.distributed.run --standalone --nproc-per-node 2 --shutdown-timeout 240 "
                f"{ROOT / 'ppo_pnn_memento.py'} --env-id {GAME}") in cmd
        assert cmd.endswith("--num-envs 8 --num-minibatches 4")


def test_launcher_input_errors_are_one_line(tmp_path):
    cases = ((["--launcher", "slurm"], "--launcher slurm: sbatch"),  # no SLURM on this machine
             (["--launcher", "slurm", "--dry-run", "--slurm-train.gpus", "3"], "--num-envs 50 must divide by 3"),
             (["--slurm-eval.gpus", "2"], "--slurm-eval.gpus 2: expected at most 1"),
             (["--slurm-train.mem", "64 GB"], "--slurm-train.mem '64 GB'"),
             (["--slurm-train.time-min", "0"], "--slurm-train.time-min 0"),
             (["--slurm-train.partition", "a b"], "--slurm-train.partition 'a b'"),
             (["--env-ids", GAME, GAME], "--env-ids MinAtar/Breakout-v1 MinAtar/Breakout-v1: expected distinct"),
             (["--env-ids", GAME, "MinAtar/Brekout-v1"], "--env-id MinAtar/Brekout-v1"),
             (["--env-id", GAME, "--env-ids", GAME, OTHER], "--env-id MinAtar/Breakout-v1 with --env-ids: expected"),
             (["--env-ids", OTHER, f"--env-id={GAME}"], "with --env-ids: expected one of them"),
             (["--games-at-once", "-1"], "--games-at-once -1: expected >= 0"),
             (["--train-args", "--num-envs 8"], "--train-args '--num-envs 8': a value that starts with -- needs the "
                                                "= form: --train-args='--num-envs 8'"),
             (["--replicates", "--context-budget-multiple", "-1"], "--context-budget-multiple -1.0: expected >= 0"))
    for extra, message in cases:
        game = [] if any(a.startswith("--env-id") for a in extra) else ["--env-id", GAME]  # a sweep names its games
        code, _, stderr = main_output([*game, "--out", str(tmp_path / "x"), *extra])
        assert isinstance(code, str) and code.startswith("error: ") and "\n" not in code, (extra, code, stderr)
        assert message in code, (extra, code)
        assert not (tmp_path / "x").exists()
    code, _, stderr = main_output(["--env-id", GAME, "--launcher", "slurmm"])  # tyro names the flag and the choices
    assert code == 2 and "--launcher" in stderr and "slurmm" in stderr and "submitit-local" in stderr, stderr


def test_sweep_flags_reproduce_every_setting():
    args = pipeline.Args(env_id="MinAtar/Asterix-v1", contexts=3, base_seeds=(2, 3), baselines=True, report=False,
                         train_args="--num-envs 8 --wandb-mode disabled", launcher="slurm", parallel=16,
                         whole_games=0, env_ids=(GAME, OTHER), games_at_once=2)
    args.slurm_train.partition, args.slurm_train.gpus, args.slurm_eval.mem = "gpu", 2, None
    argv = sweep.game_argv(args, GAME, Path("sweep/x"))
    assert argv[:2] == [sys.executable, str(ROOT / "pipeline.py")]
    parsed = tyro.cli(pipeline.Args, args=argv[2:])
    assert parsed == pipeline.dataclasses.replace(args, env_id=GAME, out="sweep/x", env_ids=(), games_at_once=0)


def test_a_stop_while_a_pipeline_starts_reaches_that_pipeline(tmp_path, monkeypatch):
    """A Ctrl-C that arrives after a game's pipeline process exists but before the sweep records it as running is
    forwarded to it as soon as it is recorded (before, it reached nobody, and the sweep waited for the game's end)."""
    child = ("import signal, sys, time\n"
             "signal.signal(signal.SIGINT, lambda *a: sys.exit(130))\n"
             "print('ready', flush=True)\n"
             "time.sleep(120)\n")
    real_popen = subprocess.Popen

    def popen_then_stop(*a, **kw):
        proc = real_popen(*a, **kw)
        assert proc.stdout.readline().strip() == "ready"  # its handler is in place
        os.kill(os.getpid(), signal.SIGINT)  # the sweep's handler runs here, before start() returns
        return proc

    monkeypatch.setattr(subprocess, "Popen", popen_then_stop)
    folders = {"g": tmp_path / "g"}
    t0 = time.time()
    code = sweep.run_pipelines(pipeline.Args(report=False), tmp_path, folders, {"g": [sys.executable, "-c", child]},
                               "sweep.json", sweep.plan.REPORT)
    assert code == 130 and time.time() - t0 < 60
    assert json.loads((tmp_path / "sweep.json").read_text())["games"]["g"]["status"] == "interrupted"
