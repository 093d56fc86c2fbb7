"""protocol/stage_jobs.py — one pipeline stage as a submitit job (pipeline.py --launcher submitit-local | slurm): its
resources, its submission, its state, stopping it, and what it ended with.

The job runs `run_stage`: the stage's command in the pipeline folder with its output appended to logs/<stage>.log; it
returns the command's exit code and the signals the job got. submitit keeps its own files (the pickled call, the
job's stdout and stderr, the result) in <pipeline>/submitit/.

Signals. SLURM signals every process of a job step, the stage's too: on `scancel` and, five minutes before the time
limit, with --signal=TERM@300 (submitit's default USR2 would kill the stages, which do not handle it). So on SLURM the
job only records the signals, and the stage stops by itself (the trainer writes latest.pt). submitit's local
executor signals the job's own process alone, so there the job forwards one SIGINT to the stage per signal it gets,
as pipeline.py --launcher local does. A local job leaves the pipeline's process group at once (setsid), so that a
terminal's Ctrl-C reaches only the pipeline, which then stops each job once.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

LAUNCHERS = ("local", "submitit-local", "slurm")
SIGNAL_BEFORE_LIMIT_S = 300  # SLURM's notice before the time limit: one update to finish and latest.pt to write
TORCHRUN_SHUTDOWN_S = 240  # torchrun waits this long for its ranks after a signal (README: cluster/train.sbatch)
LOCAL_TIMEOUT_MIN = 60 * 24 * 365  # submitit's local executor kills a job after its timeout (default 2 minutes)
# SLURM states in which the job is gone because of the machine or the clock, not because of its command
SCHEDULER_STATES = ("TIMEOUT", "PREEMPTED", "NODE_FAIL", "DEADLINE")


@dataclass
class Resources:
    """SLURM resources of one job (--launcher slurm; submitit-local runs on this machine and uses none of them)."""
    partition: str | None = None
    """SLURM partition (sbatch --partition; None: the cluster's default)"""
    account: str | None = None
    """SLURM account (sbatch --account; None: the user's default)"""
    time_min: int = 1440
    """wall-clock limit of each job in minutes (sbatch --time); a training job stopped by it is resubmitted and
    resumes from its latest.pt, any other job starts again"""
    cpus: int = 16
    """CPUs of each job (sbatch --cpus-per-task): the emulators run on them"""
    gpus: int = 1
    """GPUs of each job (sbatch --gpus-per-node): for training, more than 1 runs the trainer under torchrun, one rank
    per GPU (--num-envs must divide by it); the other stages use at most 1"""
    mem: str | None = "64G"
    """memory of each job (sbatch --mem, SLURM's syntax: 64G, 500M; None: the partition's default)"""


def train_resources() -> Resources:
    return Resources()


def eval_resources() -> Resources:
    # the evaluations are emulator-bound CPU work (benchmarks/README.md: the evaluator at 0.43x the raw env rate)
    return Resources(time_min=720, gpus=0, mem="32G")


def check_resources(flag: str, res: Resources, max_gpus: int | None = None) -> str | None:
    """None if the resources are usable, else a one-line description of the first field that is not."""
    for name, least in (("time_min", 1), ("cpus", 1), ("gpus", 0)):  # the flag that is wrong, alone
        if getattr(res, name) < least:
            return f"{flag}.{name.replace('_', '-')} {getattr(res, name)}: expected >= {least}"
    if max_gpus is not None and res.gpus > max_gpus:
        return f"{flag}.gpus {res.gpus}: expected at most {max_gpus} (these stages run in one process)"
    if res.mem is not None and not re.fullmatch(r"[1-9][0-9]*[KMGT]?", res.mem):
        return f"{flag}.mem {res.mem!r}: expected SLURM's syntax, a whole number with K, M, G or T (e.g. 64G)"
    for name in ("partition", "account"):
        value = getattr(res, name)
        if value is not None and (not value or any(c.isspace() for c in value)):
            return f"{flag}.{name} {value!r}: expected a SLURM {name} name (no spaces)"
    return None


def slurm_parameters(res: Resources, job_name: str) -> dict:
    """submitit's SlurmExecutor parameters of one job (one node, one task: the stage, or torchrun over the GPUs)."""
    params = {"job_name": job_name, "partition": res.partition, "account": res.account, "time": res.time_min,
              "nodes": 1, "ntasks_per_node": 1, "cpus_per_task": res.cpus, "gpus_per_node": res.gpus or None,
              "mem": res.mem, "additional_parameters": {"signal": f"TERM@{SIGNAL_BEFORE_LIMIT_S}"}}
    return {k: v for k, v in params.items() if v is not None}


def sbatch_flags(res: Resources, job_name: str, folder: Path) -> list[str]:
    """The #SBATCH flags the job would get, as submitit writes them (for --dry-run; nothing is written)."""
    from submitit.slurm.slurm import _make_sbatch_string  # submitit is pinned (requirements.txt): its own text

    text = _make_sbatch_string(command="true", folder=folder, **slurm_parameters(res, job_name))
    return [line.removeprefix("#SBATCH ") for line in text.splitlines() if line.startswith("#SBATCH ")]


def torchrun_command(python: str, gpus: int) -> list[str]:
    """The launcher prefix of a training job on several GPUs: one trainer rank per GPU on the job's one node."""
    return [python, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(gpus),
            "--shutdown-timeout", str(TORCHRUN_SHUTDOWN_S)]


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ----- inside the job ---------------------------------------------------------------------------------------------
def run_stage(argv: list[str], cwd: str, log: str, forward_signals: bool) -> dict:
    """The job: the stage's command in the pipeline folder, its output appended to its log; returns its exit code and
    the signals the job got (SLURM's time-limit notice shows here as SIGTERM)."""
    if forward_signals:
        os.setsid()  # out of the pipeline's process group: a terminal's Ctrl-C reaches the pipeline alone
    received: list[str] = []
    stage: subprocess.Popen | None = None

    def on_signal(signum, frame):
        received.append(signal.Signals(signum).name)
        if forward_signals and stage is not None:  # each signal: one SIGINT (a second one aborts, as a Ctrl-C would)
            with contextlib.suppress(ProcessLookupError):
                os.kill(stage.pid, signal.SIGINT)

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2):
        signal.signal(s, on_signal)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked by the pipeline while it submitted
    job_id = os.environ.get("SLURM_JOB_ID") or os.environ.get("SUBMITIT_LOCAL_JOB_ID") or "?"
    with open(log, "a", buffering=1) as f:
        f.write(f"# {now()} job {job_id} on {socket.gethostname()}, pid {os.getpid()} (the job's process group): "
                f"cd {shlex.quote(cwd)} && {shlex.join(argv)}\n")
        stage = subprocess.Popen(argv, cwd=cwd, stdout=f, stderr=subprocess.STDOUT,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})
        returncode = stage.wait()
    return {"returncode": returncode, "signals": received, "host": socket.gethostname()}


# ----- in the pipeline --------------------------------------------------------------------------------------------
@dataclass
class Outcome:
    returncode: int | None  # the stage command's exit code; None: the job ended without a result
    signals: list[str]  # the signals the job got while the stage ran
    state: str  # the scheduler's last word on the job
    problem: str | None = None  # why there is no exit code

    def scheduler_stopped(self) -> bool:
        """The job was signalled or ended by the machine or the clock (the pipeline knows whether it stopped it)."""
        return bool(self.signals) or self.state.split(" ")[0] in SCHEDULER_STATES


def _local_controller_alive(pid: int) -> bool:
    # the job id of a local job is its controller's pid; the cmdline guards against a reused pid
    try:
        return b"submitit.local._local" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


class StageJob:
    """A submitted (or, after a restart of the pipeline, found again) job of one stage."""

    def __init__(self, launcher: str, job):
        self.launcher, self.job = launcher, job
        self.stopped = 0  # stop requests sent

    @property
    def job_id(self) -> str:
        return str(self.job.job_id)

    @property
    def stdout(self) -> Path:
        return self.job.paths.stdout

    @property
    def stderr(self) -> Path:
        return self.job.paths.stderr

    def running(self) -> bool:
        if self.launcher == "slurm":
            return not self.job.done()
        if self.job._process is not None:  # submitted by this process: its own child
            return self.job._process.poll() is None
        return _local_controller_alive(int(self.job_id))

    def state(self) -> str:
        if self.launcher == "slurm":
            return self.job.state
        if self.running():
            return "RUNNING"
        return "FINISHED" if self.job.paths.result_pickle.exists() else "ENDED"

    def stop(self) -> None:
        """First call: stop the stage cleanly (the trainer writes latest.pt); later calls: abort it."""
        self.stopped += 1
        if self.launcher == "slurm":
            if self.stopped == 1 and self.job.state == "RUNNING":  # scancel alone would SIGKILL it KillWait later
                subprocess.call(["scancel", "--signal=TERM", self.job_id])
            else:
                self.job.cancel(check=False)
            return
        # submitit's LocalJob.cancel sends SIGINT, which the controller has blocked; SIGTERM it forwards to the job
        with contextlib.suppress(ProcessLookupError):
            if self.running():
                os.kill(int(self.job_id), signal.SIGTERM)

    def outcome(self) -> Outcome:
        from submitit.core.utils import FailedJobError, UncompletedJobError

        state = self.state()
        if self.launcher != "slurm" and not self.job.paths.result_pickle.exists():
            # submitit would wait 15 s for a result file that a local job, once ended, never writes
            return Outcome(None, [], state, "ended without a result (killed?)")
        try:
            result = self.job.result()
        except UncompletedJobError:
            return Outcome(None, [], state, "ended without a result (killed, or out of time or memory?)")
        except FailedJobError as e:
            last = [line for line in str(e).splitlines() if line.strip()][-1:] or ["?"]
            return Outcome(None, [], state, f"failed inside submitit: {last[0].strip()}")
        return Outcome(int(result["returncode"]), list(result.get("signals", [])), state)


def submit(launcher: str, folder: Path, res: Resources, job_name: str, argv: list[str], cwd: Path,
           log: Path) -> StageJob:
    """Submit one stage's command as a job; its files go to `folder`."""
    import cloudpickle
    import submitit

    # the job unpickles run_stage by value: it needs neither this repository on its sys.path nor this module
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    if launcher == "submitit-local":
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=LOCAL_TIMEOUT_MIN)
        # the job's controller starts with SIGINT blocked, so a terminal's Ctrl-C does not kill it (and its job)
        # behind the pipeline's back; a Ctrl-C in this window stays pending for the pipeline's own handler
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            job = executor.submit(run_stage, argv, str(cwd), str(log), True)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        return StageJob(launcher, job)
    if launcher != "slurm":
        raise ValueError(f"launcher {launcher!r}: expected submitit-local or slurm")
    executor = submitit.SlurmExecutor(folder=folder)
    executor.update_parameters(**slurm_parameters(res, job_name))
    return StageJob(launcher, executor.submit(run_stage, argv, str(cwd), str(log), False))


def find_job(launcher: str, folder: Path, job_id: str) -> StageJob:
    """The job of an earlier invocation of the pipeline, by its id (its state comes from sacct or its process)."""
    from submitit import SlurmJob
    from submitit.local.local import LocalJob

    if launcher == "slurm":
        return StageJob(launcher, SlurmJob(folder=folder, job_id=job_id))
    return StageJob(launcher, LocalJob(folder=folder, job_id=job_id))


def wait_a_little(seconds: float, stop_early) -> None:
    """Sleep up to `seconds`, waking early once stop_early() is true (a Ctrl-C came)."""
    end = time.time() + seconds
    while time.time() < end and not stop_early():
        time.sleep(min(0.2, max(0.0, end - time.time())))
