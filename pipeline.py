"""pipeline.py — the whole Memento-PNN protocol of Sec. 3.3.1 for one game, as one command.

    python pipeline.py --env-id AsterixNoFrameskip-v4 --contexts 3 --base-seeds 1 2 3 --seeds 1 2 3 --baselines \
        --out runs/asterix_pipeline

It runs the stage scripts as subprocesses (with this interpreter), each with cwd = the pipeline folder, so that
every path in their command lines, checkpoints and buffers is relative to that folder:
    context 1   c1_base_s<seed>           ppo_pnn_memento.py --stop-on-plateau      (one per --base-seeds)
                c1_eval                   evaluate_memento_buffer.py on the best base seed's best.pt
                                          -> buffers/c1_buffer.npz
    context k   ck_memento_pnn_s<seed>    --init-checkpoint C --memento-buffer buffers/c<k-1>_buffer.npz
      (k >= 2)  ck_memento_s<seed>        ... --no-add-column                                (--baselines)
                ck_base_final_s<seed>     --init-checkpoint C (no buffer)                    (--baselines)
                ck_eval                   the best ck_memento_pnn seed's best.pt, episodes started from
                                          buffers/c<k-1>_buffer.npz (Sec. 4.2.2) -> buffers/ck_buffer.npz
where C is the best.pt of the best seed of context k-1's chain (base for k = 2, Memento-PNN after that).
"Best seed" = the highest train_state["best_score"] (best smoothed game score) in its best.pt, ties to the
earlier seed in the list (Sec. 4.2.1: the checkpoint is taken from the best of 3-5 base agents).

Trainer runs land in <out>/runs/<stage name>/ (the trainer writes runs/<run_name> relative to its cwd), buffers
in <out>/buffers/, each stage's output in <out>/logs/<stage name>.log, and <out>/pipeline.json records every
stage: its command line, status (pending/running/done/failed), starts, wall seconds, the sha256 of its inputs
and outputs. Rerunning the same command continues: done stages whose files still match are skipped, an
interrupted training run is resumed (--resume <run>/latest.pt), an interrupted evaluation restarts. Ctrl-C
forwards one SIGINT to each running stage (they finish cleanly and write what they have) and exits 130.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parent
TRAINER = ROOT / "ppo_pnn_memento.py"
EVALUATOR = ROOT / "evaluate_memento_buffer.py"
REPORT = ROOT / "report.py"
FORMAT_VERSION = 1
# the files of a finished stage whose sha256 pipeline.json records (the next stages read them)
TRAIN_OUTPUTS = ("best.pt", "latest.pt", "metrics.jsonl", "args.json")


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """the game (an ale-py <Game>NoFrameskip-v4 id, or any id memento_env.py supports)"""
    contexts: int = 2
    """intra-game contexts K = PNN columns to train: 1 = base agent + its buffer, 2 = Table 4.4, 3 = Table 4.5"""
    base_seeds: tuple[int, ...] = (1,)
    """seeds of the base agents (Sec. 4.2.1 trains 3-5); the checkpoint comes from the best of them"""
    seeds: tuple[int, ...] = (1,)
    """seeds of the compared agents of each context k >= 2 (Memento-PNN, and with --baselines the others)"""
    base_timesteps: int = 200_000_000
    """agent-step budget of each base run; it stops earlier at its plateau (--stop-on-plateau)"""
    context_timesteps: int = 100_000_000
    """agent steps of each run of context k >= 2 (Sec. 4.2.1: 100M after the checkpoint)"""
    eval_episodes: int = 1000
    """episodes of each stage-2 evaluation = states in its Memento buffer (Sec. 3.3.1: at least 1000)"""
    baselines: bool = False
    """also train the continued base ("base final") and the single-column Memento agent of Table 4.4 in every
    context k >= 2, from the same checkpoint as the Memento-PNN column"""
    train_args: str = ""
    """flags appended to every training command (shell syntax), e.g. '--num-envs 8 --wandb-mode disabled'"""
    eval_args: str = ""
    """flags appended to every evaluation command (shell syntax), e.g. '--num-envs 16'"""
    out: str | None = None
    """the pipeline folder (default: runs/<env>__pipeline__<unix time>); rerun with the same --out to continue"""
    parallel: int = 1
    """run up to this many independent stages at once (the base seeds; the seeds and agents of a context)"""
    dry_run: bool = False
    """print every stage's command (with its cwd) and run nothing; where a command depends on a best-seed choice
    not made yet, it shows the path of that context's first seed (and says so)"""
    report: bool = True
    """run report.py on the pipeline folder once every stage is done"""


@dataclass(frozen=True)
class Stage:
    name: str
    kind: str  # "train" or "eval"
    context: int
    agent: str  # base / memento_pnn / memento / base_final / eval
    seed: int | None
    deps: tuple[str, ...]


class PipelineError(ValueError):
    pass


# ----- the plan ---------------------------------------------------------------------------------------------------
def train_name(context: int, agent: str, seed: int) -> str:
    return f"c{context}_{agent}_s{seed}"


def buffer_path(context: int) -> str:
    return f"buffers/c{context}_buffer.npz"


def chain_stages(args: Args, context: int) -> tuple[str, ...]:
    """The runs of context k whose best seed carries the chain on: the base seeds, then the Memento-PNN seeds."""
    if context == 1:
        return tuple(train_name(1, "base", s) for s in args.base_seeds)
    return tuple(train_name(context, "memento_pnn", s) for s in args.seeds)


def plan_stages(args: Args) -> list[Stage]:
    stages = [Stage(n, "train", 1, "base", s, ()) for n, s in zip(chain_stages(args, 1), args.base_seeds)]
    stages.append(Stage("c1_eval", "eval", 1, "eval", None, chain_stages(args, 1)))
    agents = ("memento_pnn", "memento", "base_final") if args.baselines else ("memento_pnn",)
    for k in range(2, args.contexts + 1):
        parents = chain_stages(args, k - 1)
        for agent in agents:
            for s in args.seeds:
                # base final needs no buffer: it may start as soon as the checkpoint is chosen
                deps = parents if agent == "base_final" else (*parents, f"c{k - 1}_eval")
                stages.append(Stage(train_name(k, agent, s), "train", k, agent, s, deps))
        stages.append(Stage(f"c{k}_eval", "eval", k, "eval", None, (*chain_stages(args, k), f"c{k - 1}_eval")))
    return stages


def check_args(args: Args) -> None:
    if not args.env_id:
        raise PipelineError("--env-id is empty, expected a game id such as BreakoutNoFrameskip-v4")
    if args.contexts < 1:
        raise PipelineError(f"--contexts {args.contexts}: expected >= 1")
    for flag, seeds in (("--base-seeds", args.base_seeds), ("--seeds", args.seeds)):
        if not seeds:
            raise PipelineError(f"{flag}: expected at least one seed")
        if len(set(seeds)) != len(seeds):
            raise PipelineError(f"{flag} {' '.join(map(str, seeds))}: a seed appears twice")
    for flag, value in (("--base-timesteps", args.base_timesteps), ("--context-timesteps", args.context_timesteps),
                        ("--eval-episodes", args.eval_episodes), ("--parallel", args.parallel)):
        if value < 1:
            raise PipelineError(f"{flag} {value}: expected >= 1")
    for flag in ("train_args", "eval_args"):
        try:
            shlex.split(getattr(args, flag))
        except ValueError as e:
            raise PipelineError(f"--{flag.replace('_', '-')} {getattr(args, flag)!r}: not shell syntax ({e})")


def default_out(env_id: str) -> str:
    return f"runs/{env_id.replace('/', '_')}__pipeline__{int(time.time())}"


def trainer_flags() -> set[str]:
    """The trainer's own flag names (from its Args), so that wandb group/job-type are passed only if it has them."""
    import ppo_pnn_memento

    return {"--" + f.name.replace("_", "-") for f in dataclasses.fields(ppo_pnn_memento.Args)}


# ----- files ------------------------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    from memento_env import sha256_file

    return sha256_file(path)


def write_json_atomic(path: Path, data: dict) -> None:
    from memento_env import atomic_write

    atomic_write(path, lambda f: f.write((json.dumps(data, indent=2) + "\n").encode()))


def read_train_state(path: Path) -> dict:
    from pnn import load_checkpoint

    ckpt = load_checkpoint(path)
    return {"train_state": ckpt.get("train_state", {}), "args": ckpt.get("args", {}),
            "global_step": ckpt.get("global_step")}


def training_finished(run_dir: Path) -> bool:
    """A run is finished when latest.pt is at its last update, or at its plateau with --stop-on-plateau (the
    trainer then exits 130 too, so the exit code alone does not tell a plateau stop from an interrupt)."""
    latest = run_dir / "latest.pt"
    if not latest.is_file():
        return False
    info = read_train_state(latest)
    state, a = info["train_state"], info["args"]
    num_updates = a["total_timesteps"] // (a["num_envs"] * a["num_steps"])
    return state.get("update", 0) >= num_updates or (state.get("plateau_step") is not None
                                                    and bool(a.get("stop_on_plateau")))


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ----- the pipeline -------------------------------------------------------------------------------------------
class Pipeline:
    def __init__(self, args: Args, out: Path, record: dict | None, dry_run: bool):
        self.args, self.out, self.dry_run = args, out, dry_run
        self.stages = plan_stages(args)
        self.by_name = {s.name: s for s in self.stages}
        self.python = sys.executable
        flags = trainer_flags()
        self.wandb_flags = {"--wandb-group", "--wandb-job-type"} <= flags
        self.record = record or {"format_version": FORMAT_VERSION, "created_at": now(), "stages": {},
                                 "selections": {}}
        self.record["args"] = dataclasses.asdict(args)
        self.record["wandb_group"] = out.name if self.wandb_flags else None
        for s in self.stages:
            self.record["stages"].setdefault(s.name, {"status": "pending", "starts": 0, "wall_s": 0.0,
                                                      "attempts": []})
            self.record["stages"][s.name].update({"kind": s.kind, "context": s.context, "agent": s.agent,
                                                   "seed": s.seed, "deps": list(s.deps)})
        self.lock = threading.Lock()
        self.assumed: dict[str, str] = {}  # dry run: stage -> the seed assumed best

    # ---- pipeline.json
    def save(self) -> None:
        if self.dry_run:
            return
        with self.lock:
            self.record["updated_at"] = now()
            write_json_atomic(self.out / "pipeline.json", self.record)

    def rec(self, name: str) -> dict:
        return self.record["stages"][name]

    # ---- stage inputs chosen from earlier results
    def best_of(self, context: int) -> str:
        """The stage of context k's chain whose best.pt has the best smoothed score (ties: the earlier seed)."""
        names = chain_stages(self.args, context)
        if not all(self.rec(n)["status"] == "done" for n in names):
            if not self.dry_run:
                raise PipelineError(f"best seed of context {context} asked before its runs finished")
            self.assumed[f"c{context}"] = names[0]
            return names[0]  # dry run: the first seed stands in (documented in --help and the output)
        scores = {n: read_train_state(self.out / "runs" / n / "best.pt")["train_state"]["best_score"] for n in names}
        best = max(names, key=lambda n: (scores[n], -names.index(n)))
        self.record["selections"][f"c{context}"] = {"rule": "highest train_state.best_score of best.pt, ties to "
                                                            "the earlier seed", "best_scores": scores, "chosen": best}
        return best

    def checkpoint_of(self, context: int) -> str:
        return f"runs/{self.best_of(context)}/best.pt"

    def fresh_command(self, stage: Stage) -> list[str]:
        a = self.args
        if stage.kind == "eval":
            cmd = [self.python, str(EVALUATOR), "--checkpoint", self.checkpoint_of(stage.context),
                   "--num-episodes", str(a.eval_episodes), "--output", buffer_path(stage.context)]
            if stage.context >= 2:  # Sec. 4.2.2: column k is evaluated from the states where column k-1 stopped
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            return cmd + shlex.split(a.eval_args)
        cmd = [self.python, str(TRAINER), "--env-id", a.env_id, "--seed", str(stage.seed), "--run-name", stage.name]
        if stage.agent == "base":
            cmd += ["--total-timesteps", str(a.base_timesteps), "--stop-on-plateau"]
        else:
            cmd += ["--init-checkpoint", self.checkpoint_of(stage.context - 1),
                    "--total-timesteps", str(a.context_timesteps)]
            if stage.agent in ("memento_pnn", "memento"):
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            if stage.agent == "memento":
                cmd += ["--no-add-column"]
        if self.wandb_flags:
            cmd += ["--wandb-group", self.out.name, "--wandb-job-type", f"c{stage.context}_{stage.agent}"]
        return cmd + shlex.split(a.train_args)

    def inputs_of(self, cmd: list[str]) -> dict[str, str]:
        paths = [cmd[i + 1] for i, f in enumerate(cmd[:-1]) if f in ("--init-checkpoint", "--memento-buffer",
                                                                      "--checkpoint")]
        return {p: sha256(self.out / p) for p in paths}

    def outputs_of(self, stage: Stage) -> list[str]:
        if stage.kind == "eval":
            return [buffer_path(stage.context), buffer_path(stage.context).replace(".npz", ".summary.json")]
        return [f"runs/{stage.name}/{f}" for f in TRAIN_OUTPUTS]

    def files_match(self, recorded: dict[str, str]) -> str | None:
        """None if every recorded file exists with its sha256, else a description of the first that does not."""
        for p, digest in recorded.items():
            path = self.out / p
            if not path.is_file():
                return f"{p} is missing"
            if sha256(path) != digest:
                return f"{p} changed (sha256 differs from pipeline.json)"
        return None

    # ---- what to do with a stage now
    def decide(self, stage: Stage) -> tuple[str, list[str]]:
        """("skip", cmd) for a done stage whose files match, ("start", cmd) or ("resume", cmd) otherwise."""
        r = self.rec(stage.name)
        run_dir = self.out / "runs" / stage.name
        cmd = self.fresh_command(stage)
        if r["status"] == "done":
            if r["argv"][1:] != cmd[1:]:  # the interpreter may differ, the flags may not
                i = next(i for i, (a, b) in enumerate(zip([*r["argv"], ""], [*cmd, ""])) if i and a != b)
                raise PipelineError(f"stage {stage.name} ran with `{shlex.join(r['argv'][i - 1:i + 1])}`, this "
                                    f"invocation plans `{shlex.join(cmd[i - 1:i + 1])}` ({r['log']} has its full "
                                    f"command): the settings differ; use the original flags or a new --out")
            problem = self.files_match(r.get("outputs", {})) or self.files_match(r.get("inputs", {}))
            if problem is None:
                return "skip", r["argv"]
            if stage.kind == "train" and run_dir.exists():
                raise PipelineError(f"stage {stage.name} is done but {problem}; remove {run_dir} (and the stages "
                                    f"after it) to redo it")
            print(f"note: stage {stage.name} is done but {problem}: it runs again", flush=True)
        if stage.kind == "train" and (run_dir / "latest.pt").is_file():
            return "resume", [self.python, str(TRAINER), "--resume", f"runs/{stage.name}/latest.pt"]
        return "start", cmd

    def print_command(self, stage: Stage, action: str, cmd: list[str]) -> None:
        where = f"cd {shlex.quote(str(self.out))} && "
        print(f"==> [{stage.name}] {action}: {where}{shlex.join(cmd)}", flush=True)

    # ---- dry run
    def dry(self) -> None:
        print(f"# dry run: {len(self.stages)} stages, cwd of every command = {self.out}", flush=True)
        for stage in self.stages:
            action, cmd = self.decide(stage)
            self.print_command(stage, "would skip (done)" if action == "skip" else f"would {action}", cmd)
        if self.assumed:
            print("# paths of stages after a best-seed choice assume the first seed of that context: "
                  + ", ".join(f"{c}: {n}" for c, n in self.assumed.items()) + " (chosen after the runs: highest "
                  "best_score in best.pt)", flush=True)

    # ---- real run
    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        (self.out / "buffers").mkdir(exist_ok=True)
        for s in self.stages:  # left "running" by a killed pipeline, or failed last time: try again
            if self.rec(s.name)["status"] in ("running", "failed"):
                self.rec(s.name)["status"] = "pending"
        self.save()
        print(f"pipeline {self.out}: {len(self.stages)} stages, {self.args.parallel} at a time"
              + ("" if self.wandb_flags else " (the trainer has no --wandb-group: runs are not grouped in wandb)"),
              flush=True)
        running: dict[str, tuple[subprocess.Popen, threading.Thread, float]] = {}
        actions = self.check_done_stages()
        interrupts = []

        def on_signal(signum, frame):
            interrupts.append(signum)
            # the children run in their own process groups: each gets exactly one SIGINT per signal we get
            # (a second one makes the trainer abort at once, as a second Ctrl-C would)
            for name, (proc, _, _) in list(running.items()):
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
            print(f"\nstop requested: forwarded to {len(running)} running stage(s), waiting for them"
                  + (" (Ctrl-C again aborts them)" if len(interrupts) == 1 else ""), file=sys.stderr, flush=True)

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while True:
                if not interrupts:
                    for stage in self.stages:
                        if len(running) >= self.args.parallel:
                            break
                        r = self.rec(stage.name)
                        if (stage.name in running or r["status"] != "pending" or stage.name in actions
                                or not all(self.rec(d)["status"] == "done" for d in stage.deps)):
                            continue
                        started = self.launch(stage, actions)
                        if started is not None:
                            running[stage.name] = started
                            if interrupts:  # the signal came while it was starting: it gets it too
                                os.killpg(started[0].pid, signal.SIGINT)
                            break  # re-check the signal and the slots before the next start
                if not running:
                    break
                for name, (proc, reader, t0) in list(running.items()):
                    if proc.poll() is not None:
                        reader.join()
                        del running[name]
                        self.finish(self.by_name[name], proc.returncode, time.time() - t0, bool(interrupts))
                time.sleep(0.2)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            for proc, reader, _ in running.values():  # only after an error in this process: stop the stages too
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGINT)
                proc.wait()
                reader.join()
        return self.summary(actions, bool(interrupts))

    def check_done_stages(self) -> dict[str, str]:
        """Skip the done stages whose files still match pipeline.json; the others run again (stages in order)."""
        actions = {}
        for stage in self.stages:
            r = self.rec(stage.name)
            if r["status"] != "done":
                continue
            stale = [d for d in stage.deps if self.rec(d)["status"] != "done"]
            if stale and stage.kind == "train":
                raise PipelineError(f"stage {stage.name} is done but its input stage {stale[0]} runs again; remove "
                                    f"{self.out / 'runs' / stage.name} (and the stages after it) to redo it")
            action = "start" if stale else self.decide(stage)[0]
            if action == "skip":
                actions[stage.name] = "skip"
                print(f"==> [{stage.name}] skip: done, files match pipeline.json", flush=True)
            else:
                r["status"] = "pending"
        return actions

    def launch(self, stage: Stage, actions: dict[str, str]):
        r = self.rec(stage.name)
        try:
            action, cmd = self.decide(stage)
        except PipelineError as e:
            actions[stage.name] = "failed"
            print(f"error: {e}", file=sys.stderr, flush=True)
            self.finish_record(stage, "failed", str(e))
            return None
        actions[stage.name] = action
        if action == "start" or not r.get("argv"):  # a resumed run keeps the command it was started with
            fresh = self.fresh_command(stage)
            r.update({"argv": fresh, "command": f"cd {shlex.quote(str(self.out))} && {shlex.join(fresh)}",
                      "cwd": str(self.out), "inputs": self.inputs_of(fresh), "log": f"logs/{stage.name}.log"})
        run_dir = self.out / "runs" / stage.name
        if action == "resume" and training_finished(run_dir) and (run_dir / "best.pt").is_file():
            actions[stage.name] = "recorded"  # it finished, but the last pipeline stopped before recording it
            self.finish_record(stage, "done")
            return None
        if stage.kind == "train" and action == "start" and run_dir.exists():
            shutil.rmtree(run_dir)  # interrupted before its first checkpoint: nothing to resume
        r["status"], r["starts"] = "running", r["starts"] + 1
        r.pop("note", None)
        r["attempts"].append({"action": action, "command": shlex.join(cmd), "started_at": now()})
        self.save()
        self.print_command(stage, f"{action} (start {r['starts']})", cmd)
        log = open(self.out / r["log"], "a", buffering=1)
        log.write(f"# {now()} {action}: cd {shlex.quote(str(self.out))} && {shlex.join(cmd)}\n")
        # own process group: a terminal's Ctrl-C reaches only the pipeline, which forwards exactly one SIGINT
        proc = subprocess.Popen(cmd, cwd=self.out, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                bufsize=1, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})

        def copy_output():
            with log:
                for line in proc.stdout:
                    log.write(line)
                    print(f"[{stage.name}] {line}", end="", flush=True)

        reader = threading.Thread(target=copy_output, daemon=True)
        reader.start()
        return proc, reader, time.time()

    def finish(self, stage: Stage, returncode: int, wall_s: float, interrupted: bool) -> None:
        r = self.rec(stage.name)
        r["wall_s"] = round(r["wall_s"] + wall_s, 3)
        r["attempts"][-1].update({"returncode": returncode, "wall_s": round(wall_s, 3)})
        if stage.kind == "train":
            run_dir = self.out / "runs" / stage.name
            finished = training_finished(run_dir)
            if finished and (run_dir / "best.pt").is_file():
                return self.finish_record(stage, "done")
            if finished:
                return self.finish_record(stage, "failed", "no game finished within the budget: no best.pt (raise "
                                                           "the budget or lower --max-episode-frames)")
        elif returncode == 0 and (self.out / buffer_path(stage.context)).is_file():
            return self.finish_record(stage, "done")
        if interrupted:
            return self.finish_record(stage, "pending", f"interrupted (exit {returncode}); a rerun "
                                                        + ("resumes it" if stage.kind == "train" else "restarts it"))
        self.finish_record(stage, "failed", f"exit code {returncode}, see {r['log']}")

    def finish_record(self, stage: Stage, status: str, note: str | None = None) -> None:
        r = self.rec(stage.name)
        r["status"] = status
        if note:
            r["note"] = note
        else:
            r.pop("note", None)
        if status == "done":
            r["outputs"] = {p: sha256(self.out / p) for p in self.outputs_of(stage)}
            r["finished_at"] = now()
        self.save()
        print(f"==> [{stage.name}] {status}" + (f": {note}" if note else "")
              + (f" ({r['wall_s']:.1f} s)" if status == "done" else ""), flush=True)

    def summary(self, actions: dict[str, str], interrupted: bool) -> int:
        counts: dict[str, list[str]] = {}
        for s in self.stages:
            status, action = self.rec(s.name)["status"], actions.get(s.name)
            label = ("skipped (done before)" if action == "skip" else
                     "recorded (had finished)" if action == "recorded" else
                     f"{'resumed' if action == 'resume' else 'ran'}, done" if status == "done" else
                     "failed" if status == "failed" else
                     "interrupted" if action else "not started")
            counts.setdefault(label, []).append(s.name)
        print("\nsummary:", flush=True)
        for label, names in counts.items():
            print(f"  {label}: {', '.join(names)}", flush=True)
        for c, sel in self.record["selections"].items():
            print(f"  best of context {c[1:]}: {sel['chosen']} (best_score {sel['best_scores'][sel['chosen']]:.2f})")
        print(f"  pipeline.json: {self.out / 'pipeline.json'}", flush=True)
        if interrupted:
            print(f"interrupted: rerun the same command (with --out {self.out}) to continue", flush=True)
            return 130
        if any(self.rec(s.name)["status"] == "failed" for s in self.stages):
            print(f"failed stages: see {self.out / 'logs'}; rerun the same command (with --out {self.out}) after "
                  f"fixing them", flush=True)
            return 1
        if self.args.report:
            result = subprocess.run([self.python, str(REPORT), str(self.out)])
            if result.returncode != 0:
                print("warning: report.py failed", file=sys.stderr, flush=True)
        return 0


def load_record(out: Path, env_id: str) -> dict | None:
    path = out / "pipeline.json"
    if out.exists() and not out.is_dir():
        raise PipelineError(f"--out {out}: is a file, expected a folder")
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PipelineError(f"{path}: not readable JSON ({e})")
    if record.get("format_version") != FORMAT_VERSION:
        raise PipelineError(f"{path}: field 'format_version' is {record.get('format_version')}, "
                            f"expected {FORMAT_VERSION}")
    recorded_env = record.get("args", {}).get("env_id")
    if recorded_env != env_id:
        raise PipelineError(f"{path}: field 'args.env_id' is {recorded_env}, expected {env_id} (--env-id)")
    return record


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        check_args(args)
        out = Path(args.out or default_out(args.env_id))
        pipeline = Pipeline(args, out, load_record(out, args.env_id), args.dry_run)
        if args.dry_run:
            pipeline.dry()
            return 0
        return pipeline.run()
    except (PipelineError, ValueError) as e:  # one-line errors, also pnn's CheckpointError on a torn best.pt
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None


if __name__ == "__main__":
    sys.exit(main())
