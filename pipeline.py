"""pipeline.py — the whole Memento-PNN protocol of Sec. 3.3.1 for one game, as one command, with the controls and
the whole-game test that make its comparison sound.

    python pipeline.py --env-id AsterixNoFrameskip-v4 --contexts 3 --base-seeds 1 2 3 --seeds 1 2 3 --baselines \
        --out runs/asterix_pipeline

It runs the stage scripts as subprocesses (with this interpreter), each with cwd = the pipeline folder, so that
every path in their command lines, checkpoints and buffers is relative to that folder:
    context 1   c1_base_s<seed>           ppo_pnn_memento.py --stop-on-plateau      (one per --base-seeds)
                c1_select_s<seed>         select_checkpoint.py: best.pt, latest.pt and the run's candidates/ played
                                          for --select-episodes games (--select-seed) -> selections/c1_base_s<seed>.json
                c1_eval                   evaluate_memento_buffer.py (--buffer-seed) on the chosen checkpoint C
                                          -> buffers/c1_buffer.npz
    context k   ck_memento_pnn_s<seed>    --init-checkpoint C --memento-buffer buffers/c<k-1>_buffer.npz
      (k >= 2)  ck_memento_s<seed>        ... --no-add-column                                (--baselines)
                ck_base_final_s<seed>     --init-checkpoint C (no buffer; Adam and beta continue)  (--baselines)
                ck_pnn_normal_s<seed>     --init-checkpoint C --add-column (a new column on the normal game: the
                                          capacity/plasticity control)                        (--baselines)
                ck_fresh_memento_s<seed>  --memento-buffer buffers/c<k-1>_buffer.npz, no checkpoint (a fresh
                                          network on the same states: what the laterals buy)  (--baselines)
                ck_fresh_memento_wide_s<seed>  ... --capacity-of-column k (the same network with its last hidden
                                          layer widened to Memento-PNN's trainable weights: width) (--baselines)
                c2_random_column_pnn_s<seed>  Memento-PNN's command + --untrained-earlier-columns (its new column
                                          reads C's column reset to its initialisation: what the features
                                          transfer; k = 2 only)                                (--baselines)
                ck_eval                   the chosen ck_memento_pnn seed's latest.pt, episodes started from
                                          buffers/c<k-1>_buffer.npz (Sec. 4.2.2) -> buffers/ck_buffer.npz
      (k >= 3)                            Memento-PNN starts from c<k-1>'s chosen latest.pt; each control goes on
                                          from its own c<k-1> run's latest.pt (memento on Memento-PNN's buffer,
                                          --allow-foreign-buffer), fresh_memento starts fresh again
    whole games wg_<agent>[_s<seed>]      (--whole-games N > 0, contexts >= 2) every context-2 agent's final
                                          checkpoint (latest.pt) plays N whole games from the real start with
                                          --whole-game-seed, disjoint from every stage-2, selection and probe seed:
                                          base_checkpoint (C), base_final, memento, pnn_normal (its new column),
                                          memento_score (stack_memento_score_s<seed>: C's column, then the Memento
                                          agent's, by the score selector), fresh_memento_score (the same with the
                                          fresh network), fresh_memento_wide_score (the wide one),
                                          random_column_pnn_score (C's column, then the new column reading the
                                          untrained one), memento_pnn_score, memento_pnn_learned (probe_s<seed>:
                                          column_selector.py) -> whole_games/<agent>_s<seed>.npz, collected into
                                          whole_games.json
                wg_c<k>_<agent>_s<seed>   (k >= 3) the same agents of context k but the learned selector (and C):
                                          the stacks hold the control's column of each context 2..k ->
                                          whole_games/c<k>_<agent>_s<seed>.npz, collected into whole_games_c<k>.json
C for context 2 is the candidate checkpoint with the highest mean over the independent selection games, over all base
seeds (ties: the earlier seed); for k >= 3 it is the latest.pt of the best ck-1 Memento-PNN seed (highest best_score
of its best.pt: a training-curve maximum; with --replicates each replicate has one seed, so nothing is chosen).

Trainer runs land in <out>/runs/<stage name>/ (the trainer writes runs/<run_name> relative to its cwd), buffers
in <out>/buffers/, each stage's output in <out>/logs/<stage name>.log, and <out>/pipeline.json records every
stage: its command line, status (pending/running/done/failed), starts, wall seconds, the sha256 of its inputs
and outputs, and the code (git commit, dirty tree, each script's sha256) it ran with. Rerunning the same command
continues: done stages whose files still match are skipped, an interrupted training run is resumed (--resume
<run>/latest.pt) unless its input files changed, an interrupted evaluation restarts. Ctrl-C forwards one SIGINT to
each running stage (they finish cleanly and write what they have) and exits 130.

--launcher submitit-local / slurm runs each stage as a submitit job instead (stage_jobs.py): on this machine, or on
SLURM through sbatch with the --slurm-train / --slurm-eval resources (a training job on several GPUs runs the trainer
under torchrun). Stages still wait for their inputs here; pipeline.json also records each stage's job (id, state,
submitit's logs); a rerun waits for the jobs that a killed pipeline left running; a training job stopped by the
scheduler's time-limit signal is resubmitted and resumes; Ctrl-C stops every job once. --env-ids A B C runs one
pipeline per game side by side (sweep.py).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from protocol import pipeline_summary
from protocol import preregistration
from protocol.pipeline_commands import StageCommands
from protocol.pipeline_jobs import JobRunner
from protocol.pipeline_plan import (FORMAT_VERSION, TRAINER, Args, NoPlateauError, PipelineError, Stage,
                                    check_stage_flags, code_record, default_out, files_match, load_record, now,
                                    parse_args, plan_stages, planned_steps_line, plateau_note, read_train_state, sha256,
                                    trainer_flags, training_finished, write_json_atomic)


# ----- the pipeline -------------------------------------------------------------------------------------------
def stage_settings(argv: list[str]) -> list[str]:
    """What a done stage's command must keep to stay done: the script's name and its flags. The interpreter and the
    clone's folder may differ (a moved checkout continues), and so may --torch-threads, which --parallel sets."""
    flags = argv[2:]
    kept = [a for i, a in enumerate(flags) if a != "--torch-threads" and (i == 0 or flags[i - 1] != "--torch-threads")]
    return [Path(argv[1]).name, *kept]


def check_preregistration(args: Args) -> None:
    """A pipeline run with --preregistration: the file is valid, its design flags are these and every base seed is
    one it plans (no stage command changes: the field only goes into pipeline.json)."""
    prereg = preregistration.load(args.preregistration)
    problems = preregistration.design_disagreements(prereg, args)
    problems += [f"base seed {s} is not in the planned order 'seeds.base_seeds'" for s in args.base_seeds
                 if s not in prereg.base_seeds]
    if problems:
        raise PipelineError(f"--preregistration {args.preregistration}: the flags disagree with it: "
                            f"{'; '.join(problems)}")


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
        if args.preregistration:  # a replicate of a pre-registered sweep: the file's sha256 beside its results
            check_preregistration(args)
            preregistration.record_in(self.record, args.preregistration)
        # the group is chosen once and kept: a copied or renamed folder resumes into the same wandb group
        self.record.setdefault("wandb_group", out.name if self.wandb_flags else None)
        self.code = code_record()
        earlier = self.record.get("code")
        if earlier is not None and not dry_run and (earlier.get("commit"), earlier.get("scripts")) != (
                self.code["commit"], self.code["scripts"]):
            changed = sorted(f for f in set(earlier.get("scripts", {})) | set(self.code["scripts"])
                             if earlier.get("scripts", {}).get(f) != self.code["scripts"].get(f))
            print(f"note: {out / 'pipeline.json'} ran with other code (commit {str(earlier.get('commit'))[:12]}, now "
                  f"{str(self.code['commit'])[:12]}; files differ: {', '.join(changed) or 'none'}): done stages are "
                  f"kept, the stages that run now record the new code", flush=True)
        self.record.setdefault("code_history", [])
        if not self.record["code_history"] or self.record["code_history"][-1] != self.code:
            self.record["code_history"].append(self.code)
        self.record["code"] = self.code
        self.record["seeds"] = {"buffer": args.buffer_seed, "select": args.select_seed,
                                "whole_game": args.whole_game_seed, "probe": args.probe_seed,
                                "probe_games": [args.probe_seed + 1000 * k for k in range(args.contexts)]}
        cpus = os.cpu_count() or 1
        self.threads = max(1, cpus // args.parallel) if args.parallel > 1 else None  # per stage, when several run
        if args.launcher == "slurm":
            self.threads = None  # each job has CPUs of its own (--slurm-train.cpus / --slurm-eval.cpus)
        for s in self.stages:
            self.record["stages"].setdefault(s.name, {"status": "pending", "starts": 0, "wall_s": 0.0,
                                                      "attempts": []})
            self.record["stages"][s.name].update({"kind": s.kind, "context": s.context, "agent": s.agent,
                                                   "seed": s.seed, "deps": list(s.deps)})
        self.lock = threading.Lock()
        self.assumed: dict[str, str] = {}  # dry run: stage -> the seed assumed best
        self.started = time.time()  # this invocation's start (progress lines)
        self.commands = StageCommands(self)  # what each stage runs (pipeline_commands.py)
        self.jobs = JobRunner(self)  # --launcher submitit-local / slurm (pipeline_jobs.py)

    # ---- pipeline.json
    def save(self) -> None:
        if self.dry_run:
            return
        with self.lock:
            self.record["updated_at"] = now()
            write_json_atomic(self.out / "pipeline.json", self.record)

    def rec(self, name: str) -> dict:
        return self.record["stages"][name]

    # ---- what to do with a stage now
    def decide(self, stage: Stage) -> tuple[str, list[str]]:
        """("skip", cmd) for a done stage whose files match, ("start", cmd) or ("resume", cmd) otherwise."""
        r = self.rec(stage.name)
        run_dir = self.out / "runs" / stage.name
        cmd = self.commands.fresh_command(stage)
        if r["status"] == "done":
            ran, plans = stage_settings(r["argv"]), stage_settings(cmd)
            if ran != plans:
                i = next(i for i, (a, b) in enumerate(zip([*ran, ""], [*plans, ""])) if a != b)
                raise PipelineError(f"stage {stage.name} ran with `{shlex.join(ran[max(i - 1, 0):i + 1])}`, this "
                                    f"invocation plans `{shlex.join(plans[max(i - 1, 0):i + 1])}` ({r['log']} has its "
                                    f"full command): the settings differ; use the original flags or a new --out")
            problem = files_match(self.out, r.get("outputs", {})) or files_match(self.out, r.get("inputs", {}))
            if problem is None:
                return "skip", r["argv"]
            if stage.kind == "train" and run_dir.exists():
                raise PipelineError(f"stage {stage.name} is done but {problem}; remove {run_dir} (and the stages "
                                    f"after it) to redo it")
            print(f"note: stage {stage.name} is done but {problem}: it runs again", flush=True)
        if stage.kind == "train" and (run_dir / "latest.pt").is_file():
            problem = files_match(self.out, r.get("inputs", {}))
            if problem is not None:  # the run's checkpoint or buffer is not the one it started from
                raise PipelineError(f"stage {stage.name} cannot resume: its input {problem}; remove {run_dir} (and "
                                    f"the stages after it) to redo it")
            resume = [self.python, str(TRAINER), "--resume", f"runs/{stage.name}/latest.pt"]
            return "resume", (resume if self.threads is None or "--torch-threads" in self.args.train_args
                              else resume + ["--torch-threads", str(self.threads)])
        return "start", cmd

    def print_command(self, stage: Stage, action: str, cmd: list[str]) -> None:
        where = f"cd {shlex.quote(str(self.out))} && "
        print(f"==> [{stage.name}] {action}: {where}{shlex.join(cmd)}", flush=True)

    # ---- dry run
    def dry(self) -> None:
        print(f"# dry run: {len(self.stages)} stages, cwd of every command = {self.out}", flush=True)
        if note := plateau_note(self.args):
            print(f"# {note}", flush=True)
        for stage in self.stages:
            action, cmd = self.decide(stage)
            self.print_command(stage, "would skip (done)" if action == "skip" else f"would {action}", cmd)
            if self.args.launcher == "slurm" and action != "skip":
                self.jobs.print_job_plan(stage, cmd)
        if self.assumed:
            print("# paths of stages after a best-seed choice assume the first seed of that context: "
                  + ", ".join(f"{c}: {n}" for c, n in self.assumed.items()) + " (chosen after the runs: context 1 by "
                  "the selection games' mean, later contexts by best_score in best.pt)", flush=True)

    # ---- real run
    def run(self) -> int:
        if self.args.launcher != "local":
            return self.jobs.run_jobs()
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "logs").mkdir(exist_ok=True)
        (self.out / "buffers").mkdir(exist_ok=True)
        for s in self.stages:  # left "running" by a killed pipeline, or failed last time: try again
            if self.rec(s.name)["status"] in ("running", "failed", "left_out"):
                self.rec(s.name)["status"] = "pending"
        self.save()
        print(f"pipeline {self.out}: {len(self.stages)} stages, {self.args.parallel} at a time"
              + ("" if self.wandb_flags else " (the trainer has no --wandb-group: runs are not grouped in wandb)"),
              flush=True)
        print(planned_steps_line(self.args, [st for st in self.stages
                                             if st.kind == "train" and self.rec(st.name)["status"] != "done"]),
              flush=True)
        if note := plateau_note(self.args):
            print(note, flush=True)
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
                while not interrupts and (stage := self.ready_stage(running, actions)) is not None:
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
        return pipeline_summary.summary(self, actions, bool(interrupts))

    def ready_stage(self, running: dict, actions: dict[str, str]) -> Stage | None:
        """The first stage that may start now (either launcher): a slot is free, it is pending and was not handled in
        this invocation yet, and every stage it reads from is done."""
        if len(running) >= self.args.parallel:
            return None
        return next((s for s in self.stages if s.name not in running and s.name not in actions
                     and self.rec(s.name)["status"] == "pending"
                     and all(self.rec(d)["status"] == "done" for d in s.deps)), None)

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

    def prepare(self, stage: Stage, actions: dict[str, str]) -> tuple[str, list[str]] | None:
        """A stage about to start (either launcher): its action and command, recorded in pipeline.json and printed;
        None if it need not run (it failed to plan, or it had finished)."""
        r = self.rec(stage.name)
        try:
            action, cmd = self.decide(stage)
        except NoPlateauError as e:
            actions[stage.name] = "left_out"
            # the reason once; the other stages that needed the checkpoint only say that they are left out
            said = any(a == "left_out" for n, a in actions.items() if n != stage.name)
            self.finish_record(stage, "left_out", str(e), shown="(no plateau, above)" if said else None)
            return None
        except PipelineError as e:
            actions[stage.name] = "failed"
            print(f"error: {e}", file=sys.stderr, flush=True)
            self.finish_record(stage, "failed", str(e))
            return None
        actions[stage.name] = action
        if action == "start" or not r.get("argv"):  # a resumed run keeps the command it was started with
            fresh = self.commands.fresh_command(stage)
            r.update({"argv": fresh, "command": f"cd {shlex.quote(str(self.out))} && {shlex.join(fresh)}",
                      "cwd": str(self.out), "inputs": self.commands.inputs_of(fresh), "log": f"logs/{stage.name}.log"})
        run_dir = self.out / "runs" / stage.name
        if action == "resume" and training_finished(run_dir) and (run_dir / "best.pt").is_file():
            actions[stage.name] = "recorded"  # it finished, but the last pipeline stopped before recording it
            self.finish_record(stage, "done")
            return None
        if stage.kind == "train" and action == "start" and run_dir.exists():
            shutil.rmtree(run_dir)  # interrupted before its first checkpoint: nothing to resume
        r["status"], r["starts"] = "running", r["starts"] + 1
        r.pop("note", None)
        r["code"] = {"commit": self.code["commit"], "dirty": self.code["dirty"]}
        r["attempts"].append({"action": action, "command": shlex.join(cmd), "started_at": now(),
                              "commit": self.code["commit"], "dirty": self.code["dirty"]})
        for folder in ("selections", "whole_games"):
            (self.out / folder).mkdir(exist_ok=True)
        self.save()
        self.print_command(stage, f"{action} (start {r['starts']})", cmd)
        return action, cmd

    def launch(self, stage: Stage, actions: dict[str, str]):
        prepared = self.prepare(stage, actions)
        if prepared is None:
            return None
        action, cmd = prepared
        r = self.rec(stage.name)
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

    def finish(self, stage: Stage, returncode: int | None, wall_s: float, interrupted: bool,
               failure: str | None = None) -> None:
        """Record how a stage ended, judged by its files (a training run) or its exit code and outputs; `failure`: a
        job's own words for a failure (which job, and where its logs are)."""
        r = self.rec(stage.name)
        r["wall_s"] = round(r["wall_s"] + wall_s, 3)
        r["attempts"][-1].update({"returncode": returncode, "wall_s": round(wall_s, 3)})
        if stage.kind == "train":
            run_dir = self.out / "runs" / stage.name
            finished = training_finished(run_dir)
            if finished and (run_dir / "best.pt").is_file():
                return self.finish_record(stage, "done")
            if finished:
                info = read_train_state(run_dir / "latest.pt")
                games, window = info["train_state"].get("episodes", 0), info["args"].get("score_window_episodes")
                return self.finish_record(stage, "failed", f"only {games} game(s) finished within the budget, fewer "
                                                           f"than the score window of {window} "
                                                           f"(--score-window-episodes): no best.pt (raise the budget, "
                                                           f"lower the window or --max-episode-frames)")
        elif returncode == 0 and all((self.out / o).is_file() for o in self.commands.outputs_of(stage)):
            return self.finish_record(stage, "done")
        if interrupted:
            return self.finish_record(stage, "pending", f"interrupted (exit {returncode}); a rerun "
                                                        + ("resumes it" if stage.kind == "train" else "restarts it"))
        self.finish_record(stage, "failed", failure or f"exit code {returncode}, see {r['log']}")

    def finish_record(self, stage: Stage, status: str, note: str | None = None, shown: str | None = None) -> None:
        """The stage's status and note into pipeline.json, and its line (`shown` instead of the note, if given)."""
        r = self.rec(stage.name)
        r["status"] = status
        if note:
            r["note"] = note
        else:
            r.pop("note", None)
        if status == "done":
            r["outputs"] = {p: sha256(self.out / p) for p in self.commands.outputs_of(stage)}
            r["finished_at"] = now()
        self.save()
        done = sum(self.rec(s.name)["status"] == "done" for s in self.stages)  # the whole's progress (issue 32.9)
        print(f"==> [{stage.name}] {status}" + (f" {shown}" if shown else f": {note}" if note else "")
              + (f" ({r['wall_s']:.1f} s)" if status == "done" else "")
              + f"; {done}/{len(self.stages)} stages done, {(time.time() - self.started) / 60:.1f} min in this run",
              flush=True)


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv, __doc__.split("\n\n")[0])
        if args.env_ids or args.replicates:  # several games, or bases as replicates: one pipeline each
            from protocol import sweep

            return sweep.run_sweep(args) if args.env_ids else sweep.run_replicates(args, argv)
        check_stage_flags(args)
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
