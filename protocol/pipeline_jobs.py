"""protocol/pipeline_jobs.py — a pipeline's stages as submitit jobs (pipeline.py --launcher submitit-local / slurm,
stage_jobs.py): their resources, submission, the logs echoed here, a time-limit resubmission, and the loop that waits
for them. p: the pipeline (pipeline.Pipeline), which decides what each stage runs and keeps the record.
"""

from __future__ import annotations

import dataclasses
import shlex
import signal
import sys
import time
from pathlib import Path

from protocol import pipeline_summary
from protocol import stage_jobs
from protocol.pipeline_plan import Stage, now, read_train_state, training_finished


class JobRunner:
    def __init__(self, p):
        self.p = p


    # ---- the stages as submitit jobs (--launcher submitit-local / slurm)
    def resources_of(self, stage: Stage) -> stage_jobs.Resources:
        return self.p.args.slurm_train if stage.kind == "train" else self.p.args.slurm_eval

    def job_command(self, stage: Stage, cmd: list[str]) -> list[str]:
        """What the job runs: the stage's command, under torchrun for a training job on several GPUs."""
        gpus = self.p.args.slurm_train.gpus
        if self.p.args.launcher == "slurm" and stage.kind == "train" and gpus > 1:
            return [*stage_jobs.torchrun_command(cmd[0], gpus), *cmd[1:]]
        return cmd

    def job_name(self, stage: Stage) -> str:
        return f"{self.p.args.env_id.replace('/', '_')}:{stage.name}"

    def describe_resources(self, stage: Stage) -> str:
        res = self.resources_of(stage)
        return (f"partition {res.partition or '(default)'}, account {res.account or '(default)'}, "
                f"{res.time_min} min, {res.cpus} CPUs, {res.gpus} GPUs, mem {res.mem or '(default)'}")

    def print_job_plan(self, stage: Stage, cmd: list[str]) -> None:
        """--dry-run with --launcher slurm: the job's resources as sbatch flags, and its command if it differs."""
        flags = stage_jobs.sbatch_flags(self.resources_of(stage), self.job_name(stage), self.p.out / "submitit")
        print(f"    [{stage.name}] slurm {stage.kind} job: {self.describe_resources(stage)}; sbatch {' '.join(flags)}",
              flush=True)
        job = self.job_command(stage, cmd)
        if job != cmd:
            print(f"    [{stage.name}] job command: cd {shlex.quote(str(self.p.out))} && {shlex.join(job)}", flush=True)

    def submit_job(self, stage: Stage, actions: dict[str, str]) -> dict | None:
        prepared = self.p.prepare(stage, actions)
        if prepared is None:
            return None
        action, cmd = prepared
        r = self.p.rec(stage.name)
        if stage.kind == "train":  # where this attempt starts: a stop by the scheduler resubmits it if it got further
            latest = self.p.out / "runs" / stage.name / "latest.pt"
            r["attempts"][-1]["start_step"] = read_train_state(latest)["global_step"] if action == "resume" else 0
        job_cmd = self.job_command(stage, cmd)
        log = self.p.out / r["log"]
        with open(log, "a") as f:
            f.write(f"# {now()} {action} as a {self.p.args.launcher} job: cd {shlex.quote(str(self.p.out))} && "
                    f"{shlex.join(job_cmd)}\n")
        offset = log.stat().st_size  # the driver echoes the log from here: the job's own lines
        try:
            job = stage_jobs.submit(self.p.args.launcher, self.p.out.resolve() / "submitit", self.resources_of(stage),
                                    self.job_name(stage), job_cmd, self.p.out.resolve(), log.resolve())
        except Exception as e:  # sbatch refused it (a partition or account that does not exist, a full queue)
            actions[stage.name] = "failed"
            self.p.finish_record(stage, "failed", f"the job was not submitted: {' '.join(str(e).split())[:500]}")
            return None
        rel = lambda p: str(Path(p).resolve().relative_to(self.p.out.resolve()))  # noqa: E731
        r["job"] = {"launcher": self.p.args.launcher, "id": job.job_id, "state": job.state(),
                    "name": self.job_name(stage), "command": shlex.join(job_cmd), "stdout": rel(job.stdout),
                    "stderr": rel(job.stderr), "submitted_at": now(),
                    "resources": dataclasses.asdict(self.resources_of(stage)) if self.p.args.launcher == "slurm"
                    else None}
        r["attempts"][-1]["job_id"] = job.job_id
        self.p.save()
        where = f" ({self.describe_resources(stage)})" if self.p.args.launcher == "slurm" else ""
        print(f"==> [{stage.name}] job {job.job_id} submitted{where}", flush=True)
        return {"job": job, "t0": time.time(), "log": log, "offset": offset}

    def echo_log(self, name: str, run: dict, final: bool = False) -> None:
        """Print what a job added to its stage's log since the last look, line by line as --launcher local does."""
        try:
            with open(run["log"], "rb") as f:
                f.seek(run["offset"])
                data = f.read()
        except OSError:
            return
        end = len(data) if final else data.rfind(b"\n") + 1
        for line in data[:end].decode(errors="replace").splitlines():
            print(f"[{name}] {line}", flush=True)
        run["offset"] += end

    def finish_job(self, stage: Stage, run: dict, interrupted: bool, actions: dict[str, str]) -> None:
        job, r = run["job"], self.p.rec(stage.name)
        o = job.outcome()
        wall_s = time.time() - run["t0"]
        r["job"]["state"] = o.state
        r["attempts"][-1].update({"job_state": o.state, "signals": o.signals})
        logs = f"see {r['log']} and {r['job']['stderr']}"
        if not interrupted and o.scheduler_stopped() and stage.kind == "train" and not training_finished(
                self.p.out / "runs" / stage.name):
            latest = self.p.out / "runs" / stage.name / "latest.pt"
            step = read_train_state(latest)["global_step"] if latest.is_file() else 0
            if step > r["attempts"][-1].get("start_step", 0):  # it got further: resubmit it, it resumes there
                r["wall_s"] = round(r["wall_s"] + wall_s, 3)
                r["attempts"][-1].update({"returncode": o.returncode, "wall_s": round(wall_s, 3)})
                actions.pop(stage.name, None)
                why = ", ".join(o.signals) or o.state
                return self.p.finish_record(stage, "pending", f"job {job.job_id} was stopped by the scheduler ({why}: "
                                                            f"its time limit or a preemption) at step {step}; "
                                                            f"resubmitted, it resumes there")
        if o.returncode is None:
            failure = f"job {job.job_id} {o.problem}, state {o.state}; {logs}"
        elif not interrupted and o.scheduler_stopped():
            flag = "--slurm-train" if stage.kind == "train" else "--slurm-eval"
            failure = (f"job {job.job_id} was stopped by the scheduler ({', '.join(o.signals) or o.state}) with exit "
                       f"code {o.returncode} (raise {flag}.time-min if it was the time limit); {logs}")
        else:
            failure = f"exit code {o.returncode} in job {job.job_id}; {logs}"
        self.p.finish(stage, o.returncode, wall_s, interrupted, failure=failure)

    def run_jobs(self) -> int:
        """run() with every stage a submitit job: the same order, records and checks. A job that the last invocation
        left running (its pipeline was killed) is waited for, not started again; Ctrl-C stops every job once (the
        trainer writes latest.pt), a second Ctrl-C aborts them."""
        launcher = self.p.args.launcher
        self.p.out.mkdir(parents=True, exist_ok=True)
        for folder in ("logs", "buffers", "submitit"):
            (self.p.out / folder).mkdir(exist_ok=True)
        print(f"pipeline {self.p.out}: {len(self.p.stages)} stages, {self.p.args.parallel} {launcher} job(s) at a time"
              + ("" if self.p.wandb_flags else " (the trainer has no --wandb-group: runs are not grouped in wandb)"),
              flush=True)
        running: dict[str, dict] = {}
        actions: dict[str, str] = {}
        for s in self.p.stages:
            r = self.p.rec(s.name)
            job = r.get("job") or {}
            if r["status"] == "running" and job.get("launcher") == launcher:
                found = stage_jobs.find_job(launcher, self.p.out.resolve() / "submitit", job["id"])
                log = self.p.out / r["log"]
                running[s.name] = {"job": found, "t0": time.time(), "log": log,
                                   "offset": log.stat().st_size if log.is_file() else 0}
                actions[s.name] = "resume" if r["attempts"] and r["attempts"][-1]["action"] == "resume" else "start"
                print(f"==> [{s.name}] job {job['id']} of the last invocation ({found.state()}): waiting for it",
                      flush=True)
            elif r["status"] in ("running", "failed", "left_out"):
                r["status"] = "pending"
        self.p.save()
        actions.update(self.p.check_done_stages())
        interrupts: list[int] = []
        stops_sent = 0

        def on_signal(signum, frame):
            interrupts.append(signum)
            print(f"\nstop requested: stopping {len(running)} job(s), waiting for them"
                  + (" (Ctrl-C again aborts them)" if len(interrupts) == 1 else ""), file=sys.stderr, flush=True)

        poll_s = 0.2 if launcher == "submitit-local" else 5.0  # sacct answers from a cache anyway
        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while True:
                while stops_sent < len(interrupts):  # one stop per Ctrl-C and job, as --launcher local forwards
                    for run in running.values():
                        run["job"].stop()
                    stops_sent += 1
                while not interrupts and (stage := self.p.ready_stage(running, actions)) is not None:
                    started = self.submit_job(stage, actions)
                    if started is not None:
                        running[stage.name] = started
                        break  # re-check the signal and the slots before the next submission
                if not running:
                    break
                for name, run in list(running.items()):
                    self.echo_log(name, run)
                    r = self.p.rec(name)
                    if not run["job"].running():
                        self.echo_log(name, run, final=True)
                        del running[name]
                        self.finish_job(self.p.by_name[name], run, bool(interrupts), actions)
                    elif r["job"]["state"] != (state := run["job"].state()):
                        r["job"]["state"] = state
                        self.p.save()
                stage_jobs.wait_a_little(poll_s, lambda: stops_sent < len(interrupts))
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if running:  # only after an error in this process: the jobs go on, and a rerun waits for them
                still = ", ".join(f"{n} (job {run['job'].job_id})" for n, run in running.items())
                print(f"warning: jobs still running: {still}; rerun the same command to wait for them",
                      file=sys.stderr, flush=True)
        return pipeline_summary.summary(self.p, actions, bool(interrupts))
