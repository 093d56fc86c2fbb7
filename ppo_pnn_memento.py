"""PPO trainer for the base, Memento and Memento-PNN agents (thesis Sec. 3.3, 4.1.4), in the style of CleanRL.

One script, six modes, chosen by flags:
    base agent      python ppo_pnn_memento.py --env-id BreakoutNoFrameskip-v4
    fresh Memento   python ppo_pnn_memento.py --memento-buffer b1.npz      (a new network, no laterals: the control)
    continued base  python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt
    Memento-PNN     python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --memento-buffer b1.npz
    Memento agent   python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --memento-buffer b1.npz --no-add-column
    PNN on normal   python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --add-column

The continued base and the Memento agent continue the checkpoint's Adam state and KL coefficient
(--reset-optimizer restarts them); a new column starts a fresh Adam over its own parameters.

Defaults are Table 4.1 plus the RLlib Atari PPO settings the thesis ran with. Under torchrun (torchrun
--nproc-per-node G ppo_pnn_memento.py ...) each of the G processes steps num_envs / G of the envs and the
gradients are averaged over them: the batch, the minibatch and every default mean what they mean in one process.

Read top to bottom: Args; the pure pieces (GAE, the KL rules, the plateau rule); what stage inputs and resumes
may combine; the PPO loss; setup (stage inputs, envs, model, run folder); one update's phases (rollout, GAE, the
PPO epochs) and its bookkeeping (metrics, best.pt, plateau, candidates, latest.pt); train(), the loop that calls
them; the command line. The torchrun collectives are in ranks.py: in one process each is a no-op.
"""

from __future__ import annotations

import collections
import ctypes
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

import cli
from memento_env import MementoBuffer, atomic_write, check_same_game, is_atari_id, make_vector_env, sha256_file
from pnn import PNN, load_checkpoint, save_checkpoint
from ranks import (Ranks, all_gather, all_mean, any_rank, average_gradients, global_explained_variance,
                   global_mean_std, leave_ranks, parameters_sha256, rank_seeds, ranks_from_env, start_ranks)


@dataclass
class Args:
    exp_name: str = Path(__file__).stem
    """the name of this experiment (part of the run name)"""
    run_name: str | None = None
    """the run folder runs/<run_name>"""
    seed: int = 1
    """seed of the experiment (torch, envs, new column initialisation)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True` and deterministic CPU algorithms"""
    cuda: bool = True
    """use the GPU when one is available (CleanRL's flag; --no-cuda is --device cpu)"""
    device: str = "auto"
    """torch device, as the evaluator's --device: auto (cuda if available and --cuda, else cpu), cpu, cuda,
    cuda:N (under torchrun: auto or cuda, each process takes the GPU of its LOCAL_RANK)"""
    wandb_mode: Literal["online", "offline", "disabled"] = "offline"
    """wandb mode: offline needs no account or network (`wandb sync runs/<run>/wandb/offline-run-*` later)"""
    wandb_project: Annotated[str, tyro.conf.arg(aliases=("--wandb-project-name",))] = "memento-pnn"
    """the wandb project name (--wandb-project-name: CleanRL's name for it)"""
    wandb_entity: str | None = None
    """the entity (team) of the wandb project"""
    wandb_group: str | None = None
    """the wandb group of this run (e.g. one pipeline: a game's columns and evaluations)"""
    wandb_job_type: str | None = None
    """the wandb job type of this run (e.g. the stage: train_c1, train_c2)"""
    torch_threads: int = 0
    """torch intra-op threads (0: torch's default, one per core: the trainer is learning-bound, its SGD uses them
    all; the evaluator defaults to 1 because its emulators need the cores)"""

    # Environment and stage inputs
    env_id: str | None = None
    """the game id: an Atari <Game>NoFrameskip-v4, MinAtar/<Game>-v1, or a vector-observation gymnasium id"""
    init_checkpoint: str | None = None
    """checkpoint to start from (continued base, Memento, Memento-PNN or PNN on the normal game)"""
    memento_buffer: str | None = None
    """Memento buffer (.npz from evaluate_memento_buffer.py): train on the Memento environment it defines"""
    add_column: bool | None = None
    """add a new PNN column to --init-checkpoint's: with --memento-buffer the Memento-PNN column, without it
    pnn_normal (a new column with laterals on the normal game: the capacity control); --no-add-column keeps
    training the last column (with --memento-buffer the single-column Memento agent, without it base final)"""
    reset_optimizer: bool = False
    """when the last column keeps training from --init-checkpoint (continued base, Memento agent): start a fresh
    Adam and beta = --kl-coeff instead of continuing the checkpoint's Adam state and beta (a new column always
    starts fresh)"""
    allow_foreign_buffer: bool = False
    """accept a --memento-buffer that was not made from --init-checkpoint's last column (or a checkpoint in its
    lineage): a deliberate experiment, recorded in the lineage as foreign_buffer"""
    resume: str | None = None
    """continue an interrupted run from its runs/<run>/latest.pt; the other flags come from it, and only
    --total-timesteps, the wandb flags, --save-every-updates, --torch-threads, --cuda, --device, the plateau
    flags and --candidate-every-steps may change"""
    total_timesteps: int = 100_000_000
    """total agent steps (over all envs) of this run (Sec. 4.1.2: 100M after the checkpoint)"""
    max_episode_frames: int = 108_000
    """emulator frames after which a game is truncated"""
    clip_rewards: bool = True
    """train on sign-clipped rewards (episode statistics are always raw)"""
    minatar_sticky_action_prob: float = 0.1
    """MinAtar benchmark setting: probability of repeating the last action (ignored for Atari)"""
    minatar_difficulty_ramping: bool = True
    """MinAtar benchmark setting: games speed up as they go on (ignored for Atari)"""

    # PPO (Table 4.1 and RLlib's Atari PPO)
    learning_rate: float = 5e-5
    """the Adam learning rate"""
    anneal_lr: bool = False
    """linearly anneal the learning rate to 0 over the run (off, as in the thesis; CleanRL's default is on)"""
    num_envs: int = 50
    """parallel environments (50 x 100 steps = the 5000-sample batch of Table 4.1)"""
    num_steps: int = 100
    """rollout fragment length per env and update (Table 4.1: 100)"""
    num_minibatches: int = 10
    """minibatches per epoch (5000 / 10 = SGD batch 500, Table 4.1)"""
    update_epochs: int = 15
    """SGD epochs per batch (RLlib num_sgd_iter): 15 in the thesis's own run config (RLlib's tuned Atari example
    has 10)"""
    gamma: float = 0.99
    """discount factor (Table 4.1)"""
    gae_lambda: float = 0.95
    """GAE lambda (Table 4.1)"""
    norm_adv: bool = True
    """standardise advantages over the whole batch (RLlib; CleanRL's --norm-adv does it per minibatch)"""
    clip_coef: float = 0.1
    """PPO surrogate clip epsilon (Table 4.1)"""
    kl_coeff: float = 0.5
    """initial coefficient beta of the KL penalty (Table 4.1); a run that continues --init-checkpoint's column
    continues its beta instead (--reset-optimizer takes this one); 0 turns the penalty off for good"""
    kl_target: float = 0.01
    """target d_target of the adaptive KL penalty, which beta follows (Table 4.1, eq. 2.32); not CleanRL's
    --target-kl, which stops the epochs early"""
    kl_adaptation: Literal["rllib", "eq2.32"] = "rllib"
    """rule adapting beta after each update: rllib (RLlib's update_kl, which produced the thesis's numbers:
    x1.5 above 2 d_target, x0.5 below d_target / 2) or eq2.32 (as the thesis writes it: x2 above 1.5 d_target,
    /2 below d_target / 1.5)"""
    ent_coef: float = 0.01
    """entropy bonus coefficient"""
    vf_coef: float = 1.0
    """value loss coefficient"""
    vf_clip: float = 10.0
    """value clipping: the new value may move at most this far from the rollout's value (RLlib's vf_clip_param;
    CleanRL's --clip-vloss clips by --clip-coef instead)"""
    max_grad_norm: float | None = None
    """global gradient-norm clip (CleanRL's default is 0.5)"""
    alpha_init: float = 0.01
    """initial value of the new column's adapter scalars alpha (Table 4.1)"""
    mlp_hidden: tuple[int, ...] = (64, 64)
    """hidden sizes of MLP columns (vector observations only, e.g. CartPole-v1)"""

    # Checkpoints and plateau
    save_every_updates: int = 10
    """write latest.pt every this many updates (and at exit, unless aborted in the middle of an update)"""
    score_window_episodes: int = 100
    """episodes in the moving average of the game score; best.pt (its earliest maximum) starts once this many
    games have finished"""
    plateau_window_steps: int = 10_000_000
    """the plateau rule's window: at every multiple of this many agent steps the per-game scores of the last two
    adjacent windows are compared, and a check passes when the one-sided 95% upper bound (Welch's t) of the
    relative improvement (mean_recent - mean_previous) / max(|mean_previous|, 1 point) is below
    --plateau-min-improvement; a plateau is two passing checks in a row"""
    plateau_min_improvement: float = 0.05
    """relative improvement of the mean game score from one window to the next that still counts as progress"""
    plateau_min_games: int | None = None
    """a plateau check counts only with at least this many finished games in each of its two windows (one that
    does not count breaks a run of passing checks)"""
    stop_on_plateau: bool = False
    """stop the run (writing its checkpoints) when a plateau is detected"""
    candidate_every_steps: int = 0
    """write a full checkpoint (usable as --init-checkpoint) to runs/<run>/candidates/step_<global_step>.pt
    whenever the run passes a multiple of this many agent steps, for an independent evaluation to choose from
    (0: every --plateau-window-steps; -1: none)"""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches


# ----- pure pieces: GAE, KL adaptation, plateau ---------------------------------------------------------------------
def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets for a (T, N) fragment. dones[t] = the episode ended with the action of step t
    (its reward is the last of the episode, obs[t + 1] starts a new one), so no bootstrap across it; the fragment
    end bootstraps from next_value (V of the observation after the last step)."""
    advantages = torch.zeros_like(rewards)
    last_advantage = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        nonterminal = 1.0 - dones[t]
        next_values = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_values * nonterminal - values[t]
        last_advantage = delta + gamma * gae_lambda * nonterminal * last_advantage
        advantages[t] = last_advantage
    return advantages, advantages + values


KL_COEFF_FLOOR = 1e-8  # beta never halves down to 0.0, from which neither rule could raise it again


def floored_kl_coeff(new_kl_coeff: float, kl_coeff: float) -> float:
    """A positive beta stays at or above KL_COEFF_FLOOR; a beta of 0 (--kl-coeff 0: no penalty) stays 0."""
    return max(new_kl_coeff, KL_COEFF_FLOOR) if kl_coeff > 0 else new_kl_coeff


def adapt_kl_coeff(kl_coeff: float, kl: float, kl_target: float) -> float:
    """eq. 2.32: halve beta when the KL is below d_target / 1.5, double it when above d_target * 1.5 (floored)."""
    if kl < kl_target / 1.5:
        return floored_kl_coeff(kl_coeff / 2, kl_coeff)
    if kl > kl_target * 1.5:
        return kl_coeff * 2
    return kl_coeff


def adapt_kl_coeff_rllib(kl_coeff: float, kl: float, kl_target: float) -> float:
    """RLlib's PPO update_kl, the rule the thesis's runs used: beta x1.5 when the KL is above 2 d_target,
    x0.5 when below d_target / 2 (floored)."""
    if kl > 2.0 * kl_target:
        return kl_coeff * 1.5
    if kl < 0.5 * kl_target:
        return floored_kl_coeff(kl_coeff * 0.5, kl_coeff)
    return kl_coeff


KL_ADAPTATION = {"rllib": adapt_kl_coeff_rllib, "eq2.32": adapt_kl_coeff}

PLATEAU_CONFIDENCE = 0.95  # one-sided: a check passes only when the improvement is significantly below the bar
PLATEAU_SCORE_FLOOR = 1.0  # game points: the relative improvement of a mean score near 0 is taken against 1 point


@dataclass
class PlateauCheck:
    """One comparison of two adjacent windows of per-game scores, (b - 2W, b - W] and (b - W, b] at boundary b."""
    boundary_step: int
    games_previous: int
    games_recent: int
    mean_previous: float | None
    mean_recent: float | None
    improvement: float | None  # (mean_recent - mean_previous) / max(|mean_previous|, PLATEAU_SCORE_FLOOR)
    upper_bound: float | None  # its one-sided 95% upper confidence bound (Welch's t)
    passed: bool | None  # upper_bound < min_improvement; None: too few games, the check does not count


def welch_upper_bound(previous: np.ndarray, recent: np.ndarray, confidence: float) -> float:
    """One-sided upper confidence bound of mean(recent) - mean(previous) by Welch's t (unequal variances,
    Welch-Satterthwaite degrees of freedom)."""
    from scipy import stats

    difference = float(recent.mean() - previous.mean())
    var_previous, var_recent = previous.var(ddof=1) / len(previous), recent.var(ddof=1) / len(recent)
    se_squared = var_previous + var_recent
    if se_squared == 0:  # every game of both windows scored the same: the difference is exact
        return difference
    dof = se_squared ** 2 / (var_previous ** 2 / (len(previous) - 1) + var_recent ** 2 / (len(recent) - 1))
    return difference + float(stats.t.ppf(confidence, dof)) * math.sqrt(se_squared)


def plateau_check(game_steps: list[int], game_scores: list[float], boundary_step: int, window_steps: int,
                  min_games: int, min_improvement: float) -> PlateauCheck:
    """The plateau rule's check at one window boundary, from the per-game scores and the agent step at which each
    game ended (in step order). It passes when even the optimistic end of the improvement's 95% confidence
    interval is below `min_improvement`: the mean game score has stopped rising by that much per window. The
    bound is Welch's on the difference of the means, divided by max(|mean_previous|, 1 point) as if that were
    exact. It errs towards "still improving": with per-game sd s and n games per window a check passes only when
    about 1.645 s sqrt(2 / n) is below min_improvement x the mean (mean 80, sd 30, 5%: some 2,000 games a window
    pass reliably, 200 hardly ever), so a run with few games is not stopped."""
    steps = np.asarray(game_steps, dtype=np.int64)
    scores = np.asarray(game_scores, dtype=np.float64)
    start, middle, end = np.searchsorted(steps, [boundary_step - 2 * window_steps, boundary_step - window_steps,
                                                 boundary_step], side="right")
    previous, recent = scores[start:middle], scores[middle:end]
    means = [float(w.mean()) if len(w) else None for w in (previous, recent)]
    if min(len(previous), len(recent)) < max(min_games, 2):  # a variance needs 2 games
        return PlateauCheck(boundary_step, len(previous), len(recent), *means, None, None, None)
    scale = max(abs(means[0]), PLATEAU_SCORE_FLOOR)
    improvement = (means[1] - means[0]) / scale
    upper_bound = welch_upper_bound(previous, recent, PLATEAU_CONFIDENCE) / scale
    return PlateauCheck(boundary_step, len(previous), len(recent), *means, improvement, upper_bound,
                        bool(upper_bound < min_improvement))


def plateau_reached(checks: list[dict]) -> bool:
    """A plateau: the last two checks (at adjacent boundaries) both passed; a check that did not count breaks it."""
    return len(checks) >= 2 and checks[-1]["passed"] is True and checks[-2]["passed"] is True


def check_boundaries(previous_step: int, global_step: int, window_steps: int) -> list[int]:
    """The window boundaries (multiples of window_steps) in (previous_step, global_step] at which a check can run:
    from 2 windows on, the first with a previous window."""
    first = max(previous_step // window_steps + 1, 2) * window_steps
    return list(range(first, global_step + 1, window_steps))


def plateau_step(game_steps: list[int], game_scores: list[float], last_step: int, window_steps: int,
                 min_games: int, min_improvement: float) -> int | None:
    """The first boundary at which the rule declares a plateau over a whole run's games (None: it does not
    within last_step), the trainer's rule replayed offline, as on synthetic curves in the tests."""
    checks = []
    for boundary in check_boundaries(0, last_step, window_steps):
        checks.append(asdict(plateau_check(game_steps, game_scores, boundary, window_steps, min_games,
                                           min_improvement)))
        if plateau_reached(checks):
            return boundary
    return None


# ----- stage inputs and resume: what may be combined ----------------------------------------------------------------
# flags a resume may change: how long the run goes on, where it reports, how it runs; not what it learns
RESUME_MAY_CHANGE = ("total_timesteps", "wandb_mode", "wandb_project", "wandb_entity", "wandb_group",
                     "wandb_job_type", "save_every_updates", "stop_on_plateau", "plateau_window_steps",
                     "plateau_min_improvement", "plateau_min_games", "candidate_every_steps", "torch_threads",
                     "cuda", "device")
# a flag's value before it existed: a checkpoint written by an older trainer resumes the way it ran (its
# continued runs started a fresh Adam and beta)
VALUE_BEFORE_THE_FLAG = {"kl_adaptation": "eq2.32", "reset_optimizer": True}


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def same_value(a, b) -> bool:
    # a checkpoint or args.json may hold a tuple flag as a list
    return (list(a) if isinstance(a, (list, tuple)) else a) == (list(b) if isinstance(b, (list, tuple)) else b)


def resume_args(given: Args, saved: dict) -> Args:
    """The interrupted run's args with the command line's changes. A flag counts as given when its value differs
    from Args()'s default and from the run's; only RESUME_MAY_CHANGE may differ, any other is refused."""
    defaults = asdict(Args())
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
    return Args(**{**run, "resume": given.resume})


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


MODES_WITH_A_NEW_COLUMN = ("memento_pnn", "pnn_normal")


def stage_mode(init_checkpoint: str | None, memento_buffer: str | None, add_column: bool | None) -> str:
    """The mode the stage flags choose; --add-column unset adds a column with a Memento buffer and not without."""
    if not init_checkpoint:  # a fresh network: on the normal game, or on the Memento env (the no-laterals control)
        return "fresh_memento" if memento_buffer else "base"
    adds_a_column = bool(memento_buffer) if add_column is None else add_column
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


def check_plateau_flags(args: Args) -> None:
    if args.plateau_window_steps <= 0:
        raise SystemExit(f"error: --plateau-window-steps {args.plateau_window_steps}: expected a positive number "
                         f"of agent steps")
    if args.plateau_min_games is not None and args.plateau_min_games < 2:
        raise SystemExit(f"error: --plateau-min-games {args.plateau_min_games}: expected at least 2 (a window's "
                         f"variance needs 2 games)")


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
                             f"({recorded[:12]}...), expected the file the run started from (start a new run to use it)")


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
    """Whether to stop before the next update, the same on every rank (a signal may reach one rank first)."""
    stop.requested = any_rank(ranks, stop.requested)
    return stop.requested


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


# ----- speed only: the same results, sooner -------------------------------------------------------------------------
def keep_freed_memory() -> None:
    """glibc hands large freed blocks back to the OS and page-faults them in again at the next minibatch (~28%
    of a column-1 CPU SGD step, benchmarks/bench_speed_tricks.py); keep them in the heap instead."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD: serve blocks below 1 GiB from the heap
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD: do not return freed heap memory below 1 GiB
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def take_rows(batch: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """batch[rows] (same layout) as one index_select over a 2-D view of the rows: for channels-last frames and
    activations ~10x faster than advanced indexing, which gathers element by element (9-15% of an SGD step)."""
    if batch.dim() == 4 and batch.is_contiguous(memory_format=torch.channels_last):
        n, c, h, w = batch.shape
        flat = batch.permute(0, 2, 3, 1).reshape(n, h * w * c)  # a view: the rows are contiguous (h, w, c)
        return torch.index_select(flat, 0, rows).view(-1, h, w, c).permute(0, 3, 1, 2)
    if not batch.is_contiguous():  # no 2-D view without copying the whole batch
        return batch[rows]
    return torch.index_select(batch.view(batch.shape[0], -1), 0, rows).view(-1, *batch.shape[1:])


# ----- the PPO loss of one minibatch --------------------------------------------------------------------------------
@dataclass
class RolloutBatch:
    """One update's rollout, flattened to rows (this rank's envs x steps); laterals: the frozen columns' activations."""
    obs: torch.Tensor
    laterals: list[torch.Tensor] | None
    actions: torch.Tensor
    logprobs: torch.Tensor
    old_logits: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor


def ppo_loss(model: PNN, batch: RolloutBatch, rows: torch.Tensor, kl_coeff: float, args: Args
             ) -> tuple[torch.Tensor, dict]:
    """RLlib's PPO loss, the mean over `rows` (eq. 2.31 with the clipped surrogate), and its parts as floats."""
    laterals = [take_rows(h, rows) for h in batch.laterals] if batch.laterals is not None else None
    logits, new_value = model(take_rows(batch.obs, rows), laterals=laterals)
    new_logp_all = torch.log_softmax(logits, -1)
    new_logprob = new_logp_all.gather(1, batch.actions[rows, None]).squeeze(1)
    entropy = -(new_logp_all.exp() * new_logp_all).sum(-1)
    logratio = new_logprob - batch.logprobs[rows]
    ratio = logratio.exp()
    old_logp_all = torch.log_softmax(batch.old_logits[rows], -1)
    kl = (old_logp_all.exp() * (old_logp_all - new_logp_all)).sum(-1)  # KL(old || new), exact

    mb_adv = batch.advantages[rows]
    # eq. 2.29-2.30: the clipped surrogate (negated: a loss)
    pg_loss = -torch.min(mb_adv * ratio, mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
    # RLlib (Ray 1.x) value clipping: the new value may move at most vf_clip from the old one
    old_values, returns = batch.values[rows], batch.returns[rows]
    v_clipped = old_values + (new_value - old_values).clamp(-args.vf_clip, args.vf_clip)
    v_loss = torch.max((new_value - returns) ** 2, (v_clipped - returns) ** 2).mean()
    # eq. 2.31's penalty beta_k KL(old || new) on top of the clipped surrogate, as RLlib's loss
    loss = pg_loss + kl_coeff * kl.mean() + args.vf_coef * v_loss - args.ent_coef * entropy.mean()
    with torch.no_grad():
        stats = {"kl": kl.mean().item(), "policy_loss": pg_loss.item(), "value_loss": v_loss.item(),
                 "entropy": entropy.mean().item(), "approx_kl": ((ratio - 1) - logratio).mean().item(),
                 "clipfrac": ((ratio - 1.0).abs() > args.clip_coef).float().mean().item(), "loss": loss.item()}
    return loss, stats



# ----- device and the torchrun split --------------------------------------------------------------------------------
def training_device(args: Args, ranks: Ranks) -> torch.device:
    """--device with CleanRL's --cuda: auto is cuda when there is a GPU and --cuda, else cpu."""
    if args.device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise SystemExit(f"error: --device {args.device!r}: expected auto, cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise SystemExit(f"error: --device {args.device!r}: expected auto, cpu, cuda or cuda:N")
    if device.type == "cuda" and not args.cuda:
        raise SystemExit(f"error: --device {args.device} contradicts --no-cuda (which is --device cpu)")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"error: --device {args.device}: CUDA is not available on this machine")
    if device.index is not None and ranks.distributed:
        raise SystemExit(f"error: --device {args.device} under torchrun: each process takes the GPU of its "
                         f"LOCAL_RANK, expected --device cuda (or auto)")
    return device


def check_split(args: Args, ranks: Ranks) -> None:
    """--num-envs is the global count: each rank steps num_envs / world_size of them, and each rank's share of
    a minibatch is minibatch_size / world_size rows, so the batch and minibatch mean what they mean in one process."""
    if args.num_envs % ranks.world_size:
        raise SystemExit(f"error: --num-envs {args.num_envs} is the number of envs over all {ranks.world_size} "
                         f"torchrun processes and must divide by {ranks.world_size} (WORLD_SIZE)")
    local_batch = args.num_envs // ranks.world_size * args.num_steps
    if local_batch % args.num_minibatches:
        raise SystemExit(f"error: --num-minibatches {args.num_minibatches} must divide each torchrun process's batch "
                         f"of {args.num_envs // ranks.world_size} envs x {args.num_steps} steps = {local_batch} "
                         f"(--num-envs {args.num_envs} over WORLD_SIZE {ranks.world_size})")



# ----- setup: stage inputs, process, envs, model, run folder --------------------------------------------------------
@dataclass
class Stage:
    """What the flags (or the resumed run) ask for, checked against each other before anything is built."""
    args: Args  # with a resume's saved flags and --add-column resolved
    mode: str  # base, continued_base, memento_pnn, memento, pnn_normal or fresh_memento
    env_id: str
    resume_ckpt: dict | None  # --resume's latest.pt
    parent: dict | None  # --init-checkpoint's checkpoint (a new stage; a resume was checked when its run started)
    parent_sha256: str | None
    source_env: dict | None  # the env the checkpoint (resumed or parent) was trained on
    buffer_sha256: str | None
    foreign_buffer: bool | None  # the buffer was not made from the parent (--allow-foreign-buffer)
    optimizer_start: str  # new, continued (the parent's Adam state and beta) or reset (--reset-optimizer)


def stage_inputs(args: Args, ranks: Ranks) -> Stage:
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
        mode = stage_mode(args.init_checkpoint, args.memento_buffer, args.add_column)
    # args.json and the checkpoints hold what --add-column resolved to (None: a base run, no column to add)
    args = replace(args, add_column=None if mode in ("base", "fresh_memento") else mode in MODES_WITH_A_NEW_COLUMN)
    # a fresh Adam and beta = --kl-coeff, or the parent's when its last column keeps training (issue 20.4)
    optimizer_start = ("new" if resume_ckpt is not None or mode not in ("continued_base", "memento")
                       else "reset" if args.reset_optimizer else "continued")
    return Stage(args, mode, env_id, resume_ckpt, parent, parent_sha256, source_env, buffer_sha256, foreign_buffer,
                 optimizer_start)


def seed_and_place(args: Args, ranks: Ranks) -> tuple[Ranks, torch.device]:
    """Seed python, numpy and torch (each rank its own stream; one process: --seed), pick the device and, under
    torchrun, join the process group."""
    python_seed, numpy_seed, torch_seed = rank_seeds(args.seed, ranks.rank, ranks.distributed)
    random.seed(python_seed)
    np.random.seed(numpy_seed)
    torch.manual_seed(torch_seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = training_device(args, ranks)
    if ranks.distributed:
        ranks = start_ranks(ranks, cuda=device.type == "cuda")
        device = ranks.device
    return ranks, device


def make_envs(args: Args, env_id: str, ranks: Ranks):
    """This rank's envs (memento_env.make_vector_env: the game's backend, with the Memento resets of
    --memento-buffer)."""
    num_envs = args.num_envs // ranks.world_size
    # MinAtar's benchmark settings go only to MinAtar ids (an Atari env takes no such arguments)
    minatar = (dict(sticky_action_prob=args.minatar_sticky_action_prob,
                    difficulty_ramping=args.minatar_difficulty_ramping) if env_id.startswith("MinAtar/") else {})
    # every rank resets into states of the same buffer file; env seeds seed + rank * num_envs keep each env's
    # stream distinct (CartPole seeds env i with seed + i); the node's cores are shared by its ranks' emulators
    workers = {} if not ranks.distributed or not is_atari_id(env_id) else {
        "num_workers": max(1, min(num_envs, (os.cpu_count() or 1) // ranks.local_world_size))}
    return make_vector_env(env_id, num_envs, args.seed + ranks.rank * num_envs, memento_buffer=args.memento_buffer,
                           episodic_life=True, clip_rewards=args.clip_rewards,
                           max_episode_frames=args.max_episode_frames, **minatar, **workers)


def build_model(stage: Stage, envs, device: torch.device) -> PNN:
    """A new base model, the parent's (continued), or the parent's extended by a column (the earlier ones frozen)."""
    args = stage.args
    obs_shape, num_actions = envs.single_observation_space.shape, int(envs.single_action_space.n)
    expect = {"obs_shape": obs_shape, "num_actions": num_actions}
    if stage.resume_ckpt is not None:
        model = PNN.from_checkpoint(stage.resume_ckpt, expect=expect)
    elif stage.parent is not None:
        model = PNN.from_checkpoint(stage.parent, expect=expect)
        if stage.mode in MODES_WITH_A_NEW_COLUMN:
            model.add_column(seed=args.seed, alpha_init=args.alpha_init)  # Sec. 3.1: alpha in {1, 0.1, 0.01}
    else:
        model = PNN(obs_shape, num_actions, 1, args.alpha_init, args.mlp_hidden, seed=args.seed)
    return model.to(device)


def build_optimizer(stage: Stage, model: PNN) -> tuple[torch.optim.Adam, float]:
    """Adam over the trainable (last) column, and beta: fresh ones, or the parent's when the column goes on."""
    args = stage.args
    # built after add_column, so that it holds the new column; fused: one kernel per step for all parameters
    # (half the optimizer time of the per-tensor loop on CPU)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=args.learning_rate, eps=1e-5, fused=True)
    kl_coeff = args.kl_coeff
    if stage.optimizer_start == "continued":  # the same column's Adam moments, step count and beta go on
        optimizer.load_state_dict(continued_optimizer_state(stage.parent, model, args.init_checkpoint))
        for group in optimizer.param_groups:  # the parent's lr came with its state: this run's is the flag's
            group["lr"] = args.learning_rate
        kl_coeff = continued_kl_coeff(stage.parent, args.init_checkpoint)
    return optimizer, kl_coeff


def new_lineage(stage: Stage, kl_coeff: float) -> dict:
    """Where this run's model and data come from (kept in every checkpoint; a resume keeps its run's)."""
    return {"mode": stage.mode, "parent_checkpoint": stage.args.init_checkpoint,
            "parent_checkpoint_sha256": stage.parent_sha256,
            "memento_buffer": stage.args.memento_buffer, "memento_buffer_sha256": stage.buffer_sha256,
            "foreign_buffer": stage.foreign_buffer,
            # continued: the parent's Adam state and beta; reset (--reset-optimizer) or new: fresh ones
            "optimizer_and_kl_coeff": stage.optimizer_start, "kl_coeff_start": kl_coeff,
            "parent_lineage": stage.parent.get("lineage") if stage.parent else None}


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


def new_run_dir(args: Args, env_id: str, ranks: Ranks) -> Path:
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
    """Rank 0's wandb run (the resumed run's id, if any; x axis global_step); None on the other ranks."""
    if not ranks.is_main:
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


@dataclass
class Run:
    """One training run's parts, built once by start_run and shared by the phases of every update."""
    args: Args
    mode: str
    env_id: str
    ranks: Ranks
    device: torch.device
    envs: object  # memento_env.make_vector_env's vector env
    model: PNN
    optimizer: torch.optim.Adam
    trainable: list[torch.nn.Parameter]  # the last column's parameters, the ones Adam steps
    frozen_columns: list[dict]  # the earlier columns' state_dicts at the start (checked unchanged at the end)
    lineage: dict
    run_dir: Path
    state: dict  # new_train_state's fields
    recent_scores: collections.deque  # the last --score-window-episodes game scores (the smoothed score)
    metrics: MetricsLog
    wandb_run: object  # None on ranks other than 0
    latest_update: int | None  # the update latest.pt holds (None: none written yet)

    @property
    def column(self) -> int:  # 1-based number of the trained column
        return self.model.num_columns

    @property
    def num_envs(self) -> int:  # this rank's envs (all of them in one process)
        return self.args.num_envs // self.ranks.world_size

    @property
    def num_updates(self) -> int:
        return self.args.total_timesteps // self.args.batch_size

    def log(self, *lines, **kwargs) -> None:  # progress lines from rank 0 only
        if self.ranks.is_main:
            print(*lines, **kwargs)


def start_run(stage: Stage, ranks: Ranks, device: torch.device, envs) -> Run:
    """The model, Adam and the run folder (new, or the resumed one), args.json, wandb and metrics.jsonl."""
    args = stage.args
    if stage.source_env is not None:
        check_same_game(stage.source_env, envs.env_info, where=args.resume or args.init_checkpoint)
    model = build_model(stage, envs, device)
    frozen_columns = [{k: v.clone() for k, v in c.state_dict().items()} for c in model.columns[:-1]]
    optimizer, kl_coeff = build_optimizer(stage, model)
    lineage = new_lineage(stage, kl_coeff)
    state = new_train_state(kl_coeff)
    if stage.resume_ckpt is not None:
        run_dir, lineage = resume_run(stage, ranks, optimizer, state)
    else:
        run_dir = new_run_dir(args, stage.env_id, ranks)
    if ranks.is_main:
        atomic_write(run_dir / "args.json", lambda f: f.write(json.dumps(asdict(args), indent=2).encode()))
    wandb_run = start_wandb(stage, ranks, run_dir, state, model.num_columns, lineage, envs.env_info)
    metrics = MetricsLog(run_dir / "metrics.jsonl" if ranks.is_main else None, wandb_run)
    return Run(args, stage.mode, stage.env_id, ranks, device, envs, model, optimizer,
               list(model.trainable_parameters()), frozen_columns, lineage, run_dir, state,
               collections.deque(state["recent_scores"], maxlen=args.score_window_episodes), metrics, wandb_run,
               latest_update=state["update"] if stage.resume_ckpt is not None else None)


def announce(run: Run, stage: Stage) -> None:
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


def save(run: Run, name: str) -> None:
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


# ----- one update: rollout, GAE, PPO epochs -------------------------------------------------------------------------
@dataclass
class Rollout:
    """One update's rollout storage, (num_steps, num_envs, ...); reused by every update."""
    obs: torch.Tensor
    actions: torch.Tensor
    old_logits: torch.Tensor  # the rollout policy's logits (its log-probabilities and the exact KL come from them)
    rewards: torch.Tensor
    dones: torch.Tensor
    values: torch.Tensor
    # per layer, the frozen columns' activations (concatenated) over the whole batch, rows as batch.obs's:
    # kept from the rollout for every epoch; allocated at the first step (None: column 1 has no laterals)
    laterals: list[torch.Tensor] | None = None


def new_rollout(args: Args, num_envs: int, obs_shape: tuple[int, ...], num_actions: int,
                device: torch.device) -> Rollout:
    if len(obs_shape) == 3:  # frames stored channels-last, the convs' layout: no conversion per minibatch
        c, h, w = obs_shape
        obs = torch.zeros((args.num_steps, num_envs, h, w, c), dtype=torch.uint8, device=device
                          ).permute(0, 1, 4, 2, 3)
    else:
        obs = torch.zeros((args.num_steps, num_envs, *obs_shape), device=device)
    actions = torch.zeros((args.num_steps, num_envs), dtype=torch.long, device=device)
    old_logits = torch.zeros((args.num_steps, num_envs, num_actions), device=device)
    rewards, dones, values = (torch.zeros((args.num_steps, num_envs), device=device) for _ in range(3))
    return Rollout(obs, actions, old_logits, rewards, dones, values)


def first_observations(run: Run, stage: Stage) -> torch.Tensor:
    """The games a resumed run left (latest.pt holds all ranks' envs in order), else fresh resets."""
    ckpt = stage.resume_ckpt
    if ckpt is not None and ckpt.get("env_states"):
        mine = ckpt["env_states"][run.ranks.rank * run.num_envs:(run.ranks.rank + 1) * run.num_envs]
        next_obs_np = run.envs.restore_states(list(range(run.num_envs)), env_states_from_checkpoint(mine))
    else:
        next_obs_np, _ = run.envs.reset(seed=run.args.seed + run.ranks.rank * run.num_envs)
    return torch.as_tensor(next_obs_np, device=run.device).clone()


def collect_rollout(run: Run, rollout: Rollout, next_obs: torch.Tensor) -> tuple[torch.Tensor, list[tuple]]:
    """--num-steps agent steps in each env with the trained column. Returns the observation after the last step
    and this rank's games that ended: (global_step, return, score, length)."""
    args, num_envs, state = run.args, run.num_envs, run.state
    run.model.eval()
    finished = []
    for step in range(args.num_steps):
        rollout.obs[step] = next_obs
        with torch.no_grad():
            # the frozen columns' activations: for this step's action, and kept for every epoch
            logits, value, laterals = run.model.forward_with_laterals(rollout.obs[step])
            # = Categorical(logits).sample() without the distribution object's checks (~1 ms a step)
            action = torch.multinomial(torch.softmax(logits, -1), 1).squeeze(1)
            if laterals is not None:
                if rollout.laterals is None:
                    rollout.laterals = [torch.empty(
                        (num_envs * args.num_steps, *h.shape[1:]), device=run.device,
                        memory_format=torch.channels_last if h.dim() == 4 else torch.contiguous_format)
                        for h in laterals]
                rows = slice(step * num_envs, (step + 1) * num_envs)  # = rows of batch.obs
                for h, store in zip(laterals, rollout.laterals):
                    store[rows] = h
        rollout.actions[step], rollout.values[step], rollout.old_logits[step] = action, value, logits
        next_obs_np, reward, terminated, truncated, infos = run.envs.step(action.cpu().numpy())
        state["global_step"] += args.num_envs  # agent steps over all ranks
        next_obs = torch.as_tensor(next_obs_np, device=run.device)  # a fresh array from the vector env
        rollout.rewards[step] = torch.as_tensor(reward, device=run.device, dtype=torch.float32)
        rollout.dones[step] = torch.as_tensor(np.logical_or(terminated, truncated), device=run.device,
                                              dtype=torch.float32)
        if "episode" in infos:
            episode = infos["episode"]
            for i in np.flatnonzero(infos["_episode"]):
                finished.append((state["global_step"], float(episode["r"][i]), float(episode["score"][i]),
                                 int(episode["l"][i])))
    return next_obs, finished


def record_games(run: Run, finished: list[tuple]) -> None:
    """Every rank's finished games, in step order (rank by rank within a step), into the smoothed score, the
    plateau rule's input and metrics.jsonl: all ranks then hold the same smoothed score, so best.pt, the plateau
    and the stop decision agree."""
    games = sorted(((g, r) for r, mine in enumerate(all_gather(run.ranks, finished)) for g in mine),
                   key=lambda game: game[0][0])
    for (step_of_end, episodic_return, score, length), rank in games:
        run.recent_scores.append(score)
        run.state["game_steps"].append(step_of_end)
        run.state["game_scores"].append(score)
        run.state["episodes"] += 1
        run.metrics.log(step_of_end, {"charts/episodic_return": episodic_return, "charts/game_score": score,
                                      "charts/episodic_length": length,
                                      **({"rank": rank} if run.ranks.distributed else {})})


def rollout_batch(run: Run, rollout: Rollout, next_obs: torch.Tensor) -> RolloutBatch:
    """The rollout as rows for SGD, with GAE advantages (standardised over all ranks' rows) and value targets."""
    args = run.args
    # log pi_old(a|s) of the whole fragment in one op (not one per step)
    logprobs = torch.log_softmax(rollout.old_logits, -1).gather(2, rollout.actions[..., None]).squeeze(2)
    # GAE (the frame-cap truncation is treated as an episode end, as in CleanRL)
    with torch.no_grad():
        next_value = run.model(next_obs)[1]
    advantages, returns = compute_gae(rollout.rewards, rollout.values, rollout.dones, next_value, args.gamma,
                                      args.gae_lambda)
    b_advantages = advantages.reshape(-1)
    if args.norm_adv:  # RLlib standardises over the whole train batch (all ranks' rows)
        mean, std = global_mean_std(b_advantages, run.ranks)
        b_advantages = (b_advantages - mean) / (std + 1e-8)
    # frames stay channels-last through every gather (a view); the frozen columns' activations from the rollout
    # serve every epoch (no recomputation)
    return RolloutBatch(obs=rollout.obs.reshape(-1, *rollout.obs.shape[2:]), laterals=rollout.laterals,
                        actions=rollout.actions.reshape(-1), logprobs=logprobs.reshape(-1),
                        old_logits=rollout.old_logits.reshape(-1, rollout.old_logits.shape[-1]),
                        advantages=b_advantages, returns=returns.reshape(-1), values=rollout.values.reshape(-1))


def ppo_update(run: Run, batch: RolloutBatch) -> tuple[list[float], dict[str, list[float]]]:
    """--update-epochs passes of SGD over the batch in --num-minibatches minibatches; returns the last epoch's
    per-minibatch KL and loss parts (the KL adaptation and the logged losses read them)."""
    args, model, optimizer = run.args, run.model, run.optimizer
    batch_size = run.num_envs * args.num_steps
    minibatch_size = args.minibatch_size // run.ranks.world_size  # this rank's share, of its own rows
    model.train()
    for epoch in range(args.update_epochs):
        epoch_kls, epoch_stats = [], collections.defaultdict(list)
        for mb in torch.randperm(batch_size, device=run.device).split(minibatch_size):
            loss, stats = ppo_loss(model, batch, mb, run.state["kl_coeff"], args)
            optimizer.zero_grad()
            loss.backward()
            average_gradients(run.trainable, run.ranks)  # every rank steps Adam with the same gradient
            if args.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(run.trainable, args.max_grad_norm)
            optimizer.step()

            epoch_kls.append(stats["kl"])
            for k, v in stats.items():
                if k != "kl":
                    epoch_stats[k].append(v)
    return epoch_kls, epoch_stats


# ----- bookkeeping after an update: metrics, best.pt, plateau, candidates -------------------------------------------
def last_epoch_means(ranks: Ranks, epoch_kls: list[float], epoch_stats: dict[str, list[float]]
                     ) -> tuple[float, dict]:
    """The last epoch's mean KL (RLlib's sampled KL, which beta follows) and mean loss parts, over all ranks (every
    rank ran as many minibatches of the same size)."""
    means = all_mean(ranks, [float(np.mean(epoch_kls))] + [float(np.mean(v)) for v in epoch_stats.values()])
    return means[0], {f"losses/{k}": v for k, v in zip(epoch_stats, means[1:])}


def update_metrics(run: Run, losses: dict, measured_kl: float, kl_coeff_used: float, explained_var: float,
                   sps: int, seconds: dict, smoothed: float | None) -> dict:
    """The update's metrics record: losses, KL and beta, speed, the new column's alphas, the smoothed score."""
    metrics = {**losses, "losses/explained_variance": explained_var, "ppo/kl": measured_kl,
               "ppo/kl_coeff": kl_coeff_used, "charts/learning_rate": run.optimizer.param_groups[0]["lr"],
               "charts/SPS": sps, "pnn/column": run.column, **{f"perf/{k}_seconds": v for k, v in seconds.items()}}
    for name, p in run.model.columns[-1].named_parameters():
        if name.endswith("alpha"):
            for t, a in enumerate(p.detach().cpu().tolist()):
                metrics[f"pnn/alpha/{name[:-len('.alpha')]}/from_column_{t + 1}"] = a
    if smoothed is not None:
        metrics["charts/smoothed_game_score"] = smoothed
    return metrics


def save_best(run: Run, smoothed: float | None) -> None:
    """best.pt at a new maximum of the smoothed score, from a full window only (a handful of early games is noise)."""
    state = run.state
    if len(run.recent_scores) == run.args.score_window_episodes:
        if smoothed > state["best_score"]:  # strict: best.pt is the EARLIEST update at the max (Fig. 3.2a)
            state["best_score"], state["best_update"] = smoothed, state["update"]
            save(run, "best.pt")


def check_plateau(run: Run, metrics: dict) -> bool:
    """The plateau rule at each window boundary this update passed (Fig. 3.2a, tested instead of by eye), its
    checks into `metrics`; True when it detects the plateau now and --stop-on-plateau asks to stop."""
    args, state = run.args, run.state
    min_games = args.plateau_min_games or args.score_window_episodes
    stop = False
    for boundary in check_boundaries(state["global_step"] - args.batch_size, state["global_step"],
                                     args.plateau_window_steps):
        check = plateau_check(state["game_steps"], state["game_scores"], boundary, args.plateau_window_steps,
                              min_games, args.plateau_min_improvement)
        state["plateau_checks"].append(asdict(check))
        metrics.update({f"plateau/{k}": (float(v) if isinstance(v, bool) else v)
                        for k, v in asdict(check).items() if v is not None})
        if state["plateau_step"] is None and plateau_reached(state["plateau_checks"]):
            state["plateau_step"] = state["global_step"]
            metrics["plateau/plateau_step"] = state["plateau_step"]
            run.log(f"plateau detected at step {state['plateau_step']:,}: mean game score "
                    f"{check.mean_recent:.1f} over the {check.games_recent} games of the last "
                    f"{args.plateau_window_steps:,} agent steps, {check.mean_previous:.1f} before "
                    f"(improvement {check.improvement:+.1%}, 95% upper bound {check.upper_bound:+.1%} < "
                    f"{args.plateau_min_improvement:.1%}, the second check in a row); best smoothed "
                    f"{state['best_score']:.1f} (update {state['best_update']})", flush=True)
            stop = args.stop_on_plateau
    return stop


def save_candidate(run: Run, smoothed: float | None) -> None:
    """A candidate checkpoint at each --candidate-every-steps multiple this update passed, for the independent
    evaluation that chooses the next stage's start."""
    args, state = run.args, run.state
    every = args.plateau_window_steps if args.candidate_every_steps == 0 else args.candidate_every_steps
    if every > 0 and state["global_step"] // every > (state["global_step"] - args.batch_size) // every:
        state["candidates"].append({"path": candidate_name(state["global_step"]), "global_step": state["global_step"],
                                    "update": state["update"], "smoothed_game_score": smoothed})
        save(run, candidate_name(state["global_step"]))


def progress_line(run: Run, smoothed: float | None, sps: int, measured_kl: float, kl_coeff_used: float,
                  eta_seconds: float) -> str:
    state = run.state
    return (f"update {state['update']}/{run.num_updates} | step {state['global_step']:,} | score "
            f"{'-' if smoothed is None else f'{smoothed:.1f}'} (mean of last {len(run.recent_scores)}/"
            f"{run.args.score_window_episodes} ep, {state['episodes']} ep done) | SPS {sps} | "
            f"kl {measured_kl:.4f} beta {kl_coeff_used:.3g} | ETA {format_duration(eta_seconds)}")


def finish(run: Run, stop: StopFlag, losses: dict, session_steps: int, session_seconds: float) -> dict:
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


# ----- training -----------------------------------------------------------------------------------------------------
def train(args: Args) -> dict:
    """Train the run the flags describe (or continue --resume's) and return its summary."""
    keep_freed_memory()
    ranks = ranks_from_env()  # under torchrun: this process's rank; else one process (nothing changes)
    stage = stage_inputs(args, ranks)
    args = stage.args
    ranks, device = seed_and_place(args, ranks)
    envs = make_envs(args, stage.env_id, ranks)
    previous_threads = torch.get_num_threads()
    try:
        if args.torch_threads > 0:
            torch.set_num_threads(args.torch_threads)
        run = start_run(stage, ranks, device, envs)
        state = run.state
        rollout = new_rollout(args, run.num_envs, envs.single_observation_space.shape,
                              int(envs.single_action_space.n), device)
        next_obs = first_observations(run, stage)
        announce(run, stage)
        # torchrun forwards a signal to its workers that SLURM sends them as well: there only SIGINT twice aborts
        stop = StopFlag(repeated_sigterm_aborts=not ranks.distributed)
        start_time, start_step = time.time(), state["global_step"]
        losses: dict = {}
        update_times = collections.deque(maxlen=ETA_WINDOW_UPDATES)
        at_update_boundary = True  # False while an update is half done: such a state is never written
        try:
            while state["update"] < run.num_updates and not stop_agreed(stop, ranks):
                at_update_boundary = False
                state["update"] += 1
                update_start = time.time()
                if args.anneal_lr:
                    run.optimizer.param_groups[0]["lr"] = args.learning_rate * (
                        1.0 - (state["update"] - 1) / run.num_updates)

                next_obs, finished = collect_rollout(run, rollout, next_obs)
                record_games(run, finished)
                rollout_seconds = time.time() - update_start
                batch = rollout_batch(run, rollout, next_obs)
                epoch_kls, epoch_stats = ppo_update(run, batch)
                sgd_seconds = time.time() - update_start - rollout_seconds

                # beta after the update: RLlib's rule or eq. 2.32 (--kl-adaptation)
                measured_kl, losses = last_epoch_means(ranks, epoch_kls, epoch_stats)
                kl_coeff_used = state["kl_coeff"]
                state["kl_coeff"] = KL_ADAPTATION[args.kl_adaptation](kl_coeff_used, measured_kl, args.kl_target)

                # bookkeeping: the update's metrics, best.pt, the plateau rule, a candidate, latest.pt
                explained_var = global_explained_variance(batch.values, batch.returns, ranks)
                sps = int((state["global_step"] - start_step) / (time.time() - start_time))
                smoothed = float(np.mean(run.recent_scores)) if run.recent_scores else None
                metrics = update_metrics(run, losses, measured_kl, kl_coeff_used, explained_var, sps,
                                         {"update": time.time() - update_start, "rollout": rollout_seconds,
                                          "sgd": sgd_seconds}, smoothed)
                save_best(run, smoothed)
                if check_plateau(run, metrics):
                    stop.requested = True
                save_candidate(run, smoothed)
                run.metrics.log(state["global_step"], metrics)
                if state["update"] % args.save_every_updates == 0:
                    save(run, "latest.pt")
                at_update_boundary = True

                update_times.append(time.time() - update_start)
                eta = (run.num_updates - state["update"]) * float(np.mean(update_times))
                run.log(progress_line(run, smoothed, sps, measured_kl, kl_coeff_used, eta), flush=True)
        finally:
            stop.restore()
            if at_update_boundary:  # at exit, first Ctrl-C included: the next run can --resume from it
                save(run, "latest.pt")
            else:  # aborted mid-update (second Ctrl-C, crash): a half-done update is never written
                kept = ("no latest.pt yet" if run.latest_update is None
                        else f"latest.pt keeps update {run.latest_update}")
                print(f"aborted in update {state['update']}: not saved, {kept}", file=sys.stderr, flush=True)
            run.metrics.close()
            if run.wandb_run is not None:
                run.wandb_run.finish()
        return finish(run, stop, losses, state["global_step"] - start_step, time.time() - start_time)
    finally:
        envs.close()
        torch.set_num_threads(previous_threads)
        leave_ranks(ranks)


# ----- command line: --help in Args' sections, the flags flat as CleanRL's (cli.py) ---------------------------------
# the first field of each section of Args (as its comments divide it) -> the --help group it opens and its title
HELP_SECTIONS = {"exp_name": ("run", "Run, logging and hardware"),
                 "env_id": ("stage", "Game and stage inputs (the six modes: base, fresh Memento, continued base, "
                                     "Memento-PNN, Memento, PNN on the normal game; see the description above)"),
                 "learning_rate": ("ppo", "PPO: Table 4.1 and RLlib's Atari PPO, as the thesis ran it"),
                 "save_every_updates": ("checkpoints", "Checkpoints and plateau")}
# what a flag does when it is not given, for --help instead of "(default: None)"
HELP_UNSET = {"run_name": "{env_id}__{exp_name}__{seed}__{unix time}, as CleanRL",
              "wandb_entity": "your wandb default entity", "wandb_group": "none", "wandb_job_type": "none",
              "env_id": "the checkpoint's (or the buffer's) game, else BreakoutNoFrameskip-v4",
              "init_checkpoint": "none: a fresh network (the base agent, or fresh Memento with --memento-buffer)", "memento_buffer": "none: the normal game",
              "resume": "none: a new run", "max_grad_norm": "off, as in the thesis",
              "add_column": "yes with --memento-buffer (Memento-PNN), no without (base final)",
              "plateau_min_games": "--score-window-episodes"}
METAVARS = {"run_name": "NAME", "wandb_entity": "STR", "wandb_group": "STR", "wandb_job_type": "STR",
            "env_id": "ID", "init_checkpoint": "PATH", "memento_buffer": "PATH", "resume": "PATH",
            "max_grad_norm": "FLOAT", "device": "{auto,cpu,cuda,cuda:N}", "plateau_min_games": "INT"}
# --add-column / --no-add-column: two flags for one field of three values (unset: what --memento-buffer implies)
FLAG_PAIRS = {"add_column": "keep training --init-checkpoint's last column (see --add-column)"}
# CleanRL's --track: a command-line spelling of --wandb-mode online, not a field of Args (shown before it)
EXTRA_FLAGS = {"track": ("wandb_mode", "CleanRL's --track: the same as --wandb-mode online")}


def parse_args(argv: list[str] | None = None) -> Args:
    """The command line as Args (tyro, with the module docstring as the description)."""
    # the description is the docstring up to its last paragraph, which is for readers of the code
    parsed = tyro.cli(cli.sectioned(Args, HELP_SECTIONS, HELP_UNSET, METAVARS, flag_pairs=FLAG_PAIRS,
                                    extra_flags=EXTRA_FLAGS),
                      args=argv, description=__doc__.split("\nRead top to bottom")[0])
    flat = cli.flatten(parsed)
    flat["add_column"] = cli.flag_pair(flat, "add_column", "error: --add-column adds a new column, --no-add-column "
                                                           "keeps training the last one: pass one")
    if flat.pop("track"):
        if flat["wandb_mode"] == "disabled":
            raise SystemExit("error: --track logs to wandb online, --wandb-mode disabled turns it off: pass one")
        flat["wandb_mode"] = "online"
    return Args(**flat)



if __name__ == "__main__":
    try:
        result = train(parse_args())
    except ValueError as e:  # one-line errors from checkpoint / buffer / env validation
        raise SystemExit(f"error: {e}")
    except KeyboardInterrupt:  # second Ctrl-C: train() said what latest.pt holds; no traceback
        sys.exit(130)
    sys.exit(130 if result["interrupted"] else 0)
