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
                                          fresh network), memento_pnn_score, memento_pnn_learned (probe_s<seed>:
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

import stage_jobs

ROOT = Path(__file__).resolve().parent
TRAINER = ROOT / "ppo_pnn_memento.py"
EVALUATOR = ROOT / "evaluate_memento_buffer.py"
SELECTOR = ROOT / "select_checkpoint.py"
PROBE = ROOT / "column_selector.py"
PNN_TOOL = ROOT / "pnn.py"
REPORT = ROOT / "report.py"
FORMAT_VERSION = 1
# the code a stage runs: pipeline.json records each file's sha256 (with the git commit) beside its results
CODE_FILES = ("pipeline.py", "ppo_pnn_memento.py", "evaluate_memento_buffer.py", "select_checkpoint.py",
              "column_selector.py", "memento_env.py", "atari_env.py", "minatar_env.py", "gym_env.py", "ranks.py",
              "pnn.py", "stats.py", "report.py", "stage_jobs.py", "sweep.py")
# the agents of the whole-game test, in table order (report.py's names)
WHOLE_GAME_AGENTS = ("base_checkpoint", "base_final", "memento", "memento_score", "pnn_normal", "memento_pnn_score",
                     "memento_pnn_learned", "fresh_memento_score")
# the whole-game agents that are a score-switched stack of the base checkpoint's column and a single-column model
STACKED_AGENTS = {"memento_score": "memento", "fresh_memento_score": "fresh_memento"}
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
    context_budget_multiple: float = 0.0
    """the agent steps of every run of context k >= 2 as this multiple of the base checkpoint's agent steps (the
    thesis: 100M after checkpoints at 35.7M-162.4M, i.e. 0.6x-2.8x, median 1.7x); 0: --context-timesteps"""
    require_plateau: bool = False
    """the plateau premise (Sec. 3.3.1): a base seed whose run did not plateau within --base-timesteps is left out
    of the checkpoint selection; with none left, the later stages do not run and the pipeline exits 3"""
    replicates: bool = False
    """bases as replicates (replicates.py): one pipeline per --base-seeds seed in <out>/base_s<seed>, each with its
    own checkpoint selection, buffer and compared agents (trained once, with the base's seed), all playing the same
    whole games; implies --require-plateau; replicates.py <out> reports them with paired statistics"""
    eval_episodes: int = 1000
    """episodes of each stage-2 evaluation = states in its Memento buffer (Sec. 3.3.1: at least 1000)"""
    baselines: bool = False
    """also train the controls in every context k >= 2, from the same checkpoint as the Memento-PNN column: the
    continued base ("base final"), the single-column Memento agent (Table 4.4), a new column on the normal game
    (pnn_normal: the capacity/plasticity control) and a fresh network without laterals on the same Memento env
    (fresh_memento: what the laterals buy)"""
    buffer_seed: int = 1
    """evaluator seed of every stage-2 buffer (each game of it has its own stream from (seed, game))"""
    select_episodes: int = 100
    """games per candidate checkpoint of each base seed in its selection (select_checkpoint.py)"""
    select_seed: int = 100
    """seed of the selection games"""
    whole_games: int = 200
    """whole games from the real start per agent and seed after context 2 (0: no whole-game stages)"""
    whole_game_seed: int = 1000
    """seed of the whole-game test games: must differ from every stage-2, selection and probe seed"""
    probe_seed: int = 500
    """column_selector.py --seed of the learned selectors (its games use seeds probe_seed + 1000 k)"""
    train_args: str = ""
    """flags appended to every training command (shell syntax), e.g. '--num-envs 8 --wandb-mode disabled'"""
    context_train_args: str = ""
    """flags appended after --train-args to the training commands of contexts k >= 2 only, e.g. '--alpha-init 0.1'
    (the bases' commands, and so their finished runs, stay as they were)"""
    eval_args: str = ""
    """flags appended to every evaluation command (shell syntax), e.g. '--num-envs 16'"""
    probe_args: str = ""
    """flags appended to every column_selector.py command (the learned selector's probe), e.g.
    '--episodes-per-context 16'"""
    out: str | None = None
    """the pipeline folder (default: runs/<env>__pipeline__<unix time>); rerun with the same --out to continue"""
    parallel: int = 1
    """run up to this many independent stages at once (the base seeds; the seeds and agents of a context); each
    stage then gets --torch-threads max(1, cpus // parallel) unless its --train-args / --eval-args set it"""
    dry_run: bool = False
    """print every stage's command (with its cwd) and run nothing; where a command depends on a best-seed choice
    not made yet, it shows the path of that context's first seed (and says so)"""
    report: bool = True
    """run report.py on the pipeline folder once every stage is done"""
    launcher: Literal["local", "submitit-local", "slurm"] = "local"
    """how the stages run: local = subprocesses of this command; submitit-local = each stage a submitit job on this
    machine (the SLURM path, without SLURM); slurm = each stage a SLURM job (sbatch through submitit) with the
    --slurm-train / --slurm-eval resources. Stages wait for their inputs as with local, pipeline.json records each
    job, a rerun waits for the jobs the last invocation left running, Ctrl-C stops the jobs; --parallel bounds the
    jobs queued or running at once"""
    slurm_train: stage_jobs.Resources = field(default_factory=stage_jobs.train_resources)
    """SLURM resources of each training stage (--launcher slurm)"""
    slurm_eval: stage_jobs.Resources = field(default_factory=stage_jobs.eval_resources)
    """SLURM resources of every other stage: selection, buffer evaluation, stack, probe, whole games (--launcher
    slurm)"""
    env_ids: tuple[str, ...] = ()
    """a sweep (sweep.py): one pipeline per game in <out>/<game>, with every other flag as given, then report.py over
    <out> writes one combined table; replaces --env-id"""
    games_at_once: int = 0
    """with --env-ids (--replicates): the games' (replicates') pipelines that run at the same time (0: one with
    --launcher local, whose stages share this machine; all of them with a submitit launcher)"""


@dataclass(frozen=True)
class Stage:
    name: str
    kind: str  # train / select / eval (a stage-2 buffer) / stack / probe / whole_game
    context: int
    agent: str  # train: base / memento_pnn / memento / base_final / pnn_normal; whole_game: WHOLE_GAME_AGENTS
    seed: int | None
    deps: tuple[str, ...]


class PipelineError(ValueError):
    pass


class NoPlateauError(PipelineError):
    """--require-plateau and no base seed plateaued: the stages after the bases are left out (exit 3)."""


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


def select_name(seed: int) -> str:
    return f"c1_select_s{seed}"


def selection_path(seed: int) -> str:
    return f"selections/{train_name(1, 'base', seed)}.json"


def context_prefix(context: int) -> str:
    """Context 2's whole-game files keep their names; a later context's carry c<k>_."""
    return "" if context == 2 else f"c{context}_"


def whole_game_name(agent: str, seed: int | None, context: int = 2) -> str:
    return f"wg_{context_prefix(context)}{agent}" + ("" if seed is None else f"_s{seed}")


def whole_game_output(agent: str, seed: int | None, context: int = 2) -> str:
    return f"whole_games/{context_prefix(context)}{agent}" + ("" if seed is None else f"_s{seed}") + ".npz"


def stacked_checkpoint(agent: str, seed: int, context: int = 2) -> str:
    return f"whole_games/{context_prefix(context)}{agent}_s{seed}.pt"


def whole_games_json(context: int) -> str:
    return "whole_games.json" if context == 2 else f"whole_games_c{context}.json"


def parent_runs(context: int, agent: str, seed: int, args: Args) -> tuple[str, ...]:
    """The runs a context-k run starts from: the chosen checkpoint's (Memento-PNN; every agent at k = 2), or, from
    k = 3 on, each control's own run of context k-1 (fresh_memento: none, a fresh network)."""
    if context == 2:
        return tuple(select_name(s) for s in args.base_seeds)
    if agent == "memento_pnn":
        return chain_stages(args, context - 1)
    return () if agent == "fresh_memento" else (train_name(context - 1, agent, seed),)


def plan_stages(args: Args) -> list[Stage]:
    stages = [Stage(n, "train", 1, "base", s, ()) for n, s in zip(chain_stages(args, 1), args.base_seeds)]
    stages += [Stage(select_name(s), "select", 1, "base", s, (train_name(1, "base", s),)) for s in args.base_seeds]
    selects = tuple(select_name(s) for s in args.base_seeds)
    stages.append(Stage("c1_eval", "eval", 1, "eval", None, selects))
    agents = (("memento_pnn", "memento", "base_final", "pnn_normal", "fresh_memento") if args.baselines
              else ("memento_pnn",))
    for k in range(2, args.contexts + 1):
        for agent in agents:
            for s in args.seeds:
                # base final and pnn_normal need no buffer: they may start as soon as their checkpoint is there
                buffer = () if agent in ("base_final", "pnn_normal") else (f"c{k - 1}_eval",)
                stages.append(Stage(train_name(k, agent, s), "train", k, agent, s,
                                    (*parent_runs(k, agent, s, args), *buffer)))
        stages.append(Stage(f"c{k}_eval", "eval", k, "eval", None, (*chain_stages(args, k), f"c{k - 1}_eval")))
    if args.whole_games > 0 and args.contexts >= 2:
        stages.append(Stage(whole_game_name("base_checkpoint", None), "whole_game", 2, "base_checkpoint", None,
                            selects))
    for k in range(2, args.contexts + 1) if args.whole_games > 0 else ():
        stages += whole_game_stages_of(args, k, selects)
    return stages


def whole_game_stages_of(args: Args, k: int, selects: tuple[str, ...]) -> list[Stage]:
    """Context k's whole games from the real start: each agent's final checkpoint; the stacked controls play the
    columns of contexts 1..k by the same score switch as Memento-PNN (the learned selector: context 2 only)."""
    stages = []
    for s in args.seeds:
        pnn = train_name(k, "memento_pnn", s)
        if args.baselines:
            for agent in ("base_final", "memento", "pnn_normal"):
                stages.append(Stage(whole_game_name(agent, s, k), "whole_game", k, agent, s, (train_name(k, agent, s),)))
            for agent, top in STACKED_AGENTS.items():
                stack = f"stack_{context_prefix(k)}{agent}_s{s}"
                tops = tuple(train_name(j, top, s) for j in range(2, k + 1))
                stages.append(Stage(stack, "stack", k, agent, s, (*selects, *tops)))
                stages.append(Stage(whole_game_name(agent, s, k), "whole_game", k, agent, s, (stack, f"c{k - 1}_eval")))
        stages.append(Stage(whole_game_name("memento_pnn_score", s, k), "whole_game", k, "memento_pnn_score", s,
                            (pnn, f"c{k - 1}_eval")))
        if k == 2:
            stages.append(Stage(f"probe_s{s}", "probe", 2, "memento_pnn_learned", s, (pnn, "c1_eval")))
            stages.append(Stage(whole_game_name("memento_pnn_learned", s), "whole_game", 2, "memento_pnn_learned", s,
                                (f"probe_s{s}",)))
    return stages


def code_record() -> dict:
    """The code this invocation runs: git commit, whether the tree differs from it, each stage script's sha256."""
    def git(*cmd: str) -> str | None:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "dirty": None if status is None else bool(status),
            "scripts": {f: sha256(ROOT / f) for f in CODE_FILES if (ROOT / f).is_file()}}


def seeds_in_use(args: Args) -> dict[str, int]:
    """Every evaluation seed of the pipeline by its use; the whole-game seed must be none of the others."""
    used = {"--buffer-seed": args.buffer_seed, "--select-seed": args.select_seed}
    for k in range(args.contexts):
        used[f"--probe-seed (+ {1000 * k}: its context {k + 1} games)"] = args.probe_seed + 1000 * k
    return used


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
    for flag in ("train_args", "context_train_args", "eval_args", "probe_args"):
        try:
            shlex.split(getattr(args, flag))
        except ValueError as e:
            raise PipelineError(f"--{flag.replace('_', '-')} {getattr(args, flag)!r}: not shell syntax ({e})")
    for flag in ("eval_args", "probe_args"):
        if "--seed" in shlex.split(getattr(args, flag)):
            raise PipelineError(f"--{flag.replace('_', '-')} sets --seed: the pipeline sets each evaluation's seed, "
                                f"expected --buffer-seed, --select-seed, --whole-game-seed or --probe-seed instead")
    if args.context_budget_multiple < 0:
        raise PipelineError(f"--context-budget-multiple {args.context_budget_multiple}: expected >= 0 (0: "
                            f"--context-timesteps)")
    if args.select_episodes < 1 or args.whole_games < 0:
        raise PipelineError(f"--select-episodes {args.select_episodes} / --whole-games {args.whole_games}: expected "
                            f">= 1 / >= 0")
    for what, seed in seeds_in_use(args).items():
        if seed == args.whole_game_seed:
            raise PipelineError(f"--whole-game-seed {args.whole_game_seed}: is also {what}, expected a seed disjoint "
                                f"from every stage-2, selection and probe seed")
    if args.buffer_seed == args.select_seed:
        raise PipelineError(f"--select-seed {args.select_seed}: is also --buffer-seed, expected another seed (the "
                            f"selection games must not be the buffer's)")
    for flag, res, most_gpus in (("--slurm-train", args.slurm_train, None), ("--slurm-eval", args.slurm_eval, 1)):
        problem = stage_jobs.check_resources(flag, res, most_gpus)
        if problem is not None:
            raise PipelineError(problem)
    if args.launcher == "slurm" and not args.dry_run:
        missing = [c for c in ("sbatch", "srun", "sacct", "scancel") if shutil.which(c) is None]
        if missing:
            raise PipelineError(f"--launcher slurm: {', '.join(missing)} not found on PATH, expected a SLURM login "
                                f"node (--dry-run prints the jobs; --launcher submitit-local runs them here)")
    if args.games_at_once < 0:
        raise PipelineError(f"--games-at-once {args.games_at_once}: expected >= 0")
    if len(set(args.env_ids)) != len(args.env_ids) or not all(args.env_ids):
        raise PipelineError(f"--env-ids {' '.join(args.env_ids)}: expected distinct, non-empty game ids")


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
        """Context 1: the base seed whose selected checkpoint has the highest mean over the independent selection
        games; k >= 2: the Memento-PNN seed whose best.pt has the best smoothed score (ties: the earlier seed)."""
        names = chain_stages(self.args, context)
        gate = [select_name(s) for s in self.args.base_seeds] if context == 1 else names
        if not all(self.rec(n)["status"] == "done" for n in gate):
            if not self.dry_run:
                raise PipelineError(f"best seed of context {context} asked before its runs finished")
            self.assumed[f"c{context}"] = names[0]
            return names[0]  # dry run: the first seed stands in (documented in --help and the output)
        if context == 1:
            chosen = {n: json.loads((self.out / selection_path(s)).read_text())
                      for n, s in zip(names, self.args.base_seeds)}
            plateaus = {n: read_train_state(self.out / "runs" / n / "latest.pt")["train_state"].get("plateau_step")
                        for n in names}
            left_out = [n for n in names if self.args.require_plateau and plateaus[n] is None]
            if len(left_out) == len(names):
                self.record["selections"]["c1"] = {"rule": "no base seed plateaued (--require-plateau)",
                                                   "plateau_steps": plateaus, "left_out": left_out}
                raise NoPlateauError(f"no base seed plateaued within --base-timesteps {self.args.base_timesteps:,} "
                                     f"({', '.join(left_out)}): left out (--require-plateau)")
            names = tuple(n for n in names if n not in left_out)
            best = max(names, key=lambda n: (chosen[n]["chosen_mean"], -names.index(n)))
            self.record["selections"]["c1"] = {
                "rule": f"highest mean over {self.args.select_episodes} independent epsilon-greedy games (seed "
                        f"{self.args.select_seed}) of each seed's candidate checkpoints; ties to the earlier seed",
                "selected": {n: {"checkpoint": c["chosen"], "mean": c["chosen_mean"], "ci95": c["chosen_ci95"],
                                 "n_games": self.args.select_episodes} for n, c in chosen.items()},
                "plateau_steps": plateaus, "left_out": left_out,
                "chosen": best, "checkpoint": chosen[best]["chosen"],
                "checkpoint_agent_steps": read_train_state(self.out / chosen[best]["chosen"])["global_step"]}
            return best
        scores = {n: read_train_state(self.out / "runs" / n / "best.pt")["train_state"]["best_score"] for n in names}
        best = max(names, key=lambda n: (scores[n], -names.index(n)))
        self.record["selections"][f"c{context}"] = {"rule": "highest train_state.best_score of best.pt, ties to "
                                                            "the earlier seed", "best_scores": scores, "chosen": best,
                                                    "checkpoint": f"runs/{best}/latest.pt"}
        return best

    def checkpoint_of(self, context: int) -> str:
        """The checkpoint context+1 starts from: context 1's selected candidate; from context 2 on, the last
        checkpoint of the chosen Memento-PNN seed (Sec. 4.2.2: "continuing from the last checkpoint of the previous
        one"), the one its whole games and its buffer come from."""
        best = self.best_of(context)
        if context == 1 and not self.dry_run:
            return self.record["selections"]["c1"]["checkpoint"]
        return f"runs/{best}/best.pt" if context == 1 else f"runs/{best}/latest.pt"

    def context_budget(self) -> str:
        """--total-timesteps of every run of context k >= 2: --context-timesteps, or --context-budget-multiple x the
        base checkpoint's agent steps (all compared agents of a context get the same budget)."""
        if self.args.context_budget_multiple <= 0:
            return str(self.args.context_timesteps)
        checkpoint = self.out / self.checkpoint_of(1)
        if self.dry_run and not checkpoint.is_file():
            return f"<{self.args.context_budget_multiple:g} x the agent steps of {self.checkpoint_of(1)}>"
        return str(int(round(self.args.context_budget_multiple * read_train_state(checkpoint)["global_step"])))

    def with_threads(self, cmd: list[str], extra: str) -> list[str]:
        # several stages at once share the cores: each gets its share of torch threads unless the user set them
        if self.threads is not None and "--torch-threads" not in shlex.split(extra):
            cmd = cmd + ["--torch-threads", str(self.threads)]
        return cmd + shlex.split(extra)

    def fresh_command(self, stage: Stage) -> list[str]:
        a = self.args
        if stage.kind == "eval":
            cmd = [self.python, str(EVALUATOR), "--checkpoint", self.checkpoint_of(stage.context),
                   "--num-episodes", str(a.eval_episodes), "--seed", str(a.buffer_seed),
                   "--output", buffer_path(stage.context)]
            if stage.context >= 2:  # Sec. 4.2.2: column k is evaluated from the states where column k-1 stopped
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            return self.with_threads(cmd, a.eval_args)
        if stage.kind == "select":
            cmd = [self.python, str(SELECTOR), "--run", f"runs/{train_name(1, 'base', stage.seed)}",
                   "--episodes", str(a.select_episodes), "--seed", str(a.select_seed),
                   "--output", selection_path(stage.seed)]
            given = shlex.split(a.eval_args)  # of the evaluator's flags, the selection takes these two
            picked = [x for i, f in enumerate(given[:-1]) if f in ("--num-envs", "--torch-threads")
                      for x in (f, given[i + 1])]
            return self.with_threads(cmd, shlex.join(picked))
        if stage.kind == "stack":  # C's column, then the control's final column of each context 2..k
            tops = [f"runs/{train_name(j, STACKED_AGENTS[stage.agent], stage.seed)}/latest.pt"
                    for j in range(2, stage.context + 1)]
            return [self.python, str(PNN_TOOL), "--stack", self.checkpoint_of(1), *tops,
                    "--output", stacked_checkpoint(stage.agent, stage.seed, stage.context)]
        if stage.kind == "probe":
            return self.with_threads([self.python, str(PROBE), "--checkpoint",
                                      f"runs/{train_name(2, 'memento_pnn', stage.seed)}/latest.pt",
                                      "--output", f"whole_games/probe_s{stage.seed}.pt", "--seed", str(a.probe_seed)],
                                     a.probe_args)
        if stage.kind == "whole_game":
            return self.with_threads([self.python, str(EVALUATOR), *self.whole_game_flags(stage),
                                      "--num-episodes", str(a.whole_games), "--seed", str(a.whole_game_seed),
                                      "--output", whole_game_output(stage.agent, stage.seed, stage.context)],
                                     a.eval_args)
        cmd = [self.python, str(TRAINER), "--env-id", a.env_id, "--seed", str(stage.seed), "--run-name", stage.name]
        if stage.agent == "base":
            cmd += ["--total-timesteps", str(a.base_timesteps), "--stop-on-plateau"]
        elif stage.agent == "fresh_memento":  # a fresh network on the same Memento env: no checkpoint, no laterals
            cmd += ["--memento-buffer", buffer_path(stage.context - 1), "--total-timesteps", self.context_budget()]
        else:
            # context 2: every agent starts from C; later, Memento-PNN from its chain, each control from its own run
            start = (self.checkpoint_of(stage.context - 1) if stage.context == 2 or stage.agent == "memento_pnn"
                     else f"runs/{train_name(stage.context - 1, stage.agent, stage.seed)}/latest.pt")
            cmd += ["--init-checkpoint", start, "--total-timesteps", self.context_budget()]
            if stage.agent in ("memento_pnn", "memento"):
                cmd += ["--memento-buffer", buffer_path(stage.context - 1)]
            if stage.agent == "memento" and stage.context >= 3:  # Memento-PNN's states, not its own plateaus
                cmd += ["--allow-foreign-buffer"]
            if stage.agent == "memento":
                cmd += ["--no-add-column"]
            if stage.agent == "pnn_normal":
                cmd += ["--add-column"]
        if self.wandb_flags:
            cmd += ["--wandb-group", self.record["wandb_group"] or self.out.name,
                    "--wandb-job-type", f"c{stage.context}_{stage.agent}"]
        extra = a.train_args if stage.agent == "base" else f"{a.train_args} {a.context_train_args}".strip()
        return self.with_threads(cmd, extra)

    def whole_game_flags(self, stage: Stage) -> list[str]:
        """The checkpoint and column policy of one whole-game agent (final checkpoints: latest.pt)."""
        agent, s, k = stage.agent, stage.seed, stage.context
        if agent == "base_checkpoint":
            return ["--checkpoint", self.checkpoint_of(1)]
        if agent in ("base_final", "memento"):
            return ["--checkpoint", f"runs/{train_name(k, agent, s)}/latest.pt"]
        if agent == "pnn_normal":  # its newest column, trained on the normal game
            return ["--checkpoint", f"runs/{train_name(k, agent, s)}/latest.pt", "--column", str(k)]
        if agent in STACKED_AGENTS:
            return ["--checkpoint", stacked_checkpoint(agent, s, k), "--policy", "score"]
        checkpoint = ["--checkpoint", f"runs/{train_name(k, 'memento_pnn', s)}/latest.pt"]
        if agent == "memento_pnn_score":
            return [*checkpoint, "--policy", "score"]
        return [*checkpoint, "--policy", "learned", "--selector", f"whole_games/probe_s{s}.pt"]

    def inputs_of(self, cmd: list[str]) -> dict[str, str]:
        paths = [cmd[i + 1] for i, f in enumerate(cmd[:-1]) if f in ("--init-checkpoint", "--memento-buffer",
                                                                      "--checkpoint", "--selector")]
        if "--stack" in cmd:
            paths += cmd[cmd.index("--stack") + 1:cmd.index("--output")]
        if "--run" in cmd:  # a selection reads every checkpoint of the run
            run = self.out / cmd[cmd.index("--run") + 1]
            paths += [str(f.relative_to(self.out)) for f in [run / "best.pt", run / "latest.pt",
                                                              *sorted((run / "candidates").glob("*.pt"))]
                      if f.is_file()]
        return {p: sha256(self.out / p) for p in paths}

    def outputs_of(self, stage: Stage) -> list[str]:
        if stage.kind == "eval":
            return [buffer_path(stage.context), buffer_path(stage.context).replace(".npz", ".summary.json")]
        if stage.kind == "select":
            return [selection_path(stage.seed)]
        if stage.kind == "stack":
            return [stacked_checkpoint(stage.agent, stage.seed, stage.context)]
        if stage.kind == "probe":
            return [f"whole_games/probe_s{stage.seed}.pt"]
        if stage.kind == "whole_game":
            out = whole_game_output(stage.agent, stage.seed, stage.context)
            return [out, out.replace(".npz", ".summary.json")]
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
            problem = self.files_match(r.get("inputs", {}))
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

    def planned_steps_line(self) -> str:
        """The size of what is left to train, before it starts: agent steps, and hours at this VM's measured rates."""
        left = [st for st in self.stages if st.kind == "train" and self.rec(st.name)["status"] != "done"]
        a = self.args
        context = (a.context_budget_multiple * a.base_timesteps if a.context_budget_multiple > 0
                   else a.context_timesteps)  # a multiple of the checkpoint's steps: at most of the base's cap
        steps = sum(a.base_timesteps if st.agent == "base" else context for st in left)
        from memento_env import is_atari_id

        rate = 300 if is_atari_id(a.env_id) else 6000  # column-1 SPS of one trainer here (benchmarks/README.md)
        return (f"planned: at most {steps:,.0f} agent steps in {len(left)} training stage(s) left (bases stop at "
                f"their plateau); at this 2-core VM's column-1 rate (~{rate:,} SPS per trainer, 2026-12-20) about "
                f"{steps / rate / 3600:,.1f} trainer-hours, more for later columns (Ctrl-C stops; a rerun continues)")

    # ---- dry run
    def dry(self) -> None:
        print(f"# dry run: {len(self.stages)} stages, cwd of every command = {self.out}", flush=True)
        for stage in self.stages:
            action, cmd = self.decide(stage)
            self.print_command(stage, "would skip (done)" if action == "skip" else f"would {action}", cmd)
            if self.args.launcher == "slurm" and action != "skip":
                self.print_job_plan(stage, cmd)
        if self.assumed:
            print("# paths of stages after a best-seed choice assume the first seed of that context: "
                  + ", ".join(f"{c}: {n}" for c, n in self.assumed.items()) + " (chosen after the runs: context 1 by "
                  "the selection games' mean, later contexts by best_score in best.pt)", flush=True)

    # ---- real run
    def run(self) -> int:
        if self.args.launcher != "local":
            return self.run_jobs()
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
        print(self.planned_steps_line(), flush=True)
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
        return self.summary(actions, bool(interrupts))

    # ---- the stages as submitit jobs (--launcher submitit-local / slurm)
    def resources_of(self, stage: Stage) -> stage_jobs.Resources:
        return self.args.slurm_train if stage.kind == "train" else self.args.slurm_eval

    def job_command(self, stage: Stage, cmd: list[str]) -> list[str]:
        """What the job runs: the stage's command, under torchrun for a training job on several GPUs."""
        gpus = self.args.slurm_train.gpus
        if self.args.launcher == "slurm" and stage.kind == "train" and gpus > 1:
            return [*stage_jobs.torchrun_command(cmd[0], gpus), *cmd[1:]]
        return cmd

    def job_name(self, stage: Stage) -> str:
        return f"{self.args.env_id.replace('/', '_')}:{stage.name}"

    def describe_resources(self, stage: Stage) -> str:
        res = self.resources_of(stage)
        return (f"partition {res.partition or '(default)'}, account {res.account or '(default)'}, "
                f"{res.time_min} min, {res.cpus} CPUs, {res.gpus} GPUs, mem {res.mem or '(default)'}")

    def print_job_plan(self, stage: Stage, cmd: list[str]) -> None:
        """--dry-run with --launcher slurm: the job's resources as sbatch flags, and its command if it differs."""
        flags = stage_jobs.sbatch_flags(self.resources_of(stage), self.job_name(stage), self.out / "submitit")
        print(f"    [{stage.name}] slurm {stage.kind} job: {self.describe_resources(stage)}; sbatch {' '.join(flags)}",
              flush=True)
        job = self.job_command(stage, cmd)
        if job != cmd:
            print(f"    [{stage.name}] job command: cd {shlex.quote(str(self.out))} && {shlex.join(job)}", flush=True)

    def submit_job(self, stage: Stage, actions: dict[str, str]) -> dict | None:
        prepared = self.prepare(stage, actions)
        if prepared is None:
            return None
        action, cmd = prepared
        r = self.rec(stage.name)
        if stage.kind == "train":  # where this attempt starts: a stop by the scheduler resubmits it if it got further
            latest = self.out / "runs" / stage.name / "latest.pt"
            r["attempts"][-1]["start_step"] = read_train_state(latest)["global_step"] if action == "resume" else 0
        job_cmd = self.job_command(stage, cmd)
        log = self.out / r["log"]
        with open(log, "a") as f:
            f.write(f"# {now()} {action} as a {self.args.launcher} job: cd {shlex.quote(str(self.out))} && "
                    f"{shlex.join(job_cmd)}\n")
        offset = log.stat().st_size  # the driver echoes the log from here: the job's own lines
        try:
            job = stage_jobs.submit(self.args.launcher, self.out.resolve() / "submitit", self.resources_of(stage),
                                    self.job_name(stage), job_cmd, self.out.resolve(), log.resolve())
        except Exception as e:  # sbatch refused it (a partition or account that does not exist, a full queue)
            actions[stage.name] = "failed"
            self.finish_record(stage, "failed", f"the job was not submitted: {' '.join(str(e).split())[:500]}")
            return None
        rel = lambda p: str(Path(p).resolve().relative_to(self.out.resolve()))  # noqa: E731
        r["job"] = {"launcher": self.args.launcher, "id": job.job_id, "state": job.state(),
                    "name": self.job_name(stage), "command": shlex.join(job_cmd), "stdout": rel(job.stdout),
                    "stderr": rel(job.stderr), "submitted_at": now(),
                    "resources": dataclasses.asdict(self.resources_of(stage)) if self.args.launcher == "slurm"
                    else None}
        r["attempts"][-1]["job_id"] = job.job_id
        self.save()
        where = f" ({self.describe_resources(stage)})" if self.args.launcher == "slurm" else ""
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
        job, r = run["job"], self.rec(stage.name)
        o = job.outcome()
        wall_s = time.time() - run["t0"]
        r["job"]["state"] = o.state
        r["attempts"][-1].update({"job_state": o.state, "signals": o.signals})
        logs = f"see {r['log']} and {r['job']['stderr']}"
        if not interrupted and o.scheduler_stopped() and stage.kind == "train" and not training_finished(
                self.out / "runs" / stage.name):
            latest = self.out / "runs" / stage.name / "latest.pt"
            step = read_train_state(latest)["global_step"] if latest.is_file() else 0
            if step > r["attempts"][-1].get("start_step", 0):  # it got further: resubmit it, it resumes there
                r["wall_s"] = round(r["wall_s"] + wall_s, 3)
                r["attempts"][-1].update({"returncode": o.returncode, "wall_s": round(wall_s, 3)})
                actions.pop(stage.name, None)
                why = ", ".join(o.signals) or o.state
                return self.finish_record(stage, "pending", f"job {job.job_id} was stopped by the scheduler ({why}: "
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
        self.finish(stage, o.returncode, wall_s, interrupted, failure=failure)

    def run_jobs(self) -> int:
        """run() with every stage a submitit job: the same order, records and checks. A job that the last invocation
        left running (its pipeline was killed) is waited for, not started again; Ctrl-C stops every job once (the
        trainer writes latest.pt), a second Ctrl-C aborts them."""
        launcher = self.args.launcher
        self.out.mkdir(parents=True, exist_ok=True)
        for folder in ("logs", "buffers", "submitit"):
            (self.out / folder).mkdir(exist_ok=True)
        print(f"pipeline {self.out}: {len(self.stages)} stages, {self.args.parallel} {launcher} job(s) at a time"
              + ("" if self.wandb_flags else " (the trainer has no --wandb-group: runs are not grouped in wandb)"),
              flush=True)
        running: dict[str, dict] = {}
        actions: dict[str, str] = {}
        for s in self.stages:
            r = self.rec(s.name)
            job = r.get("job") or {}
            if r["status"] == "running" and job.get("launcher") == launcher:
                found = stage_jobs.find_job(launcher, self.out.resolve() / "submitit", job["id"])
                log = self.out / r["log"]
                running[s.name] = {"job": found, "t0": time.time(), "log": log,
                                   "offset": log.stat().st_size if log.is_file() else 0}
                actions[s.name] = "resume" if r["attempts"] and r["attempts"][-1]["action"] == "resume" else "start"
                print(f"==> [{s.name}] job {job['id']} of the last invocation ({found.state()}): waiting for it",
                      flush=True)
            elif r["status"] in ("running", "failed", "left_out"):
                r["status"] = "pending"
        self.save()
        actions.update(self.check_done_stages())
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
                while not interrupts and (stage := self.ready_stage(running, actions)) is not None:
                    started = self.submit_job(stage, actions)
                    if started is not None:
                        running[stage.name] = started
                        break  # re-check the signal and the slots before the next submission
                if not running:
                    break
                for name, run in list(running.items()):
                    self.echo_log(name, run)
                    r = self.rec(name)
                    if not run["job"].running():
                        self.echo_log(name, run, final=True)
                        del running[name]
                        self.finish_job(self.by_name[name], run, bool(interrupts), actions)
                    elif r["job"]["state"] != (state := run["job"].state()):
                        r["job"]["state"] = state
                        self.save()
                stage_jobs.wait_a_little(poll_s, lambda: stops_sent < len(interrupts))
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if running:  # only after an error in this process: the jobs go on, and a rerun waits for them
                still = ", ".join(f"{n} (job {run['job'].job_id})" for n, run in running.items())
                print(f"warning: jobs still running: {still}; rerun the same command to wait for them",
                      file=sys.stderr, flush=True)
        return self.summary(actions, bool(interrupts))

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
            print(f"==> [{stage.name}] {e}", flush=True)
            self.finish_record(stage, "left_out", str(e))
            return None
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
        elif returncode == 0 and all((self.out / o).is_file() for o in self.outputs_of(stage)):
            return self.finish_record(stage, "done")
        if interrupted:
            return self.finish_record(stage, "pending", f"interrupted (exit {returncode}); a rerun "
                                                        + ("resumes it" if stage.kind == "train" else "restarts it"))
        self.finish_record(stage, "failed", failure or f"exit code {returncode}, see {r['log']}")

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

    def whole_game_stages(self) -> list[Stage]:
        return [s for s in self.stages if s.kind == "whole_game"]

    def write_whole_games(self, context: int = 2) -> Path:
        """whole_games.json (context 2; whole_games_c<k>.json for k >= 3): every whole-game agent's per-game scores
        by seed, with the checkpoints' sha256 and the seeds that keep the test games apart from the buffer, selection
        and probe games (report.py and replicates.py read it)."""
        from memento_env import MementoBuffer

        agents: dict[str, dict] = {}
        stages = [s for s in self.whole_game_stages() if s.context == context]
        for stage in stages:
            out = whole_game_output(stage.agent, stage.seed, stage.context)
            prov = MementoBuffer.load(self.out / out).metadata["provenance"]
            seed = str(stage.seed if stage.seed is not None else self.best_seed_of_base())
            entry = agents.setdefault(stage.agent, {"seeds": {}, "checkpoints": {}, "column_shares": {},
                                                    "command": {}})
            entry["seeds"][seed] = [float(x) for x in prov["episodes"]["score"]]
            entry["checkpoints"][seed] = prov["checkpoint_sha256"]
            entry["command"][seed] = self.rec(stage.name).get("command")
            steps = np.asarray(prov["episodes"].get("column_steps") or [], float)
            if steps.size:
                entry["column_shares"][seed] = (steps.sum(0) / max(steps.sum(), 1.0)).tolist()
        ordered = {a: agents[a] for a in WHOLE_GAME_AGENTS if a in agents}
        data = {"env_id": self.args.env_id, "eval_seed": self.args.whole_game_seed,
                "buffer_seeds": [self.args.buffer_seed], "select_seed": self.args.select_seed,
                "probe_game_seeds": self.record["seeds"]["probe_games"], "games_per_seed": self.args.whole_games,
                "commit": self.code["commit"], "dirty": self.code["dirty"],
                "stage_commits": sorted({str(self.rec(s.name).get("code", {}).get("commit"))
                                         for s in stages}), "context": context,
                "base_checkpoint": self.record["selections"].get("c1", {}).get("checkpoint"), "agents": ordered}
        path = self.out / whole_games_json(context)
        write_json_atomic(path, data)
        return path

    def best_seed_of_base(self) -> int:
        chosen = self.record["selections"]["c1"]["chosen"]
        return int(chosen.rsplit("_s", 1)[1])

    def summary(self, actions: dict[str, str], interrupted: bool) -> int:
        counts: dict[str, list[str]] = {}
        for s in self.stages:
            status, action = self.rec(s.name)["status"], actions.get(s.name)
            label = ("skipped (done before)" if action == "skip" else
                     "recorded (had finished)" if action == "recorded" else
                     f"{'resumed' if action == 'resume' else 'ran'}, done" if status == "done" else
                     "failed" if status == "failed" else
                     "left out (no plateaued base, --require-plateau)" if status == "left_out" else
                     "interrupted" if action else "not started")
            counts.setdefault(label, []).append(s.name)
        print("\nsummary:", flush=True)
        for label, names in counts.items():
            print(f"  {label}: {', '.join(names)}", flush=True)
        for c, sel in self.record["selections"].items():
            k = int(c[1:])
            if k >= self.args.contexts:  # the last context's pick starts nothing (a longer rerun would use it)
                continue
            if k == 1 and "selected" not in sel:  # --require-plateau left every base out
                print(f"  no checkpoint for context 2: {sel['rule']}", flush=True)
                continue
            if k == 1:
                pick = sel["selected"][sel["chosen"]]
                why = (f"mean {pick['mean']:.2f} [{pick['ci95'][0]:.2f}, {pick['ci95'][1]:.2f}] over "
                       f"{pick['n_games']} selection games; optimistic as the max over candidates and seeds")
            else:
                why = f"its Memento-PNN best_score {sel['best_scores'][sel['chosen']]:.2f}, a training-curve maximum"
            print(f"  checkpoint that context {k + 1} starts from: {sel['checkpoint']} ({why})", flush=True)
        print(f"  pipeline.json: {self.out / 'pipeline.json'}", flush=True)
        if interrupted:
            print(f"interrupted: rerun the same command (with --out {self.out}) to continue", flush=True)
            return 130
        if any(self.rec(s.name)["status"] == "failed" for s in self.stages):
            print(f"failed stages: see {self.out / 'logs'}; rerun the same command (with --out {self.out}) after "
                  f"fixing them", flush=True)
            return 1
        if any(self.rec(s.name)["status"] == "left_out" for s in self.stages):
            print(f"no base seed plateaued within --base-timesteps {self.args.base_timesteps:,}: the stages after "
                  f"the bases were left out (--require-plateau; exit 3)", flush=True)
            return 3
        for k in sorted({s.context for s in self.whole_game_stages()}):
            print(f"  whole games of context {k}: {self.write_whole_games(k)}", flush=True)
        if self.args.report:
            result = subprocess.run([self.python, str(REPORT), str(self.out)])
            if result.returncode != 0:
                print("warning: report.py failed", file=sys.stderr, flush=True)
            elif (self.out / "headline.json").is_file():
                self.print_headline()
        return 0

    def print_headline(self) -> None:
        """The answer, after the paths: each agent's whole-game mean with its CI, Memento-PNN's paired differences
        against the controls, the best agent, the wall time, and what a budget of this size can show."""
        source = json.loads((self.out / "headline.json").read_text())["sources"][0]
        agents = source["agents"]
        print("\nheadline (whole games from the real start, mean [95% CI], every seed on the same games):", flush=True)
        for name, a in agents.items():
            low, high = a["mean"]["ci95"]
            print(f"  {name:22s} {a['mean']['value']:7.2f} [{low:.2f}, {high:.2f}]  ({a['n_seeds']} seed(s) x "
                  f"{a['n_games'] // max(a['n_seeds'], 1)} games)", flush=True)
        for d in (source.get("paired_differences") or {}).values():
            if d is not None:
                print(f"  {d['x']} - {d['y']}: {d['value']:+.2f} [{d['ci95'][0]:+.2f}, {d['ci95'][1]:+.2f}] (paired, "
                      f"{d['n_seeds']} seed(s))", flush=True)
        best = max(agents, key=lambda n: agents[n]["mean"]["value"])
        wall = sum(self.rec(s.name).get("wall_s", 0.0) for s in self.stages)
        print(f"  best agent: {best}; stage wall time {wall / 60:.1f} min in all", flush=True)
        c1 = self.record["selections"].get("c1", {})
        steps = c1.get("checkpoint_agent_steps") or read_train_state(self.out / c1["checkpoint"])["global_step"]
        argv = self.rec(train_name(2, "memento_pnn", self.args.seeds[0])).get("argv") or []
        budget = int(argv[argv.index("--total-timesteps") + 1]) if "--total-timesteps" in argv else None
        ratio = budget / steps if budget and steps else None
        plateaued = (c1.get("plateau_steps") or {}).get(c1.get("chosen")) is not None  # the base the agents start from
        base = "plateaued" if plateaued else "did not plateau"
        if ratio is None or ratio < 0.6 or not plateaued:
            print(f"  what this can show: the compared agents trained {ratio or 0:.2f}x the base checkpoint's agent "
                  f"steps (the thesis: 0.6x-2.8x) from a base that {base}; at such a budget the numbers test the "
                  f"machinery, not the thesis's claim (a Memento-PNN below its controls is expected here, not a "
                  f"broken install); docs/results.md has the experiments", flush=True)
        else:
            print(f"  what this can show: compared agents at {ratio:.2f}x the plateaued base's steps, "
                  f"{len(self.args.seeds)} seed(s) from one base (base variance is in no CI: pipeline.py --replicates "
                  f"makes the bases the replicates)", flush=True)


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
        raise PipelineError(f"{path}: field 'args.env_id' is {recorded_env}, expected {env_id} (--env-id): this folder "
                            f"holds a {recorded_env} pipeline; continue it with --env-id {recorded_env} (its full "
                            f"command is in {out / 'logs'}), or pick a new --out for {env_id}")
    return record


def check_stage_flags(args: Args) -> None:
    """The game id and every stage's extra flags parse, before anything is written (a typo fails here, not after a
    folder and a trainer were started)."""
    import memento_env

    try:
        memento_env.env_info_for(args.env_id)
    except ValueError as e:
        raise PipelineError(f"--env-id {args.env_id}: {' '.join(str(e).split())}") from None
    import column_selector
    import evaluate_memento_buffer
    import ppo_pnn_memento

    checks = (("--train-args", args.train_args, "ppo_pnn_memento", ppo_pnn_memento.parse_args),
              ("--context-train-args", args.context_train_args, "ppo_pnn_memento", ppo_pnn_memento.parse_args),
              ("--eval-args", args.eval_args, "evaluate_memento_buffer", evaluate_memento_buffer.parse_args),
              ("--probe-args", args.probe_args, "column_selector",
               lambda a: tyro.cli(column_selector.Args, args=["--checkpoint", "x.pt", "--output", "x.pt", *a])))
    for flag, extra, script, parse in checks:
        if not extra:
            continue
        try:
            with open(os.devnull, "w") as null, contextlib.redirect_stderr(null), contextlib.redirect_stdout(null):
                parse(shlex.split(extra))
        except SystemExit:
            raise PipelineError(f"{flag} {extra!r}: not flags of {script}.py (run `python {script}.py --help`)") from None
    gpus = args.slurm_train.gpus
    if args.launcher == "slurm" and gpus > 1:  # torchrun ranks: the trainer's own split rule (README: torchrun)
        with open(os.devnull, "w") as null, contextlib.redirect_stderr(null), contextlib.redirect_stdout(null):
            t = ppo_pnn_memento.parse_args(shlex.split(args.train_args))
        if t.num_envs % gpus or (t.num_envs // gpus * t.num_steps) % t.num_minibatches:
            raise PipelineError(f"--slurm-train.gpus {gpus}: each training job runs {gpus} torchrun ranks, so "
                                f"--num-envs {t.num_envs} must divide by {gpus} and each rank's batch of "
                                f"{t.num_envs // gpus} envs x {t.num_steps} steps by --num-minibatches "
                                f"{t.num_minibatches} (set them in --train-args)")


EXTRA_FLAG_OPTIONS = ("--train-args", "--context-train-args", "--eval-args", "--probe-args")


def check_flag_values(given: list[str]) -> None:
    """`--train-args '--num-envs 8'` hands tyro a value that starts with --, which it reads as a flag ("Missing
    value"): say which form works instead."""
    for flag, value in zip(given, [*given[1:], ""]):
        if flag in EXTRA_FLAG_OPTIONS and value.startswith("--"):
            raise SystemExit(f"error: {flag} {value!r}: a value that starts with -- needs the = form: "
                             f"{flag}={shlex.quote(value)}")


def main(argv: list[str] | None = None) -> int:
    given = sys.argv[1:] if argv is None else argv
    check_flag_values(given)
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        if args.env_ids and any(a == "--env-id" or a.startswith("--env-id=") for a in given):
            raise PipelineError(f"--env-id {args.env_id} with --env-ids: expected one of them (--env-ids runs one "
                                f"pipeline per game it names)")
        check_args(args)
        if args.env_ids and args.replicates:
            raise PipelineError("--replicates with --env-ids: expected one game per replicate sweep (run one "
                                "--replicates command per game)")
        if args.env_ids or args.replicates:  # several games, or bases as replicates: one pipeline each
            import sweep

            return sweep.run_sweep(args) if args.env_ids else sweep.run_replicates(args)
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
