"""training/run_bookkeeping.py — the trainer's run bookkeeping, kept out of the PPO loop: what stage inputs and
resumes may combine (the parent checkpoint, the Memento buffer, their lineage; a resume's flags and files), the run
folder (new or resumed, with the records and candidate checkpoints past latest.pt dropped), wandb, metrics.jsonl, the
stop flag, and the env states a checkpoint carries. ppo_pnn_memento.py calls these; each refusal is a one-line
SystemExit that names the file and the field.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from cli import sections
from memento_env import MementoBuffer, atomic_write, sha256_file
from pnn import PNN, load_checkpoint, save_checkpoint
from training.plateau import check_plateau_flags
from training.ranks import Ranks, all_gather, any_rank, check_split, parameters_sha256

# ----- stage inputs and resume: what may be combined ----------------------------------------------------------------
# flags a resume may change: how long the run goes on, where it reports, how it runs; not what it learns
RESUME_MAY_CHANGE = ("total_timesteps", "wandb_mode", "wandb_project", "wandb_entity", "wandb_group",
                     "wandb_job_type", "save_every_updates", "stop_on_plateau", "plateau_window_steps",
                     "plateau_min_improvement", "plateau_min_games", "plateau_rule",
                     "plateau_patience_windows", "candidate_every_steps", "torch_threads",
                     "cuda", "device")
# a flag's value before it existed: a checkpoint written by an older trainer resumes the way it ran (its
# continued runs started a fresh Adam and beta)
VALUE_BEFORE_THE_FLAG = {"kl_adaptation": "eq2.32", "reset_optimizer": True, "plateau_rule": "adjacent"}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def same_value(a, b) -> bool:
    # a checkpoint or args.json may hold a tuple flag as a list
    return (list(a) if isinstance(a, (list, tuple)) else a) == (list(b) if isinstance(b, (list, tuple)) else b)


def resume_args(given, saved: dict):
    """The interrupted run's args with the command line's changes. A flag counts as given when its value differs
    from Args()'s default and from the run's; only RESUME_MAY_CHANGE may differ, any other is refused."""
    defaults = asdict(type(given)())
    unknown = sorted(set(saved) - set(defaults))
    if unknown:
        raise SystemExit(f"error: --resume {given.resume}: field 'args.{unknown[0]}' is not a flag of this "
                         f"trainer, expected a checkpoint written by ppo_pnn_memento.py")
    run = {**defaults, **VALUE_BEFORE_THE_FLAG, **saved}
    for name, value in asdict(given).items():
        if name == "resume" or same_value(value, defaults[name]) or same_value(value, run[name]):
            continue
        if name not in RESUME_MAY_CHANGE:
            raise SystemExit(f"error: --resume {given.resume}: {flag(name)} is {value!r}, the run has {run[name]!r} "
                             f"(field 'args.{name}'); a resume may change only "
                             f"{', '.join(flag(n) for n in RESUME_MAY_CHANGE)} (start a new run for the rest)")
        run[name] = value
    return type(given)(**{**run, "resume": given.resume})


def lineage_sha256s(checkpoint_sha256: str, ckpt: dict) -> list[str]:
    """sha256 of a checkpoint and of every parent checkpoint its lineage names, nearest first."""
    shas, lineage = [checkpoint_sha256], ckpt.get("lineage")
    while isinstance(lineage, dict):
        if lineage.get("parent_checkpoint_sha256"):
            shas.append(lineage["parent_checkpoint_sha256"])
        lineage = lineage.get("parent_lineage")
    return shas


def foreign_buffer_reason(provenance: dict, ckpt: dict, checkpoint_sha256: str) -> str | None:
    """Why a Memento buffer is not the previous stage's output for this checkpoint (None: it is). Sec. 3.3.1: the
    buffer holds where the checkpoint's last column plateaued, so it is made from that checkpoint (or one in its
    lineage, e.g. the base a continued run started from) with its last column."""
    made_from = provenance.get("checkpoint_sha256")
    if made_from not in lineage_sha256s(checkpoint_sha256, ckpt):
        return (f"field 'provenance.checkpoint_sha256' is {str(made_from)[:12]}..., expected "
                f"{checkpoint_sha256[:12]}... (the checkpoint's sha256) or a parent checkpoint in its lineage")
    last_column = ckpt["model"]["architecture"]["num_columns"]
    if provenance.get("column") != last_column:
        return (f"field 'provenance.column' is {provenance.get('column')}, expected {last_column} "
                f"(the checkpoint's last column)")
    return None


MODES_WITH_A_NEW_COLUMN = ("memento_pnn", "pnn_normal", "random_column_pnn")
FRESH_MODES = ("base", "fresh_memento", "fresh_memento_wide")  # a new network: no checkpoint, no column to add


def stage_mode(init_checkpoint: str | None, memento_buffer: str | None, add_column: bool | None,
               capacity_of_column: int = 0, untrained_earlier_columns: bool = False) -> str:
    """The mode the stage flags choose; --add-column unset adds a column with a Memento buffer and not without. The
    two controls' flags are refused (one line) outside the mode they define."""
    if capacity_of_column and (init_checkpoint or not memento_buffer or capacity_of_column < 2):
        raise SystemExit(f"error: --capacity-of-column {capacity_of_column}: expected K >= 2 with --memento-buffer and "
                         f"no --init-checkpoint (a fresh network as wide as column K: fresh_memento_wide)")
    if not init_checkpoint:  # a fresh network: on the normal game, or on the Memento env (the no-laterals control)
        if untrained_earlier_columns:
            raise SystemExit("error: --untrained-earlier-columns needs --init-checkpoint and --memento-buffer (the "
                             "columns to reset under a new Memento-PNN column)")
        return ("fresh_memento_wide" if capacity_of_column else "fresh_memento") if memento_buffer else "base"
    adds_a_column = bool(memento_buffer) if add_column is None else add_column
    if untrained_earlier_columns:
        if not (memento_buffer and adds_a_column):
            raise SystemExit("error: --untrained-earlier-columns: expected --memento-buffer and a new column (the "
                             "control random_column_pnn is Memento-PNN over untrained columns)")
        return "random_column_pnn"
    if memento_buffer:
        return "memento_pnn" if adds_a_column else "memento"
    return "pnn_normal" if adds_a_column else "continued_base"


def mode_of_checkpoint(ckpt: dict) -> str:
    """The mode a checkpoint's run was started in (one written before "mode" was stored: by its old flags, when
    --add-column defaulted to True and mattered only with a buffer)."""
    if ckpt.get("mode"):
        return ckpt["mode"]
    a = ckpt.get("args", {})
    return (("fresh_memento" if a.get("memento_buffer") else "base") if not a.get("init_checkpoint")
            else "continued_base" if not a.get("memento_buffer")
            else "memento_pnn" if a.get("add_column", True) else "memento")


def continued_optimizer_state(parent: dict, model: PNN, where: str) -> dict:
    """The parent checkpoint's Adam state, checked to belong to `model`'s trainable column parameter by
    parameter (count and shapes), so that a continued run continues it."""
    saved = parent.get("optimizer")
    hint = "--reset-optimizer starts a fresh Adam and beta instead"
    if not isinstance(saved, dict) or not {"state", "param_groups"} <= saved.keys():
        raise SystemExit(f"error: --init-checkpoint {where}: field 'optimizer' missing or incomplete, expected the "
                         f"Adam state of its last column ({hint})")
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    ids = [i for group in saved["param_groups"] for i in group["params"]]
    if len(ids) != len(named):
        raise SystemExit(f"error: --init-checkpoint {where}: field 'optimizer.param_groups' holds {len(ids)} "
                         f"parameters, expected {len(named)} (its last column's) ({hint})")
    for i, (name, p) in zip(ids, named):
        for key, value in saved["state"].get(i, {}).items():
            if key != "step" and tuple(value.shape) != tuple(p.shape):
                raise SystemExit(f"error: --init-checkpoint {where}: field 'optimizer.state.{i}.{key}' has shape "
                                 f"{list(value.shape)}, expected {list(p.shape)} (parameter {name}) ({hint})")
    return saved


def continued_kl_coeff(parent: dict, where: str) -> float:
    """The parent's beta after its last update (the KL penalty's coefficient the continued run starts from)."""
    kl_coeff = parent.get("kl_coeff", (parent.get("train_state") or {}).get("kl_coeff"))
    if not isinstance(kl_coeff, (int, float)) or not math.isfinite(kl_coeff) or kl_coeff < 0:
        raise SystemExit(f"error: --init-checkpoint {where}: field 'kl_coeff' is {kl_coeff!r}, expected the "
                         f"non-negative beta of its last update (--reset-optimizer uses --kl-coeff instead)")
    return float(kl_coeff)


def budget_line(total_timesteps: int, batch_size: int) -> str | None:
    """What runs of a --total-timesteps that is not a multiple of the batch (None when it is)."""
    if total_timesteps % batch_size == 0:
        return None
    run = total_timesteps // batch_size * batch_size
    return (f"{run:,} of {total_timesteps:,} agent steps: the budget rounds down to whole updates of "
            f"{batch_size:,} (--total-timesteps, --num-envs x --num-steps)")


def candidate_name(global_step: int) -> str:
    return f"candidates/step_{global_step:09d}.pt"


def drop_candidates_after(run_dir: Path, global_step: int, kept: list[dict]) -> list[str]:
    """Delete the candidate checkpoints past `global_step` that the resumed state does not list: the updates
    after it run again and write them again (as their metrics records). Returns the deleted names."""
    listed = {c["path"] for c in kept}
    dropped = []
    for path in sorted((run_dir / "candidates").glob("step_*.pt")):
        name = f"candidates/{path.name}"
        try:
            step = int(path.stem.removeprefix("step_"))
        except ValueError:  # not one of ours
            continue
        if name not in listed and step > global_step:
            path.unlink()
            dropped.append(name)
    return dropped


def check_resume_inputs(resume: str, lineage: dict) -> None:
    """A resumed run trains on the files it started from: its buffer (and its parent checkpoint, where it is still
    there) must have the sha256 its lineage recorded, else the run would continue on other data."""
    for key in ("memento_buffer", "parent_checkpoint"):
        path, recorded = lineage.get(key), lineage.get(f"{key}_sha256")
        if not path or not recorded or (key == "parent_checkpoint" and not Path(path).is_file()):
            continue
        if not Path(path).is_file():
            raise SystemExit(f"error: --resume {resume}: field 'lineage.{key}' is {path}, which is missing; expected "
                             f"the file the run started from")
        if sha256_file(path) != recorded:
            raise SystemExit(f"error: --resume {resume}: {path} has another sha256 than field 'lineage.{key}_sha256' "
                             f"({recorded[:12]}...), expected the file the run started from (start a new run to use "
                             f"it)")


def drop_records_after(path: Path, global_step: int) -> int:
    """Keep the metrics.jsonl records up to `global_step`, the checkpoint a resume starts from (atomic rewrite):
    the updates after it are run again, so their records would appear twice. Returns how many were dropped."""
    if not path.exists():
        return 0
    lines = path.read_text().splitlines()
    kept = []
    for line in lines:
        try:
            if json.loads(line)["global_step"] <= global_step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):  # a line torn by a kill: dropped
            pass
    if len(kept) < len(lines):
        atomic_write(path, lambda f: f.write("".join(line + "\n" for line in kept).encode()))
    return len(lines) - len(kept)


# ----- run bookkeeping ----------------------------------------------------------------------------------------------
class StopFlag:
    """First Ctrl-C (or SIGTERM, e.g. SLURM preemption) stops after the current update and writes latest.pt;
    a second one aborts at once, and latest.pt stays the last one written at the end of an update. Under torchrun a
    second SIGTERM does not abort: SLURM signals the workers and torchrun forwards the same signal to them."""

    def __init__(self, repeated_sigterm_aborts: bool = True):
        self.requested = False
        self.repeated_sigterm_aborts = repeated_sigterm_aborts
        self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.requested and (signum == signal.SIGINT or self.repeated_sigterm_aborts):
            raise KeyboardInterrupt
        if self.requested:
            return
        self.requested = True
        print("\nstop requested: finishing this update and writing latest.pt (Ctrl-C again to abort)",
              file=sys.stderr, flush=True)

    def restore(self):
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def stop_agreed(stop: StopFlag, ranks: Ranks) -> bool:
    """Whether to stop before the next update, the same on every rank (a signal may reach one rank first). A signal
    that lands while a rank waits in the agreement keeps its request for the next one (assigning the agreed value
    lost it: ranks waiting in that all-reduce when torchrun forwarded a Ctrl-C ran on to the end)."""
    agreed = any_rank(ranks, stop.requested)
    stop.requested = stop.requested or agreed
    return agreed


class MetricsLog:
    """metrics.jsonl for scripts and tests, and the same records in wandb (x axis: global_step); path None: the
    ranks other than 0, which write nothing."""

    def __init__(self, path: Path | None, wandb_run):
        self.file = open(path, "a", buffering=1) if path is not None else None
        self.wandb_run = wandb_run

    def log(self, global_step: int, metrics: dict) -> None:
        if self.file is not None:
            self.file.write(json.dumps({"global_step": global_step, **metrics}) + "\n")
        if self.wandb_run is not None:
            self.wandb_run.log({"global_step": global_step, **metrics})

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


ETA_WINDOW_UPDATES = 10  # the ETA uses the mean time of this many recent updates, not the noisy last one


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    hours, rest = divmod(int(seconds), 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


def env_states_to_checkpoint(states: list[dict]) -> list[dict]:
    # checkpoints load with weights_only=True: numpy arrays travel as tensors
    return [{k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v
             for k, v in s.items()} for s in states]


def env_states_from_checkpoint(states: list[dict]) -> list[dict]:
    return [{k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in s.items()} for s in states]


# ----- a stage's inputs, checked together; the run folder ----------------------------------------------------------
# each numeric flag's range: (lowest, highest, whether the lowest is allowed); None: no bound (issue 43.5)
NUMBER_RANGES = {
    "seed": (0, None, True), "torch_threads": (0, None, True), "total_timesteps": (1, None, True),
    "max_episode_frames": (1, None, True), "num_envs": (1, None, True), "num_steps": (1, None, True),
    "num_minibatches": (1, None, True), "update_epochs": (1, None, True), "save_every_updates": (1, None, True),
    "score_window_episodes": (1, None, True), "capacity_of_column": (0, None, True),
    "candidate_every_steps": (-1, None, True), "learning_rate": (0, None, False), "clip_coef": (0, None, False),
    "kl_target": (0, None, False), "vf_clip": (0, None, False), "max_grad_norm": (0, None, False),
    "kl_coeff": (0, None, True), "ent_coef": (0, None, True), "vf_coef": (0, None, True), "gamma": (0, 1, False),
    "gae_lambda": (0, 1, True), "minatar_sticky_action_prob": (0, 1, True)}


def check_numbers(args) -> None:
    """Every numeric flag in its range, or a one-line SystemExit naming it (before anything is written)."""
    sections.check_numbers(args, NUMBER_RANGES)


@dataclass
class Stage:
    """What the flags (or the resumed run) ask for, checked against each other before anything is built."""
    args: object  # the trainer's Args, with a resume's saved flags and --add-column resolved
    mode: str  # base, continued_base, memento_pnn, memento, pnn_normal, fresh_memento(_wide) or random_column_pnn
    env_id: str
    resume_ckpt: dict | None  # --resume's latest.pt
    parent: dict | None  # --init-checkpoint's checkpoint (a new stage; a resume was checked when its run started)
    parent_sha256: str | None
    source_env: dict | None  # the env the checkpoint (resumed or parent) was trained on
    buffer_sha256: str | None
    foreign_buffer: bool | None  # the buffer was not made from the parent (--allow-foreign-buffer)
    optimizer_start: str  # new, continued (the parent's Adam state and beta) or reset (--reset-optimizer)


def stage_inputs(args, ranks: Ranks) -> Stage:
    """The resumed run's flags, the parent checkpoint and the Memento buffer, refused (one-line SystemExit) when they
    disagree with each other, the env id or the torchrun split."""
    resume_ckpt = None
    if args.resume:  # the interrupted run's args, with the changes a resume may make
        resume_ckpt = load_checkpoint(args.resume)
        args = resume_args(args, resume_ckpt["args"])
        saved_world_size = resume_ckpt.get("world_size", 1)
        if saved_world_size != ranks.world_size:  # env states and RNG streams are per rank
            raise SystemExit(f"error: --resume {args.resume}: field 'world_size' is {saved_world_size}, this run has "
                             f"{ranks.world_size} process(es) (WORLD_SIZE); resume with the run's torchrun "
                             f"--nnodes x --nproc-per-node = {saved_world_size}")
        check_resume_inputs(args.resume, resume_ckpt.get("lineage") or {})
    check_numbers(args)
    check_split(args, ranks)
    check_plateau_flags(args)

    # the parent checkpoint and the Memento buffer must agree with each other and the env id
    parent = load_checkpoint(args.init_checkpoint) if args.init_checkpoint and resume_ckpt is None else None
    if parent is not None and "env" not in parent:
        raise SystemExit(f"error: {args.init_checkpoint}: field 'env' missing, expected the game it was trained on")
    source_env = resume_ckpt["env"] if resume_ckpt is not None else parent["env"] if parent is not None else None
    env_id = args.env_id or (source_env["env_id"] if source_env else "BreakoutNoFrameskip-v4")
    if source_env is not None and source_env["env_id"] != env_id:
        raise SystemExit(f"error: {args.resume or args.init_checkpoint}: field 'env.env_id' is "
                         f"{source_env['env_id']}, expected {env_id} (--env-id)")
    buffer_sha256 = foreign_buffer = None
    parent_sha256 = sha256_file(args.init_checkpoint) if parent is not None else None
    if args.memento_buffer:
        # a fresh network on the Memento env (no --init-checkpoint) takes the game from the buffer itself
        buffer = MementoBuffer.load(args.memento_buffer, expect_env_info=source_env)  # one-line BufferError if not
        if source_env is None:
            source_env = {k: buffer.metadata.get(k) for k in ("env_id", "num_actions", "preprocessing")}
            if args.env_id and args.env_id != source_env.get("env_id"):
                raise SystemExit(f"error: --memento-buffer {args.memento_buffer}: field 'metadata.env_id' is "
                                 f"{source_env.get('env_id')}, expected {args.env_id} (--env-id)")
            env_id = source_env.get("env_id") or env_id
        buffer_sha256 = sha256_file(args.memento_buffer)
        if parent is not None:  # a new stage (a resume was checked when its run started)
            reason = foreign_buffer_reason(buffer.metadata.get("provenance") or {}, parent, parent_sha256)
            if reason is not None and not args.allow_foreign_buffer:
                raise SystemExit(f"error: --memento-buffer {args.memento_buffer} was not made from --init-checkpoint "
                                 f"{args.init_checkpoint}: {reason} (--allow-foreign-buffer uses it anyway)")
            foreign_buffer = reason is not None
    if resume_ckpt is not None:  # the mode the run started in, whatever the flags' defaults are now
        mode = mode_of_checkpoint(resume_ckpt)
    elif args.add_column is not None and not args.init_checkpoint:
        raise SystemExit(f"error: {'--add-column' if args.add_column else '--no-add-column'} needs "
                         f"--init-checkpoint (the columns to add to or to continue)")
    else:
        mode = stage_mode(args.init_checkpoint, args.memento_buffer, args.add_column, args.capacity_of_column,
                          args.untrained_earlier_columns)
    # args.json and the checkpoints hold what --add-column resolved to (None: a base run, no column to add)
    args = replace(args, add_column=None if mode in FRESH_MODES else mode in MODES_WITH_A_NEW_COLUMN)
    # a fresh Adam and beta = --kl-coeff, or the parent's when its last column keeps training (issue 20.4)
    optimizer_start = ("new" if resume_ckpt is not None or mode not in ("continued_base", "memento")
                       else "reset" if args.reset_optimizer else "continued")
    return Stage(args, mode, env_id, resume_ckpt, parent, parent_sha256, source_env, buffer_sha256, foreign_buffer,
                 optimizer_start)


def new_train_state(kl_coeff: float) -> dict:
    """The run's state that the checkpoints keep (train_state). game_steps/game_scores: every finished game (the
    plateau rule's input, kept whole so that a resume with another --plateau-window-steps still has it);
    plateau_checks: PlateauCheck dicts; candidates: the candidate checkpoints written."""
    return {"global_step": 0, "update": 0, "kl_coeff": kl_coeff, "best_score": -math.inf,
            "best_update": None, "plateau_step": None, "recent_scores": [], "game_steps": [], "game_scores": [],
            "plateau_checks": [], "candidates": [], "wandb_id": None, "episodes": 0}


def resume_run(stage: Stage, ranks: Ranks, optimizer: torch.optim.Adam, state: dict) -> tuple[Path, dict]:
    """Continue the resumed run in place: its Adam, state, lineage and torch RNG; its metrics records and candidate
    checkpoints past latest.pt are dropped (the updates after it run again). Returns (run folder, lineage)."""
    args, ckpt = stage.args, stage.resume_ckpt
    run_dir = Path(args.resume).parent
    optimizer.load_state_dict(ckpt["optimizer"])
    state.update(ckpt["train_state"])
    rng = ckpt["rng"]
    torch.set_rng_state(rng["torch_per_rank"][ranks.rank] if ranks.distributed else rng["torch"])
    # the updates after the checkpoint are run again: their records (a crash's) must not appear twice
    dropped = drop_records_after(run_dir / "metrics.jsonl", state["global_step"]) if ranks.is_main else 0
    if dropped:
        print(f"resume: dropped {dropped} metrics.jsonl records past step {state['global_step']:,} "
              f"(written after {args.resume})", flush=True)
    # and the candidate checkpoints those updates wrote: they are written again, each listed once
    gone = drop_candidates_after(run_dir, state["global_step"], state["candidates"]) if ranks.is_main else []
    if gone:
        print(f"resume: deleted {len(gone)} candidate checkpoint(s) past step {state['global_step']:,} "
              f"({', '.join(gone)}; written after {args.resume}, written again)", flush=True)
    return run_dir, ckpt["lineage"]


def new_run_dir(args, env_id: str, ranks: Ranks) -> Path:
    """runs/<run name>, made by rank 0; refused when it exists."""
    # rank 0's name for all ranks: the default one holds the time, which differs between processes
    run_name = args.run_name or f"{env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_name = all_gather(ranks, run_name)[0]
    run_dir = Path("runs") / run_name
    if any_rank(ranks, run_dir.exists()):  # every rank looked before rank 0 makes it
        raise SystemExit(f"error: {run_dir}: run folder exists already (--resume {run_dir}/latest.pt "
                         f"continues it; --run-name picks another)")
    if ranks.is_main:
        run_dir.mkdir(parents=True)
    return run_dir


def start_wandb(stage: Stage, ranks: Ranks, run_dir: Path, state: dict, column: int, lineage: dict, env_info: dict):
    """Rank 0's wandb run (the resumed run's id, if any; x axis global_step); None on the other ranks and with
    --wandb-mode disabled (its metrics go to metrics.jsonl alone, without the 1 CPU-s of importing wandb)."""
    if not ranks.is_main or stage.args.wandb_mode == "disabled":
        return None
    import wandb

    args = stage.args
    wandb_run = wandb.init(project=args.wandb_project, entity=args.wandb_entity, name=run_dir.name,
                           group=args.wandb_group, job_type=args.wandb_job_type,
                           dir=str(run_dir), mode=args.wandb_mode, id=state["wandb_id"], resume="allow",
                           config={**asdict(args), "mode": stage.mode, "column": column, "lineage": lineage,
                                   "env_info": env_info, "world_size": ranks.world_size},
                           settings=wandb.Settings(quiet=True))
    state["wandb_id"] = wandb_run.id
    wandb_run.define_metric("global_step")
    wandb_run.define_metric("*", step_metric="global_step")
    return wandb_run


# ----- a run's opening lines, its checkpoints and its closing summary (run: the trainer's Run) -----------------
def announce(run, stage: Stage) -> None:
    """The run's first lines: mode, game, column, updates, run folder, and what it does with the parent's Adam."""
    args, kl_coeff = run.args, run.lineage["kl_coeff_start"]
    run.log(f"{run.mode} | {run.env_id} | column {run.column}/{run.model.num_columns} | {run.num_updates} updates "
            f"of {args.batch_size} steps | run dir {run.run_dir}"
            + (f" | {run.ranks.world_size} processes of {run.num_envs} envs" if run.ranks.distributed else ""),
            flush=True)
    if budget_line(args.total_timesteps, args.batch_size):
        run.log(budget_line(args.total_timesteps, args.batch_size), flush=True)
    if stage.optimizer_start == "continued":
        run.log(f"continuing the Adam state and beta {kl_coeff:.3g} of {args.init_checkpoint} (--reset-optimizer "
                f"starts fresh ones)", flush=True)
    elif stage.optimizer_start == "reset":
        run.log(f"--reset-optimizer: a fresh Adam and beta {kl_coeff:.3g} (--kl-coeff), not "
                f"{args.init_checkpoint}'s", flush=True)


def save(run, name: str) -> None:
    """runs/<run>/<name>: model, Adam, beta, the run state and torch RNG of every rank, and for latest.pt the games
    in progress, so that a resume continues exactly."""
    state = run.state
    state["recent_scores"] = list(run.recent_scores)
    env_states = None
    if name == "latest.pt" and hasattr(run.envs, "clone_states"):
        try:
            env_states = env_states_to_checkpoint(run.envs.clone_states(list(range(run.num_envs))))
        except Exception as e:  # e.g. workers gone after a crash: still write the model
            print(f"warning: env states not saved ({e}); a resume starts new games", file=sys.stderr)
    rng = {"torch": torch.get_rng_state()}
    if run.ranks.distributed:  # every rank's games and RNG stream, so that a resume continues exactly
        gathered = all_gather(run.ranks, (env_states, rng["torch"], parameters_sha256(run.trainable)))
        if len({digest for _, _, digest in gathered}) > 1:
            raise RuntimeError(f"the torchrun ranks' parameters differ at update {state['update']} (sha256 "
                               f"{', '.join(d[:12] for _, _, d in gathered)}): a bug, not saved")
        env_states = None if any(e is None for e, _, _ in gathered) else [s for e, _, _ in gathered for s in e]
        rng["torch_per_rank"] = [r for _, r, _ in gathered]
    if run.ranks.is_main:
        save_checkpoint(run.run_dir / name, run.model, env=run.envs.env_info, column=run.column, mode=run.mode,
                        args=asdict(run.args), optimizer=run.optimizer.state_dict(), kl_coeff=state["kl_coeff"],
                        global_step=state["global_step"], update=state["update"], train_state=dict(state),
                        rng=rng, lineage=run.lineage, env_states=env_states, world_size=run.ranks.world_size)
    if name == "latest.pt":
        run.latest_update = state["update"]


def finish(run, stop: StopFlag, losses: dict, session_steps: int, session_seconds: float) -> dict:
    """The run's summary (train()'s return value) and its closing line."""
    args, state, run_dir = run.args, run.state, run.run_dir
    frozen_unchanged = all(
        all(torch.equal(v, run.frozen_columns[c][k]) for k, v in run.model.columns[c].state_dict().items())
        for c in range(len(run.frozen_columns)))
    summary = {"run_dir": str(run_dir), "mode": run.mode, "column": run.column, "global_step": state["global_step"],
               "updates": state["update"], "best_score": state["best_score"], "best_update": state["best_update"],
               "plateau_step": state["plateau_step"], "frozen_columns_unchanged": frozen_unchanged,
               "candidates": [str(run_dir / c["path"]) for c in state["candidates"]],
               # a stop on the plateau (--stop-on-plateau) is a finished run, not an interruption
               "interrupted": (stop.requested and state["update"] < run.num_updates
                               and not (args.stop_on_plateau and state["plateau_step"] is not None)),
               **losses}
    best = (f"best smoothed game score {state['best_score']:.1f} at update {state['best_update']} -> "
            f"{run_dir / 'best.pt'}" if state["best_update"] is not None else
            f"no best.pt (it needs {args.score_window_episodes} finished games, --score-window-episodes)")
    run.log(f"\n{'interrupted' if summary['interrupted'] else 'done'}: {run.mode}, column {run.column} of "
            f"{run.env_id}; this session {session_steps:,} agent steps in {format_duration(session_seconds)}; "
            f"run total {state['global_step']:,} of {args.total_timesteps:,} agent steps; {best}; latest -> "
            f"{run_dir / 'latest.pt'}"
            + ("" if frozen_unchanged else " (WARNING: frozen columns changed)")
            + (f"\ncurves: wandb leet {run_dir / 'wandb'}" if args.wandb_mode != "disabled" else
               f"\ncurves: {run_dir / 'metrics.jsonl'} (wandb disabled)")
            + "; tables and Fig. 4.3 of several runs: python report.py <pipeline or run folders>", flush=True)
    return summary
