"""PPO trainer for the base, Memento and Memento-PNN agents (thesis Sec. 3.3, 4.1.4), in the style of CleanRL.

One script, eight modes, chosen by flags:
    base agent      python ppo_pnn_memento.py --env-id BreakoutNoFrameskip-v4
    fresh Memento   python ppo_pnn_memento.py --memento-buffer b1.npz      (a new network, no laterals: the control)
    fresh wide      python ppo_pnn_memento.py --memento-buffer b1.npz --capacity-of-column 2
                                           (the same, as many trainable weights as Memento-PNN's column: width)
    continued base  python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt
    Memento-PNN     python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --memento-buffer b1.npz
    Memento agent   python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --memento-buffer b1.npz --no-add-column
    PNN on normal   python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --add-column
    PNN, untrained  python ppo_pnn_memento.py --init-checkpoint runs/c1/best.pt --memento-buffer b1.npz \
                        --untrained-earlier-columns   (Memento-PNN reading a never-trained column: what transfers)

The continued base and the Memento agent continue the checkpoint's Adam state and KL coefficient
(--reset-optimizer restarts them); a new column starts a fresh Adam over its own parameters.

Defaults are Table 4.1 plus the RLlib Atari PPO settings the thesis ran with. Under torchrun (torchrun
--nproc-per-node G ppo_pnn_memento.py ...) each of the G processes steps num_envs / G of the envs and the
gradients are averaged over them: the batch, the minibatch and every default mean what they mean in one process.

Read top to bottom: Args; the pure pieces (GAE, the KL rules); the PPO loss; setup (envs, model, Adam); one
update's phases (rollout, GAE, the PPO epochs) and what follows it (metrics, best.pt, the plateau check,
candidates); train(), the loop that calls them; the command line. Elsewhere, each in one file of training/: the
plateau rule (plateau.py); the run's bookkeeping (run_bookkeeping.py: what stage inputs and resumes may combine, the
run folder, checkpoints, wandb, the opening and closing lines); the torchrun collectives and the device (ranks.py: in
one process each collective is a no-op).
"""

from __future__ import annotations

import collections
import ctypes
import json
import os
import random
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # waiting OpenMP threads sleep, not spin: shared cores (issue 40)

import numpy as np
import torch
import tyro

from cli.sections import flag_pair, flatten, sectioned
from games.game_backends import make_vector_env
from memento_env import atomic_write, check_same_game, is_atari_id
from pnn import PNN, capacity_matched_layers
from training.plateau import check_boundaries, plateau_check, plateau_reached
from training.ranks import (Ranks, all_gather, all_mean, average_gradients, global_explained_variance, global_mean_std,
                            leave_ranks, rank_seeds, ranks_from_env, start_ranks, training_device)
from training.run_bookkeeping import (ETA_WINDOW_UPDATES, MODES_WITH_A_NEW_COLUMN, MetricsLog, Stage, StopFlag,
                                      announce, candidate_name, continued_kl_coeff, continued_optimizer_state,
                                      env_states_from_checkpoint, finish, format_duration, new_run_dir, new_train_state,
                                      resume_run, save, stage_inputs, start_wandb, stop_agreed)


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
    """torch intra-op threads (0: by network size: one for MinAtar's and an MLP's small networks, torch's default,
    one per core, for Table 4.2's Atari network; idle OpenMP threads sleep instead of spinning, so a shared machine
    keeps its speed; on an idle machine of your own, OMP_WAIT_POLICY=ACTIVE with 2 threads spins again:
    docs/usage.md, issue 40)"""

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
    capacity_of_column: int = 0
    """a fresh network (--memento-buffer, no --init-checkpoint) with its last hidden layer widened (MinAtar's fc
    128, Table 4.2's conv3 256) so that it trains as many weights as column K of a PNN with its adapters, within 1%:
    the capacity-matched control fresh_memento_wide (0: the standard widths)"""
    untrained_earlier_columns: bool = False
    """Memento-PNN (--init-checkpoint, --memento-buffer, a new column) over frozen columns reset to the
    initialisation --seed gives them, never trained (with the base's seed: the base column at step 0): the control
    random_column_pnn, whose gap to Memento-PNN is what the learned features transfer"""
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
    """the plateau rule's window: at every multiple of this many agent steps the window's per-game scores are
    compared with the window before, and a check passes when the one-sided 95% upper bound (Welch's t) of the
    relative improvement (mean_recent - mean_previous) / max(|mean_previous|, 1 point) is below
    --plateau-min-improvement; under --plateau-rule adjacent a plateau is two passing checks in a row"""
    plateau_min_improvement: float = 0.05
    """relative improvement over an earlier window that still counts as progress (and a dip, below the best)"""
    plateau_rule: Literal["adjacent", "patience"] = "patience"
    """patience: a passing check also needs the window to neither beat the best window so far by
    --plateau-min-improvement (the same bound) nor lie that far below it (a dip); adjacent: the rule before"""
    plateau_patience_windows: int = 2
    """the patience rule's plateau: this many passing checks in a row"""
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


# ----- pure pieces: GAE, KL adaptation (the plateau rule: training/plateau.py) -------------------------------------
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



# ----- setup: process, envs, model (stage inputs and the run folder: training/run_bookkeeping.py) -------------------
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
    """This rank's envs (game_backends.make_vector_env: the game's backend, with the Memento resets of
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
        if stage.mode == "random_column_pnn":  # the same columns as the parent's, as they were before training
            model.reinitialise_columns(seed=args.seed)
        if stage.mode in MODES_WITH_A_NEW_COLUMN:
            model.add_column(seed=args.seed, alpha_init=args.alpha_init)  # Sec. 3.1: alpha in {1, 0.1, 0.01}
    else:
        model = PNN(obs_shape, num_actions, 0, args.alpha_init, args.mlp_hidden)
        wide = capacity_matched_layers(model.arch, args.capacity_of_column) if args.capacity_of_column else None
        model.add_column(seed=args.seed, layers=wide)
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
            **({"capacity_of_column": stage.args.capacity_of_column} if stage.args.capacity_of_column else {}),
            **({"earlier_columns": f"untrained (the initialisation of seed {stage.args.seed})"}
               if stage.mode == "random_column_pnn" else {}),
            # continued: the parent's Adam state and beta; reset (--reset-optimizer) or new: fresh ones
            "optimizer_and_kl_coeff": stage.optimizer_start, "kl_coeff_start": kl_coeff,
            "parent_lineage": stage.parent.get("lineage") if stage.parent else None}


@dataclass
class Run:
    """One training run's parts, built once by start_run and shared by the phases of every update."""
    args: Args
    mode: str
    env_id: str
    ranks: Ranks
    device: torch.device
    envs: object  # game_backends.make_vector_env's vector env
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
        if state["plateau_step"] is None and plateau_reached(state["plateau_checks"], args.plateau_rule,
                                                             args.plateau_patience_windows):
            state["plateau_step"] = state["global_step"]
            metrics["plateau/plateau_step"] = state["plateau_step"]
            run.log(f"plateau detected at step {state['plateau_step']:,}: mean game score "
                    f"{check.mean_recent:.1f} over the {check.games_recent} games of the last "
                    f"{args.plateau_window_steps:,} agent steps, {check.mean_previous:.1f} before "
                    f"(improvement {check.improvement:+.1%}, 95% upper bound {check.upper_bound:+.1%} < "
                    f"{args.plateau_min_improvement:.1%}, the {args.plateau_rule} rule); best smoothed "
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
        # 0: one thread for the small networks (MinAtar's, an MLP's), torch's per-core default for Atari's
        threads = args.torch_threads or (0 if is_atari_id(stage.env_id) else 1)
        if threads > 0:
            torch.set_num_threads(threads)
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


# ----- command line: --help in Args' sections, the flags flat as CleanRL's (cli/sections.py) -------------------------
# the first field of each section of Args (as its comments divide it) -> the --help group it opens and its title
HELP_SECTIONS = {"exp_name": ("run", "Run, logging and hardware"),
                 "env_id": ("stage", "Game and stage inputs (the eight modes: base, fresh Memento, fresh wide, "
                                     "continued base, Memento-PNN, Memento, PNN on the normal game, PNN over "
                                     "untrained columns; see the description above)"),
                 "learning_rate": ("ppo", "PPO: Table 4.1 and RLlib's Atari PPO, as the thesis ran it"),
                 "save_every_updates": ("checkpoints", "Checkpoints and plateau")}
# what a flag does when it is not given, for --help instead of "(default: None)"
HELP_UNSET = {"run_name": "{env_id}__{exp_name}__{seed}__{unix time}, as CleanRL",
              "wandb_entity": "your wandb default entity", "wandb_group": "none", "wandb_job_type": "none",
              "env_id": "the checkpoint's (or the buffer's) game, else BreakoutNoFrameskip-v4",
              "init_checkpoint": "none: a fresh network (the base agent, or fresh Memento with --memento-buffer)",
              "memento_buffer": "none: the normal game",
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
    parsed = tyro.cli(sectioned(Args, HELP_SECTIONS, HELP_UNSET, METAVARS, flag_pairs=FLAG_PAIRS,
                                    extra_flags=EXTRA_FLAGS),
                      args=argv, description=__doc__.split("\nRead top to bottom")[0])
    flat = flatten(parsed)
    flat["add_column"] = flag_pair(flat, "add_column", "error: --add-column adds a new column, --no-add-column "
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
