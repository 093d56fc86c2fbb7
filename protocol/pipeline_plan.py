"""protocol/pipeline_plan.py — what pipeline.py runs, before it runs anything: its flags (Args), the stages of the
protocol and their names and files (plan_stages), the checks of the flags, and the files a pipeline keeps
(pipeline.json and its helpers). pipeline.py (one game) and sweep.py (several pipelines side by side) both build on
it; it imports neither.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from memento_env import is_atari_id
from protocol import stage_jobs

ROOT = Path(__file__).resolve().parents[1]  # the repository: the entry scripts, and the folders below it
TRAINER = ROOT / "ppo_pnn_memento.py"
EVALUATOR = ROOT / "evaluate_memento_buffer.py"
SELECTOR = ROOT / "protocol" / "select_checkpoint.py"
PROBE = ROOT / "evaluation" / "column_selector.py"
PNN_TOOL = ROOT / "pnn.py"
REPORT = ROOT / "report.py"
FORMAT_VERSION = 1
# the code a stage runs: pipeline.json records each file's sha256 (with the git commit) beside its results
CODE_FILES = ("pipeline.py", "ppo_pnn_memento.py", "evaluate_memento_buffer.py", "memento_env.py", "pnn.py",
              "report.py", "replicates.py", "protocol/select_checkpoint.py", "evaluation/column_selector.py",
              "evaluation/buffer_summary.py", "games/atari_env.py", "games/minatar_env.py", "games/gym_env.py",
              "games/game_backends.py", "training/ranks.py", "training/plateau.py", "training/run_bookkeeping.py",
              "reporting/stats.py", "reporting/whole_games_report.py", "protocol/stage_jobs.py", "protocol/sweep.py",
              "protocol/pipeline_plan.py", "protocol/pipeline_commands.py", "protocol/pipeline_jobs.py",
              "protocol/pipeline_summary.py", "protocol/preregistration.py", "cli/sections.py")
# the agents of the whole-game test, in table order (report.py's names)
WHOLE_GAME_AGENTS = ("base_checkpoint", "base_final", "memento", "memento_score", "pnn_normal", "memento_pnn_score",
                     "memento_pnn_learned", "fresh_memento_score", "fresh_memento_wide_score",
                     "random_column_pnn_score")
# the whole-game agents that are a score-switched stack of the base checkpoint's column and a control's model
STACKED_AGENTS = {"memento_score": "memento", "fresh_memento_score": "fresh_memento",
                  "fresh_memento_wide_score": "fresh_memento_wide", "random_column_pnn_score": "random_column_pnn"}
# the trained controls of --baselines, beside Memento-PNN, in every context k >= 2 (random_column_pnn: k = 2 only)
BASELINE_AGENTS = ("memento", "base_final", "pnn_normal", "fresh_memento", "fresh_memento_wide", "random_column_pnn")
FRESH_AGENTS = ("fresh_memento", "fresh_memento_wide")  # a new network on the Memento env: no checkpoint to start from
ONLY_IN_CONTEXT_2 = ("random_column_pnn",)  # its untrained column stands in for the base: no chain to continue
# the files of a finished stage whose sha256 pipeline.json records (the next stages read them)
TRAIN_OUTPUTS = ("best.pt", "latest.pt", "metrics.jsonl", "args.json")


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """the game: an ale-py <Game>NoFrameskip-v4 id, MinAtar/<Game>-v1, or another id game_backends.py supports"""
    contexts: int = 2
    """intra-game contexts K = PNN columns to train: 1 = base agent + its buffer, 2 = Table 4.4, 3 = Table 4.5"""
    base_seeds: tuple[int, ...] = (1,)
    """seeds of the base agents (Sec. 4.2.1 trains 3-5); the checkpoint comes from the best of them"""
    seeds: tuple[int, ...] = (1,)
    """seeds of the compared agents of each context k >= 2 (Memento-PNN, and with --baselines the others)"""
    baselines: bool = False
    """also train the controls in every context k >= 2, with Memento-PNN's budget, seed and buffer: the continued
    base ("base final"), the single-column Memento agent (Table 4.4), a new column on the normal game (pnn_normal),
    a fresh network without laterals on the same Memento env (fresh_memento), the same widened to Memento-PNN's
    trainable weights (fresh_memento_wide: width), and Memento-PNN over an untrained column (random_column_pnn, k = 2
    only: what the base's learned features transfer)"""
    controls: tuple[str, ...] = BASELINE_AGENTS
    """with --baselines: the controls to train (and play in whole games), a subset of the six; every one by default"""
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
    whole_game_args: str = ""
    """flags appended after --eval-args to the whole-game test's commands only, e.g. '--repeat-action-probability
    0.25' (Atari: sticky actions, so that the test games are independent; the buffers stay the v4 env's)"""
    probe_args: str = ""
    """flags appended to every column_selector.py command (the learned selector's probe), e.g.
    '--episodes-per-context 16'"""
    out: str | None = None
    """the pipeline folder; rerun with the same --out to continue"""
    parallel: int = 1
    """run up to this many independent stages at once (the base seeds; the seeds and agents of a context); each
    stage then gets --torch-threads max(1, cpus // parallel) unless its --train-args / --eval-args set it"""
    dry_run: bool = False
    """print every stage's command (with its cwd) and run nothing; where a command depends on a best-seed choice that
    is not made yet, it shows the path of that context's first seed (and says so)"""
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
    preregistration: str | None = None
    """with --replicates: the pre-registration file (preregistration.py: the game, the base seeds in order and the
    stopping rule, the budget multiple, the primary contrasts, the test, alpha, the exclusion rule); the sweep refuses
    to start when its flags disagree with it, takes the base seeds and the stopping rule from it, and records its
    sha256 in every base's pipeline.json"""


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
    return () if agent in FRESH_AGENTS else (train_name(context - 1, agent, seed),)


def plan_stages(args: Args) -> list[Stage]:
    stages = [Stage(n, "train", 1, "base", s, ()) for n, s in zip(chain_stages(args, 1), args.base_seeds)]
    stages += [Stage(select_name(s), "select", 1, "base", s, (train_name(1, "base", s),)) for s in args.base_seeds]
    selects = tuple(select_name(s) for s in args.base_seeds)
    stages.append(Stage("c1_eval", "eval", 1, "eval", None, selects))
    agents = ("memento_pnn", *args.controls) if args.baselines else ("memento_pnn",)
    for k in range(2, args.contexts + 1):
        for agent in (a for a in agents if k == 2 or a not in ONLY_IN_CONTEXT_2):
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
            for agent in (a for a in ("base_final", "memento", "pnn_normal") if a in args.controls):
                stages.append(Stage(whole_game_name(agent, s, k), "whole_game", k, agent, s,
                                    (train_name(k, agent, s),)))
            for agent, top in STACKED_AGENTS.items():
                if (k > 2 and top in ONLY_IN_CONTEXT_2) or top not in args.controls:
                    continue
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


def plateau_note(a: Args) -> str | None:
    """A line when --require-plateau (or --replicates) cannot be met: the plateau rule's earliest plateau, at (1 +
    the checks in a row it needs) x --plateau-window-steps, lies past --base-timesteps (issue 43.1)."""
    if not (a.require_plateau or a.replicates):
        return None
    given = given_flags(a.train_args)

    def value(name: str, default: str) -> str:  # the flag's last value in --train-args (the trainer takes the last)
        at = [i for i, w in enumerate(given[:-1]) if w == name]
        return given[at[-1] + 1] if at else default
    window = int(value("--plateau-window-steps", "10000000"))
    rule = value("--plateau-rule", "patience")
    in_a_row = 2 if rule == "adjacent" else int(value("--plateau-patience-windows", "2"))
    earliest = (1 + in_a_row) * window
    if earliest <= a.base_timesteps:
        return None
    suggested = a.base_timesteps // (2 * (1 + in_a_row))  # room for the earliest plateau twice over
    return (f"note: no base can plateau within --base-timesteps {a.base_timesteps:,}: the plateau rule's earliest "
            f"plateau is at {1 + in_a_row} x --plateau-window-steps {window:,} = {earliest:,} agent steps, so every "
            f"base will be left out (--require-plateau); add --plateau-window-steps {suggested} to --train-args, or "
            f"raise --base-timesteps")


def planned_steps_line(a: Args, left: list[Stage]) -> str:
    """The size of what is left to train (`left`: the training stages not done), before it starts: agent steps,
    and hours at this VM's measured rates."""
    from memento_env import is_atari_id

    context = (a.context_budget_multiple * a.base_timesteps if a.context_budget_multiple > 0
               else a.context_timesteps)  # a multiple of the checkpoint's steps: at most of the base's cap
    steps = sum(a.base_timesteps if st.agent == "base" else context for st in left)
    rate = 300 if is_atari_id(a.env_id) else 6000  # column-1 SPS of one trainer here (benchmarks/README.md)
    seconds = steps / rate
    duration = (f"{seconds / 3600:,.1f} trainer-hours" if seconds >= 360  # "0.0 trainer-hours" says nothing
                else f"{max(1, round(seconds / 60))} trainer-minute(s)")
    return (f"planned: at most {steps:,.0f} agent steps in {len(left)} training stage(s) left (bases stop at "
            f"their plateau); at this 2-core VM's column-1 rate (~{rate:,} SPS per trainer, 2026-12-20) about "
            f"{duration}, more for later columns (Ctrl-C stops; a rerun continues)")


def seeds_in_use(args: Args) -> dict[str, int]:
    """Every evaluation seed of the pipeline by its use; the whole-game seed must be none of the others."""
    used = {"--buffer-seed": args.buffer_seed, "--select-seed": args.select_seed}
    for k in range(args.contexts):
        used[f"--probe-seed (+ {1000 * k}: its context {k + 1} games)"] = args.probe_seed + 1000 * k
    return used


def check_args(args: Args) -> None:
    if not args.env_id:
        raise PipelineError("--env-id is empty, expected a game id such as BreakoutNoFrameskip-v4")
    unknown = [c for c in args.controls if c not in BASELINE_AGENTS]
    if unknown or not args.controls or len(set(args.controls)) != len(args.controls):
        raise PipelineError(f"--controls {' '.join(args.controls)}: expected distinct names among "
                            f"{', '.join(BASELINE_AGENTS)}")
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
    for flag in ("train_args", "context_train_args", "eval_args", "whole_game_args", "probe_args"):
        try:
            shlex.split(getattr(args, flag))
        except ValueError as e:
            raise PipelineError(f"--{flag.replace('_', '-')} {getattr(args, flag)!r}: not shell syntax ({e})")
    for flag in ("eval_args", "whole_game_args", "probe_args"):
        if "--seed" in given_flags(getattr(args, flag)):
            raise PipelineError(f"--{flag.replace('_', '-')} sets --seed: the pipeline sets each evaluation's seed, "
                                f"expected --buffer-seed, --select-seed, --whole-game-seed or --probe-seed instead")
    sticky = "--repeat-action-probability"
    if sticky in given_flags(args.eval_args) + given_flags(args.whole_game_args) and not is_atari_id(args.env_id):
        raise PipelineError(f"{sticky}: {args.env_id} is not an Atari game (MinAtar's sticky actions are on in "
                            f"training and test alike), expected an Atari '<Game>NoFrameskip-v4' id")
    if sticky in given_flags(args.eval_args) and args.contexts >= 2:
        raise PipelineError(f"--eval-args sets {sticky}: the buffers of contexts >= 2 are made from Memento states, "
                            f"which keep their env's setting; expected it in --whole-game-args (the test games)")
    if args.context_budget_multiple < 0:
        raise PipelineError(f"--context-budget-multiple {args.context_budget_multiple}: expected >= 0 (0: "
                            f"--context-timesteps)")
    for flag, value, low in (("--select-episodes", args.select_episodes, 1), ("--whole-games", args.whole_games, 0),
                             ("--games-at-once", args.games_at_once, 0)):
        if value < low:
            raise PipelineError(f"{flag} {value}: expected >= {low}")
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


def files_match(out: Path, recorded: dict[str, str]) -> str | None:
    """None if every recorded file (relative to the pipeline folder `out`) exists with its sha256, else a description
    of the first that does not."""
    for p, digest in recorded.items():
        path = out / p
        if not path.is_file():
            return f"{p} is missing"
        if sha256(path) != digest:
            return f"{p} changed (sha256 differs from pipeline.json)"
    return None


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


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


def given_flags(flags: str) -> list[str]:
    """A stage-flags string (--eval-args etc.) as words, with `--flag=value` read as `--flag value`, so that the
    checks and the flags the pipeline picks see either form (the stage scripts accept both)."""
    words = shlex.split(flags)
    return [w for word in words for w in (word.split("=", 1) if word.startswith("--") and "=" in word else [word])]


def check_stage_flags(args: Args) -> None:
    """The game id and every stage's extra flags parse, before anything is written (a typo fails here, not after a
    folder and a trainer were started)."""
    from games import game_backends

    try:
        game_backends.env_info_for(args.env_id)
    except ValueError as e:
        raise PipelineError(f"--env-id {args.env_id}: {' '.join(str(e).split())}") from None
    from evaluation import column_selector
    import evaluate_memento_buffer
    import ppo_pnn_memento

    checks = (("--train-args", args.train_args, "ppo_pnn_memento", ppo_pnn_memento.parse_args),
              ("--context-train-args", args.context_train_args, "ppo_pnn_memento", ppo_pnn_memento.parse_args),
              ("--eval-args", args.eval_args, "evaluate_memento_buffer", evaluate_memento_buffer.parse_args),
              ("--whole-game-args", args.whole_game_args, "evaluate_memento_buffer",
               evaluate_memento_buffer.parse_args),
              ("--probe-args", args.probe_args, "column_selector",
               lambda a: tyro.cli(column_selector.Args, args=["--checkpoint", "x.pt", "--output", "x.pt", *a])))
    for flag, extra, script, parse in checks:
        if not extra:
            continue
        try:
            with open(os.devnull, "w") as null, contextlib.redirect_stderr(null), contextlib.redirect_stdout(null):
                parse(shlex.split(extra))
        except SystemExit:
            raise PipelineError(f"{flag} {extra!r}: not flags of {script}.py (run `python {script}.py --help`)"
                                ) from None
    gpus = args.slurm_train.gpus
    if args.launcher == "slurm" and gpus > 1:  # torchrun ranks: the trainer's own split rule (README: torchrun)
        with open(os.devnull, "w") as null, contextlib.redirect_stderr(null), contextlib.redirect_stdout(null):
            t = ppo_pnn_memento.parse_args(shlex.split(args.train_args))
        if t.num_envs % gpus or (t.num_envs // gpus * t.num_steps) % t.num_minibatches:
            raise PipelineError(f"--slurm-train.gpus {gpus}: each training job runs {gpus} torchrun ranks, so "
                                f"--num-envs {t.num_envs} must divide by {gpus} and each rank's batch of "
                                f"{t.num_envs // gpus} envs x {t.num_steps} steps by --num-minibatches "
                                f"{t.num_minibatches} (set them in --train-args)")


EXTRA_FLAG_OPTIONS = ("--train-args", "--context-train-args", "--eval-args", "--whole-game-args", "--probe-args")


def check_flag_values(given: list[str]) -> None:
    """`--train-args '--num-envs 8'` hands tyro a value that starts with --, which it reads as a flag ("Missing
    value"): say which form works instead."""
    for flag, value in zip(given, [*given[1:], ""]):
        if flag in EXTRA_FLAG_OPTIONS and value.startswith("--"):
            raise SystemExit(f"error: {flag} {value!r}: a value that starts with -- needs the = form: "
                             f"{flag}={shlex.quote(value)}")


# the first field of each section of Args -> its --help group and title; what an unset flag does; metavars
HELP_SECTIONS = {"env_id": ("protocol", "The protocol (Sec. 3.3.1): game, contexts, seeds, budgets, controls"),
                 "eval_episodes": ("games", "Games: stage-2 buffers, checkpoint selection, the whole-game test (each "
                                            "with its own seed)"),
                 "train_args": ("stage_flags", "Flags for the stage scripts (the = form: --train-args='--num-envs 8')"),
                 "out": ("run", "Where and how the stages run"),
                 "launcher": ("jobs", "Stages as submitit jobs (--launcher); their resources: the two groups below"),
                 "env_ids": ("sweep", "Several pipelines side by side (sweep.py)")}
HELP_UNSET = {"out": "runs/<env>__pipeline__<unix time>", "env_ids": "none: one pipeline, of --env-id",
              "preregistration": "none"}
METAVARS = {"out": "PATH", "preregistration": "FILE", "train_args": "'FLAGS'", "context_train_args": "'FLAGS'", "eval_args": "'FLAGS'",
            "whole_game_args": "'FLAGS'", "probe_args": "'FLAGS'", "env_id": "ID", "env_ids": "ID [ID ...]"}


def parse_args(argv: list[str] | None, description: str) -> Args:
    """The command line as checked Args (PipelineError: a one-line error), for pipeline.py and sweep.py alike."""
    from cli.sections import flatten, sectioned

    given = sys.argv[1:] if argv is None else argv
    check_flag_values(given)
    parsed = tyro.cli(sectioned(Args, HELP_SECTIONS, HELP_UNSET, METAVARS), args=argv, description=description)
    args = Args(**flatten(parsed))
    if args.env_ids and any(a == "--env-id" or a.startswith("--env-id=") for a in given):
        raise PipelineError(f"--env-id {args.env_id} with --env-ids: expected one of them (--env-ids runs one "
                            f"pipeline per game it names)")
    check_args(args)
    if args.env_ids and args.replicates:
        raise PipelineError("--replicates with --env-ids: expected one game per replicate sweep (run one "
                            "--replicates command per game)")
    return args
