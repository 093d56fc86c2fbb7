"""evaluate_memento_buffer.py — stage 2 of Memento-PNN: evaluate one PNN column on full games and write the
Memento buffer that the next column trains from (thesis Sec. 3.2.2 and 3.3.1, eqs. 3.2-3.3).

    python evaluate_memento_buffer.py --checkpoint runs/base/best.pt --output runs/base/buffer.npz
    python evaluate_memento_buffer.py --checkpoint runs/col2/best.pt --column 2 \
        --memento-buffer runs/base/buffer.npz --output runs/col2/buffer.npz
    # scale-out: N independent jobs (e.g. a SLURM array), then one merge
    python evaluate_memento_buffer.py --checkpoint ... --num-shards 4 --shard-index $i --output shard$i.npz
    python evaluate_memento_buffer.py --merge shard0.npz shard1.npz shard2.npz shard3.npz --output buffer.npz

What is recorded. Episodes are full games (no EpisodicLife termination, raw unclipped rewards); one ends at game
over or at the frame cap (counted from the episode's start state). For episode i with running return R_i(t) since
its start state (eq. 3.2), the saved Memento state is the earliest state with R_i(t) = R_i,max (eq. 3.3). The
stored state is the one *after* the step whose reward reached the maximum (with that step's frame stack, and a
game score that includes its reward), as the Memento paper's runner keeps it; a literal reading of eq. 3.3 could
also mean the state before that step. States are cloned only when R_i(t) rises
strictly above the episode's maximum so far (one `clone_states` call per step for all rising envs). R_i(0) is the
start state's own return (0 unless the reset's no-ops scored), so an episode that never rises keeps its start
state ("max at step 0": a state that carries no progress; the summary counts them). The state after an episode's
final step (game over, or the frame cap) cannot be kept: the vector env has already reset that game (SAME_STEP
autoreset), and a game-over state is no start state anyway. So R_max is taken over the states the game can
continue from; a reward on the very last step counts for the episode's score but not for R_max.

Episode accounting and sharding (why a merged buffer equals the unsharded one). Every episode has a global
index e = 0..num_episodes-1, and everything that shapes its trajectory is a function of (seed, e) alone, never of
the env slot it happens to run on or of which other episodes run beside it:
  - its start state comes from a one-game, in-process memento_env vector env (with --memento-buffer when given)
    reset with a seed drawn from (seed, e): a fresh game with that stream's no-ops/FIRE, or a uniformly sampled
    state of the earlier buffer with memento_env's own Memento-reset bookkeeping. The state carries the game's
    random stream for the rest of the episode (MinAtar: spawns and sticky actions), also from (seed, e), never a
    stored one: every episode is an independent game. The evaluator restores it into whichever env slot is free
    (`restore_states`);
  - its exploration noise (epsilon draws, random actions, --sample draws) comes from its own generator, seeded
    from (seed, e);
  - the policy is evaluated on every slot of an env group at each step (idle slots included), so the inference
    batch size never changes; with the same --num-envs, --env-groups and device the logits are bit-identical
    (on CPU a batched conv can round differently for another batch size, ~1e-9, which could flip an argmax tie).
Shard i of N evaluates the episodes with e % N == i; rows of every file are sorted by e, and the per-episode
statistics travel in the metadata, so `--merge` rebuilds exactly the unsharded buffer and summary.

Interrupts (Ctrl-C / SIGTERM). The evaluator stops, and if any episode has finished, writes the finished episodes
to `<output stem>.partial.npz` (+ `.partial.summary.json`) with `partial: true` in the provenance, after the same
restore-fidelity check; it never writes the --output path itself, so a pipeline that waits for the output never
picks up an incomplete buffer. It exits with code 130. `--merge` refuses partial files.

Which buffer a column starts from (Sec. 3.3.1, 4.2.2). Column 1 plays from fresh game starts; column k >= 2 plays
from states of the buffer it was trained on (the one its checkpoint's lineage names), given as --memento-buffer.
Evaluating column k >= 2 from fresh game starts needs --from-reset; a buffer other than the one in the lineage
needs --allow-foreign-buffer (both recorded in the provenance).

Outputs. The buffer in memento_env's format (atomic write; provenance: checkpoint path + sha256, column, policy,
seed, episodes, shard, source buffer path + sha256, created_at, and per-episode statistics) and
`<output stem>.summary.json` (score mean/median/min/max/std, R_max percentiles, truncated episodes, episodes with
the max at step 0). Bad input (checkpoint, column, buffer of another game, unwritable output, epsilon, shard)
stops with a one-line `error: ...` before any work and leaves no output file.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # waiting OpenMP threads sleep, not spin: shared cores (issue 40)

import numpy as np
import torch
import tyro

from cli.sections import flatten, sectioned
from evaluation import column_selector
from evaluation import videos
from evaluation.buffer_summary import format_summary, make_summary
from games import game_backends
from games.game_backends import check_restore_fidelity, make_vector_env
import memento_env
from memento_env import MementoBuffer, atomic_write, check_same_game, sha256_file
from pnn import PNN, load_checkpoint

TOOL = "evaluate_memento_buffer.py"
MAX_EPSILON = 0.002  # Sec. 3.3.1: epsilon-greedy with a very small epsilon < 0.002
UNIFORM_BLOCK = 1024  # exploration uniforms drawn per episode generator call (per-episode streams, vectorised use)
_signals_received: list[int] = []  # signals caught by main() while evaluating
# settings that decide which episodes a buffer holds; shards must agree on all of them to be merged
SETTING_KEYS = ("env_id", "checkpoint_sha256", "column", "policy", "epsilon", "seed", "num_episodes",
                "max_episode_frames", "source_buffer_sha256", "num_shards", "repeat_action_probability",
                "fire_after_life_loss")


class EvaluatorError(ValueError):
    """Bad input to the evaluator (one line naming the file or flag and what was expected)."""


@dataclass
class Args:
    checkpoint: str | None = None
    """checkpoint (.pt) written by ppo_pnn_memento.py; its "env" entry names the game"""
    column: int | None = None
    """PNN column to evaluate, numbered from 1"""
    num_episodes: int = 1000
    """episodes to play = Memento states to record (Sec. 3.3.1: at least 1000 for a diverse start distribution)"""
    epsilon: float = 0.001
    """epsilon-greedy: argmax of the logits w.p. 1-epsilon, a uniform random action otherwise (must be < 0.002)"""
    allow_large_epsilon: bool = False
    """allow --epsilon >= 0.002 (not the thesis's evaluation; for tests and experiments)"""
    sample: bool = False
    """sample actions from the policy's Categorical instead of epsilon-greedy (--epsilon is then not used)"""
    num_envs: int = 64
    """games played in parallel (64 = 2 inference batches of 32: ~1.3x the agent steps/s of 16 on 2 CPU cores);
    keep it (and --env-groups) fixed across shards for bit-identical logits"""
    env_groups: int = 2
    """split the games into this many vector envs that step concurrently, so the forward pass of one group
    overlaps the emulation of the others (1: step and infer in turn)"""
    seed: int = 1
    """seed of the games: episode e's start state, its game randomness (MinAtar: spawns, sticky actions) and its
    exploration come from (seed, e) only; whole-game test games need a seed no buffer or probe was made with"""
    max_episode_frames: int = 108_000
    """frame cap per episode in emulator frames (108,000 = 30 min of play); the episode is truncated there"""
    memento_buffer: str | None = None
    """earlier Memento buffer (.npz): every episode starts from a uniformly sampled state of it (column >= 2: the
    buffer the column was trained on, Sec. 4.2.2)"""
    from_reset: bool = False
    """evaluate a column >= 2 from fresh game starts instead of its training buffer's states (not Sec. 3.3.1)"""
    allow_foreign_buffer: bool = False
    """accept a --memento-buffer that is not the one the checkpoint's lineage says the column was trained on"""
    policy: Literal["column", "score", "learned"] = "column"
    """which column acts: `column` one column (--column) throughout; `score` and `learned` play whole games from
    the real start with a K-column agent, choosing the acting column per step (column_selector.py, Sec. 5.2)"""
    switch_quantile: float = 0.5
    """--policy score: context k ends at this quantile of buffer k's states' game scores"""
    context_buffers: tuple[str, ...] = ()
    """--policy score: buffers 1..K-1"""
    selector: str | None = None
    """--policy learned: the probe file written by column_selector.py for this checkpoint"""
    switch_patience: int = 10
    """--policy learned: steps the probe must name another column in a row before it acts (hysteresis)"""
    repeat_action_probability: float | None = None
    """Atari: sticky actions in these games (Machado et al. 2018: 0.25), so that games from the real start are
    independent (v4 games differ only by 1-30 no-ops); unset: as the checkpoint trained (v4: 0)"""
    fire_after_life_loss: bool = False
    """Atari: press FIRE for the agent after a lost life, as training's EpisodicLife reset does. Off as in the thesis
    (App. B: a greedy agent that never learned FIRE idles to the frame cap; epsilon escapes it); saves compute"""
    capture_video: int = 0
    """write mp4s of the first N episodes (by episode index) to <output folder>/videos/, with the acting column
    and the game score drawn on each frame"""
    output: str | None = None
    """where to write the Memento buffer (.npz); the summary goes to <stem>.summary.json beside it"""
    device: str = "auto"
    """torch device for inference: auto (cuda if available, else cpu), cpu, cuda, cuda:1, ..."""
    num_shards: int = 1
    """split the episodes into this many disjoint shards (separate jobs), joined later with --merge"""
    shard_index: int = 0
    """which shard this job evaluates, 0..num_shards-1 (episodes e with e % num_shards == shard_index)"""
    merge: tuple[str, ...] = ()
    """merge these shard buffers (all shards of one run) into --output instead of evaluating"""
    fidelity_states: int = 8
    """states restored into two emulators by the restore-fidelity check before writing"""
    torch_threads: int = 1
    """torch intra-op threads for inference (0: torch's default). 1 is fastest beside the env's worker
    processes on a small CPU: several OpenMP threads on busy cores spin and slow every forward pass down"""
    progress_interval_s: float | None = None
    """seconds between progress lines on stderr"""


# --help in sections (cli/sections.py): the first field of each section -> (group, title); what an unset flag does
HELP_SECTIONS = {"checkpoint": ("input", "What to evaluate"),
                 "num_episodes": ("episodes", "Episodes and actions (Sec. 3.3.1)"),
                 "memento_buffer": ("start", "Start states (Sec. 4.2.2)"),
                 "policy": ("whole", "Whole games with a K-column agent (column_selector.py) and videos"),
                 "output": ("output", "Output, scale-out and hardware")}
HELP_UNSET = {"checkpoint": "required, unless --merge", "column": "the checkpoint's last column",
              "memento_buffer": "none: fresh game starts", "context_buffers": "the checkpoint's lineage, by sha256",
              "selector": "none", "output": "required", "progress_interval_s": "1 on a terminal, 30 in a log file"}
METAVARS = {"checkpoint": "PATH", "column": "INT", "memento_buffer": "PATH", "selector": "PATH", "output": "PATH",
            "progress_interval_s": "SECONDS", "context_buffers": "PATH [PATH ...]", "merge": "PATH [PATH ...]"}


def parse_args(argv: list[str] | None = None) -> Args:
    """The command line as Args, --help grouped in HELP_SECTIONS (the flags stay flat)."""
    parsed = tyro.cli(sectioned(Args, HELP_SECTIONS, HELP_UNSET, METAVARS), args=argv,
                      description=__doc__.split("\n\n")[0])
    return Args(**flatten(parsed))


# ----- small helpers ------------------------------------------------------------------------------------------
def summary_path(output: str | Path) -> Path:
    return Path(output).with_suffix(".summary.json")


def partial_path(output: str | Path) -> Path:
    return Path(output).with_suffix(".partial.npz")


def check_output_path(output: str | None, flag: str = "--output") -> Path:
    """The output must be a writable .npz path in an existing folder (checked by creating a temp file there)."""
    if not output:
        raise EvaluatorError(f"{flag} is missing, expected a path ending in .npz")
    path = Path(output)
    if path.suffix != ".npz":
        raise EvaluatorError(f"{flag} {output}: expected a path ending in .npz")
    if path.is_dir():
        raise EvaluatorError(f"{flag} {output}: is a directory, expected a file path ending in .npz")
    folder = path.parent
    if not folder.is_dir():
        raise EvaluatorError(f"{flag} {output}: folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise EvaluatorError(f"{flag} {output}: folder {folder} is not writable ({e.strerror})") from None
    return path


def shard_episodes(num_episodes: int, num_shards: int, shard_index: int) -> list[int]:
    """Global episode indices of one shard: a disjoint, reproducible share (e % num_shards == shard_index)."""
    return [e for e in range(num_episodes) if e % num_shards == shard_index]


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    # exploration noise of episode e: its own stream from (seed, e), independent of slot and shard
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy=int(seed), spawn_key=(int(episode),))))


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise EvaluatorError(f"--device {device!r}: expected auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise EvaluatorError(f"--device {device}: CUDA is not available on this machine")
    return dev


# ----- start states: each episode its own game, from its own random stream --------------------------------------
def episode_game_seed(seed: int, episode: int) -> int:
    # the game stream of episode e (its start state, and for MinAtar its spawns and sticky actions): from (seed, e)
    # alone, a sibling of the exploration stream of episode_rng
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(int(episode), 1))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


class StartStates:
    """Episode e starts in the state a one-game, in-process vector env of the game's backend reaches after
    `reset(seed=episode_game_seed(seed, e))`: a fresh game with that stream's no-ops and FIRE, or the backends' one
    Memento reset, memento_env.memento_reset (a buffer state sampled by that stream; on MinAtar a fresh future from
    the same stream, never the stored RNG). So every episode is its own game, whatever --num-envs, shard or order:
    MinAtar games played one after another on one env would replay shifted copies of one random stream."""

    def __init__(self, env_id: str, seed: int, memento_buffer: str | None, env_kwargs: dict):
        self.seed = seed
        self.env = make_vector_env(env_id, 1, seed, memento_buffer=memento_buffer, num_workers=0, **env_kwargs)

    def get(self, episode: int) -> dict:
        self.env.reset(seed=episode_game_seed(self.seed, episode))
        return self.env.clone_states([0])[0]

    def close(self) -> None:
        self.env.close()


# ----- the evaluation loop (eqs. 3.2-3.3) -----------------------------------------------------------------------
@dataclass
class EpisodeResult:
    episode: int  # global episode index e
    start_state: dict  # state the episode started from
    memento_state: dict  # eq. 3.3: the earliest state with R(t) = R_max
    max_return: float  # eq. 3.2: R_max = max_t R(t) over the states the game can continue from
    max_agent_step: int  # agent steps from the start state to the Memento state (0 = the start state itself)
    episode_return: float  # R at the episode's end (return since the start state)
    score: float  # game score at the end = start state's score + return
    start_game_score: float
    agent_steps: int  # agent steps played in this episode
    frames: int  # emulator frames played in this episode
    truncated: bool  # ended by the frame cap, not by game over
    idle_agent_steps: int  # agent steps since the episode's last nonzero reward (a game idling to the frame cap)
    column_steps: list[int] | None = None  # agent steps each column acted (whole-game policies score / learned)
    switches: list[dict] | None = None  # {"agent_step", "frame", "column"} at each change of the acting column
    actions: list[int] | None = None  # the trajectory (only with record_trajectories=True; for tests)
    rewards: list[float] | None = None


@dataclass
class LoopStats:
    agent_steps: int = 0  # agent steps of episodes being evaluated (idle slots not counted)
    env_steps: int = 0  # vector-env steps (each is num_envs agent steps of work)
    wall_s: float = 0.0
    interrupted: bool = False


def select_actions(logits: torch.Tensor, u_explore: np.ndarray, u_action: np.ndarray, epsilon: float,
                   sample: bool) -> np.ndarray:
    """Epsilon-greedy (argmax w.p. 1-eps, else uniform) or a Categorical draw, from per-episode uniforms."""
    num_actions = logits.shape[1]
    if sample:
        probs = torch.softmax(logits.float(), dim=1).double().cpu().numpy()
        cdf = np.cumsum(probs, axis=1)
        # inverse-CDF draw from the Categorical with the episode's own uniform
        return np.minimum((cdf < u_action[:, None] * cdf[:, -1:]).sum(axis=1), num_actions - 1)
    greedy = logits.argmax(dim=1).cpu().numpy()
    random_actions = np.minimum((u_action * num_actions).astype(np.int64), num_actions - 1)
    return np.where(u_explore < epsilon, random_actions, greedy)


class Progress:
    """One status line on stderr, at most every `interval_s` (1 s on a terminal, 30 s in a log file)."""

    def __init__(self, total: int, enabled: bool = True, interval_s: float | None = None):
        self.total, self.enabled = total, enabled
        self.tty = sys.stderr.isatty()
        self.interval_s = (1.0 if self.tty else 30.0) if interval_s is None else float(interval_s)
        self.start = self.last = time.perf_counter()

    def update(self, done: int, score_sum: float, agent_steps: int, force: bool = False,
               column_steps: np.ndarray | None = None) -> None:
        now = time.perf_counter()
        if not self.enabled or (not force and now - self.last < self.interval_s):
            return
        self.last = now
        elapsed = max(now - self.start, 1e-9)
        mean = f"{score_sum / done:.1f}" if done else "-"
        eta = "?" if not done else str(datetime.timedelta(seconds=round(elapsed * (self.total - done) / done)))
        shares = ""
        if column_steps is not None and column_steps.sum() > 0:  # whole-game play: which columns acted so far
            shares = " | columns " + "/".join(f"{x:.2f}" for x in column_steps / column_steps.sum())
        line = (f"episodes {done}/{self.total} | mean score {mean} | {agent_steps / elapsed:,.0f} agent steps/s | "
                f"ETA {eta}{shares}")
        print(("\r" + line + " " * 4) if self.tty else line, end="" if self.tty else "\n", file=sys.stderr,
              flush=True)

    def finish(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)


class EnvGroup:
    """One vector env and the per-slot bookkeeping of the episodes running on it (eqs. 3.2-3.3)."""

    def __init__(self, envs, seed: int, record_trajectories: bool, selector=None, num_columns: int = 1,
                 frame_skip: int = 4, video_episodes: int = 0, video_dir: Path | None = None):
        n = self.n = envs.num_envs
        self.video_episodes, self.video_dir = video_episodes, video_dir  # episodes e < video_episodes are filmed
        self.frames: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.selector = selector  # None: one fixed column (the model's forward of that column alone)
        self.frame_skip = frame_skip
        self.acting = np.zeros(n, np.int64)  # the column (0-based) that chose each slot's last action
        self.column_steps = np.zeros((n, num_columns), np.int64)
        self.switches: list[list[dict]] = [[] for _ in range(n)]
        self.start_score = np.zeros(n)
        self.start_frame = np.zeros(n, np.int64)
        self.envs, self.seed, self.record = envs, seed, record_trajectories
        self.obs: np.ndarray | None = None
        self.actions = np.zeros(n, np.int64)
        self.episode = np.full(n, -1, np.int64)  # global episode index per env slot, -1 = idle
        self.ret = np.zeros(n)  # eq. 3.2: R(t), the return since the episode's start state
        self.max_ret = np.zeros(n)  # eq. 3.2: max of R over the episode so far
        self.max_step = np.zeros(n, np.int64)  # agent step of the first state reaching max_ret (eq. 3.3)
        self.steps = np.zeros(n, np.int64)
        self.last_reward_step = np.zeros(n, np.int64)  # agent step of the last nonzero reward (idle time)
        self.u_explore = np.zeros((n, UNIFORM_BLOCK))  # per-episode uniforms: exploration coin
        self.u_action = np.zeros((n, UNIFORM_BLOCK))  # per-episode uniforms: random action / Categorical draw
        self.u_next = np.zeros(n, np.int64)
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.start: list[dict | None] = [None] * n
        self.memento: list[dict | None] = [None] * n
        self.traj_actions: list[list[int]] = [[] for _ in range(n)]
        self.traj_rewards: list[list[float]] = [[] for _ in range(n)]

    @property
    def active(self) -> np.ndarray:
        return self.episode >= 0

    def _refill(self, k: int) -> None:
        self.u_explore[k] = self.rngs[k].random(UNIFORM_BLOCK)
        self.u_action[k] = self.rngs[k].random(UNIFORM_BLOCK)
        self.u_next[k] = 0

    def begin(self, slots: list[int], queue: list[int], start_states: StartStates) -> None:
        """Put the next queued episodes on `slots` (one restore_states call) and write their first obs."""
        slots = slots[:len(queue)]
        if not slots:
            return
        states = []
        for k in slots:
            e = queue.pop()
            s = start_states.get(e)
            # R_max starts at the start state: an episode that never rises keeps it ("max at step 0")
            self.episode[k], self.start[k], self.memento[k] = e, s, s
            self.ret[k] = self.max_ret[k] = float(s["episode_return"])
            self.max_step[k] = self.steps[k] = self.last_reward_step[k] = 0
            self.rngs[k] = episode_rng(self.seed, e)
            self._refill(k)
            self.start_score[k], self.start_frame[k] = float(s["start_game_score"]), int(s["frame"])
            self.column_steps[k] = 0
            self.switches[k] = []
            self.frames[k] = []
            self.traj_actions[k], self.traj_rewards[k] = [], []
            states.append(s)
        self.obs[slots] = self.envs.restore_states(slots, states)
        if self.selector is not None:
            self.selector.begin(slots)
            self.acting[slots] = 0

    def choose(self, model: PNN, column: int, device: torch.device, epsilon: float, sample: bool) -> None:
        active = self.active
        with torch.inference_mode():
            # every slot, idle ones included: a fixed batch size keeps the logits bit-reproducible
            if self.selector is None:
                logits, _ = model(torch.from_numpy(self.obs).to(device), column)
            else:  # whole-game play: every column's logits, the selector picks the acting one per slot
                all_logits, _, features = model.forward_all_columns(torch.from_numpy(self.obs).to(device))
                acting = self.selector.choose(torch.cat(features, 1), self.start_score + self.ret, active)
                for k in np.flatnonzero(active & (acting != self.acting)):
                    self.switches[k].append({"agent_step": int(self.steps[k]), "column": int(acting[k]) + 1,
                                             "frame": int(self.start_frame[k] + self.steps[k] * self.frame_skip)})
                self.acting = acting.copy()
                self.column_steps[np.flatnonzero(active), acting[active]] += 1
                logits = all_logits[torch.from_numpy(acting), torch.arange(self.n)]
        filmed = np.flatnonzero(active & (self.episode < self.video_episodes)) if self.video_episodes else ()
        for k in filmed:  # what the acting column sees
            acting_column = (column % model.num_columns if self.selector is None
                             else model.acting_columns[int(self.acting[k])])
            self.frames[k].append(videos.annotate(videos.render_observation(self.obs[k]), acting_column + 1,
                                                  float(self.start_score[k] + self.ret[k])))
        for k in np.flatnonzero(active & (self.u_next >= UNIFORM_BLOCK)):
            self._refill(int(k))
        ar, at = np.arange(self.n), np.minimum(self.u_next, UNIFORM_BLOCK - 1)
        self.actions = select_actions(logits, self.u_explore[ar, at], self.u_action[ar, at], epsilon, sample)
        self.u_next[active] += 1

    def record_step(self, out, queue: list[int], start_states: StartStates) -> tuple[list[EpisodeResult], int]:
        """Bookkeeping after one vector-env step: R(t), clones on a strict rise, finished episodes, new ones."""
        obs, rewards, terminated, truncated, infos = out
        self.obs = obs
        active = self.active
        self.steps[active] += 1
        self.ret[active] += rewards[active]
        rewarded = active & (rewards != 0)
        self.last_reward_step[rewarded] = self.steps[rewarded]
        if self.record:
            for k in np.flatnonzero(active):
                self.traj_actions[k].append(int(self.actions[k]))
                self.traj_rewards[k].append(float(rewards[k]))
        ended = np.asarray(infos["_episode"], bool) & active if "episode" in infos else np.zeros(self.n, bool)
        # eq. 3.3: clone only when R(t) strictly exceeds the max so far, so the kept state is the earliest one;
        # an env whose game just ended has already been reset (SAME_STEP), so its final state is not a candidate
        rising = np.flatnonzero(active & ~ended & (self.ret > self.max_ret))
        if len(rising):
            for k, s in zip(rising, self.envs.clone_states(rising.tolist())):
                self.memento[k], self.max_ret[k], self.max_step[k] = s, self.ret[k], self.steps[k]
        finished = []
        for k in np.flatnonzero(ended):
            ep = infos["episode"]
            if abs(float(ep["r"][k]) - self.ret[k]) > 1e-6:
                raise RuntimeError(f"episode {self.episode[k]}: env return {ep['r'][k]} != summed rewards "
                                   f"{self.ret[k]} (memento_env bookkeeping mismatch)")
            start = self.start[k]
            finished.append(EpisodeResult(
                episode=int(self.episode[k]), start_state=start, memento_state=self.memento[k],
                max_return=float(self.max_ret[k]), max_agent_step=int(self.max_step[k]),
                episode_return=float(ep["r"][k]), score=float(ep["score"][k]),
                start_game_score=float(start["start_game_score"]), agent_steps=int(self.steps[k]),
                frames=int(ep["frames"][k]) - int(start["frame"]),
                truncated=bool(truncated[k] and not terminated[k]),
                idle_agent_steps=int(self.steps[k] - self.last_reward_step[k]),
                column_steps=self.column_steps[k].tolist() if self.selector is not None else None,
                switches=list(self.switches[k]) if self.selector is not None else None,
                actions=self.traj_actions[k] if self.record else None,
                rewards=self.traj_rewards[k] if self.record else None))
            if self.frames[k]:
                self.video_dir.mkdir(parents=True, exist_ok=True)
                videos.write_mp4(self.video_dir / f"episode_{int(self.episode[k]):04d}.mp4", self.frames[k])
                self.frames[k] = []
            self.episode[k], self.start[k], self.memento[k], self.rngs[k] = -1, None, None, None
        if finished:
            self.begin(np.flatnonzero(ended).tolist(), queue, start_states)
        return finished, int(active.sum())


def run_episodes(envs, model: PNN, column: int, episodes: list[int], start_states: StartStates, *, seed: int,
                 epsilon: float, sample: bool, device: torch.device, record_trajectories: bool = False,
                 progress: Progress | None = None, should_stop: Callable[[], bool] | None = None,
                 make_selector: Callable[[int], object] | None = None, frame_skip: int = 4,
                 video_episodes: int = 0, video_dir: Path | None = None) -> tuple[list[EpisodeResult], LoopStats]:
    """Play `episodes` (global indices, increasing) with column `column` (0-based) on one vector env or a list of
    them (env groups) and return one EpisodeResult per finished episode, sorted by episode index.

    With several groups, each group's `step` runs in a helper thread (the env's worker processes do the work)
    while the main thread does the bookkeeping and inference of whichever group finished stepping first: the
    forward pass of one group overlaps the emulation of the others. Which slot an episode lands on varies with
    timing; its trajectory does not (see the module docstring). Ctrl-C (or should_stop()) ends the loop early
    with the episodes finished so far and stats.interrupted = True."""
    envs = envs if isinstance(envs, (list, tuple)) else [envs]
    # make_selector(num_slots): a column selector per group (whole-game play), None: `column` acts throughout
    groups = [EnvGroup(e, seed, record_trajectories, make_selector(e.num_envs) if make_selector else None,
                       len(model.acting_columns), frame_skip, video_episodes, video_dir) for e in envs]
    queue = list(episodes)[::-1]  # pop() gives the next episode in increasing order
    results: list[EpisodeResult] = []
    stats = LoopStats()
    score_sum = 0.0
    t0 = time.perf_counter()
    pool = ThreadPoolExecutor(max_workers=len(groups), thread_name_prefix="env-step") if len(groups) > 1 else None
    pending: dict = {}  # future -> group
    column_totals = np.zeros(len(model.acting_columns), np.int64) if make_selector is not None else None

    def submit(g: EnvGroup) -> None:
        g.choose(model, column, device, epsilon, sample)
        if pool is None:
            fut: Future = Future()
            fut.set_result(g.envs.step(g.actions))
        else:
            fut = pool.submit(g.envs.step, g.actions)
        pending[fut] = g

    try:
        for g in groups:
            g.obs, _ = g.envs.reset()
            g.begin(list(range(g.n)), queue, start_states)
        for g in groups:
            if g.active.any():
                submit(g)
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for fut in done:
                g = pending.pop(fut)
                finished, stepped = g.record_step(fut.result(), queue, start_states)
                stats.env_steps += 1
                stats.agent_steps += stepped
                results.extend(finished)
                score_sum += sum(r.score for r in finished)
                if make_selector is not None:  # finished episodes' steps per acting column, for the progress line
                    column_totals = column_totals + sum((np.asarray(r.column_steps) for r in finished), 0)
                if should_stop is not None and should_stop():
                    raise KeyboardInterrupt
                if g.active.any():  # a group with only idle slots stops stepping
                    submit(g)
            if progress is not None:
                progress.update(len(results), score_sum, stats.agent_steps, column_steps=column_totals)
    except KeyboardInterrupt:
        stats.interrupted = True
    except memento_env.WorkerError:
        if _signals_received:  # a terminal's Ctrl-C also reaches the workers, which may exit before we notice
            stats.interrupted = True
        else:
            raise
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)  # steps in flight finish before the envs are closed
    stats.wall_s = time.perf_counter() - t0
    if progress is not None:
        progress.update(len(results), score_sum, stats.agent_steps, force=True, column_steps=column_totals)
        progress.finish()
    results.sort(key=lambda r: r.episode)
    return results, stats


# ----- provenance, summary, writing ------------------------------------------------------------------------------
def episode_table(results: list[EpisodeResult]) -> dict:
    """Per-episode statistics stored in the provenance (so a merge can rebuild the summary)."""
    return {"index": [r.episode for r in results], "score": [r.score for r in results],
            "return": [r.episode_return for r in results], "max_return": [r.max_return for r in results],
            "max_agent_step": [r.max_agent_step for r in results], "agent_steps": [r.agent_steps for r in results],
            "frames": [r.frames for r in results], "truncated": [r.truncated for r in results],
            "start_game_score": [r.start_game_score for r in results],
            "idle_agent_steps": [r.idle_agent_steps for r in results],
            **({"column_steps": [r.column_steps for r in results], "switches": [r.switches for r in results]}
               if results and results[0].column_steps is not None else {})}


def write_outputs(buffer: MementoBuffer, path: Path) -> dict:
    """Buffer first (atomic, memento_env format), then the JSON summary beside it (atomic)."""
    buffer.save(path)
    summary = make_summary(buffer.metadata["provenance"], path)
    text = json.dumps(summary, indent=2, sort_keys=True) + "\n"
    atomic_write(summary_path(path), lambda f: f.write(text.encode()))
    return summary


def build_buffer(results: list[EpisodeResult], env_info: dict, provenance: dict) -> MementoBuffer:
    provenance = {**provenance, "episodes": episode_table(results)}
    return MementoBuffer.from_states([r.memento_state for r in results], [r.max_return for r in results],
                                     env_info, provenance)


# ----- setup: everything that can be wrong is checked here, before any episode ---------------------------------
@dataclass
class Setup:
    args: Args
    ckpt_path: Path
    output: Path
    env_id: str
    env_info: dict
    env_kwargs: dict
    model: PNN
    column: int  # 1-based
    device: torch.device
    episodes: list[int]
    provenance: dict = field(default_factory=dict)
    make_selector: Callable[[int], object] | None = None  # whole-game policies: num_slots -> a column selector


def atari_game_settings(args: Args, env_id: str, backend_kwargs: dict) -> dict:
    """The evaluator's Atari-only settings on top of the checkpoint's env: sticky actions, FIRE after a lost life."""
    settings = {}
    if args.repeat_action_probability is not None:
        if not memento_env.is_atari_id(env_id):
            raise EvaluatorError(f"--repeat-action-probability: {env_id} is a MinAtar game, whose sticky actions are "
                                 f"the checkpoint's preprocessing.sticky_action_prob; expected an Atari game")
        if not 0.0 <= args.repeat_action_probability < 1.0:
            raise EvaluatorError(f"--repeat-action-probability is {args.repeat_action_probability}, expected a "
                                 f"probability in [0, 1)")
        trained = backend_kwargs["repeat_action_probability"]
        if args.memento_buffer is not None and args.repeat_action_probability != trained:
            raise EvaluatorError(f"--repeat-action-probability {args.repeat_action_probability}: applies to games "
                                 f"from the real start, expected no --memento-buffer (its states' env has {trained})")
        settings["repeat_action_probability"] = float(args.repeat_action_probability)
    if args.fire_after_life_loss:
        if not memento_env.is_atari_id(env_id):
            raise EvaluatorError(f"--fire-after-life-loss: {env_id} has no lives to lose, expected an Atari game")
        settings["fire_after_life_loss"] = True
    return settings


def prepare(args: Args) -> Setup:
    """Validate every input and load the model; raises a one-line ValueError subclass on bad input."""
    if args.num_episodes < 1:
        raise EvaluatorError(f"--num-episodes is {args.num_episodes}, expected >= 1")
    if args.num_envs < 1:
        raise EvaluatorError(f"--num-envs is {args.num_envs}, expected >= 1")
    if args.env_groups < 1:
        raise EvaluatorError(f"--env-groups is {args.env_groups}, expected >= 1")
    if args.max_episode_frames < 1:
        raise EvaluatorError(f"--max-episode-frames is {args.max_episode_frames}, expected >= 1")
    if not 0.0 <= args.epsilon <= 1.0 or math.isnan(args.epsilon):
        raise EvaluatorError(f"--epsilon is {args.epsilon}, expected a probability in [0, 1]")
    if args.epsilon >= MAX_EPSILON and not args.allow_large_epsilon:
        raise EvaluatorError(f"--epsilon is {args.epsilon}, expected < {MAX_EPSILON} (thesis Sec. 3.3.1); pass "
                             f"--allow-large-epsilon to override")
    if args.num_shards < 1:
        raise EvaluatorError(f"--num-shards is {args.num_shards}, expected >= 1")
    if not 0 <= args.shard_index < args.num_shards:
        raise EvaluatorError(f"--shard-index is {args.shard_index}, expected 0..{args.num_shards - 1} "
                             f"(--num-shards {args.num_shards})")
    if args.num_shards > args.num_episodes:
        raise EvaluatorError(f"--num-shards is {args.num_shards}, expected <= --num-episodes ({args.num_episodes})")
    if not args.checkpoint:
        raise EvaluatorError("--checkpoint is missing, expected a checkpoint .pt written by ppo_pnn_memento.py")
    output = check_output_path(args.output)
    device = resolve_device(args.device)

    ckpt_path = Path(args.checkpoint)
    ckpt = load_checkpoint(ckpt_path)  # CheckpointError one-liners: missing, unreadable, wrong format
    env_info = ckpt.get("env")
    if not isinstance(env_info, dict) or not isinstance(env_info.get("env_id"), str):
        raise EvaluatorError(f"{ckpt_path}: field 'env' is missing or not an env_info dict, expected the training "
                             f"env's env_info (env_id, num_actions, preprocessing)")
    env_id = env_info["env_id"]
    if not (memento_env.is_atari_id(env_id) or memento_env.is_minatar_id(env_id)):
        raise EvaluatorError(f"{ckpt_path}: field 'env.env_id' is {env_id!r}, expected an Atari '<Game>NoFrameskip-v4' "
                             f"or a 'MinAtar/<Game>-v1' id (only their states can be cloned)")
    arch = ckpt["model"]["architecture"]
    num_columns = int(arch.get("num_columns", 0))
    column = num_columns if args.column is None else args.column
    if not 1 <= column <= num_columns:
        raise EvaluatorError(f"{ckpt_path}: --column {column} does not exist, expected 1..{num_columns} (the "
                             f"checkpoint has {num_columns} column(s))")
    model = PNN.from_checkpoint(ckpt, expect={"num_actions": env_info.get("num_actions")})
    # the env this checkpoint was trained on, as memento_env would build it now (its backend's settings)
    current_env_info, backend_kwargs = game_backends.env_info_for(env_id, env_info.get("preprocessing"))
    check_same_game(env_info, current_env_info, f"{ckpt_path} (field 'env')")
    env_kwargs = {"episodic_life": False, "clip_rewards": False,  # full games, raw scores (Sec. 3.3.1)
                  "max_episode_frames": args.max_episode_frames, **backend_kwargs}
    env_kwargs.update(atari_game_settings(args, env_id, backend_kwargs))
    trained_on = trained_buffer_sha256(ckpt, column, num_columns)
    make_selector, selection = None, {"column_policy": args.policy}
    if args.policy != "column":  # whole games from the real start; the selector picks the acting column
        # a column that only feeds laterals (random_column_pnn's agent) has no context: the others are switched
        acting = len(arch.get("acting_columns") or range(num_columns))
        make_selector, selection = whole_game_selector(args, ckpt_path, ckpt, acting)
        trained_on = None
    elif (column >= 2 and args.memento_buffer is None and not args.from_reset
          and not (column == num_columns and (ckpt.get("lineage") or {}).get("mode") == "pnn_normal")):
        # (a pnn_normal column, the capacity control, was trained on the normal game: game starts are its states)
        raise EvaluatorError(f"{ckpt_path}: column {column} was trained from Memento states; pass the buffer it was "
                             f"trained on as --memento-buffer (Sec. 4.2.2), or --from-reset to play it from game starts")

    source = {"source_buffer": None, "source_buffer_sha256": None}
    if args.memento_buffer is not None:
        if Path(args.memento_buffer).resolve() == output.resolve():
            raise EvaluatorError(f"--output {output}: is the --memento-buffer itself, expected a new path")
        MementoBuffer.load(args.memento_buffer, expect_env_info=env_info)  # other game -> one-line error
        source = {"source_buffer": str(Path(args.memento_buffer).resolve()),
                  "source_buffer_sha256": sha256_file(args.memento_buffer)}
        if source["source_buffer_sha256"] != trained_on and not args.allow_foreign_buffer:
            expected = (f"the buffer with sha256 {trained_on[:12]}... that its lineage names" if trained_on else
                        "no buffer: its lineage names none (column 1 plays from game starts)")
            raise EvaluatorError(f"--memento-buffer {args.memento_buffer}: column {column} of {ckpt_path} was not "
                                 f"trained on it, expected {expected}; --allow-foreign-buffer overrides")

    episodes = shard_episodes(args.num_episodes, args.num_shards, args.shard_index)
    provenance = {
        "tool": TOOL, "env_id": env_id, "checkpoint": str(ckpt_path.resolve()),
        "checkpoint_sha256": sha256_file(ckpt_path), "column": column,
        "policy": "sample" if args.sample else "epsilon-greedy", "epsilon": None if args.sample else args.epsilon,
        "seed": args.seed, "num_episodes": args.num_episodes, "max_episode_frames": args.max_episode_frames,
        "num_shards": args.num_shards, "shard_index": args.shard_index, **source,
        "frame_cap_counts": memento_env.FRAME_CAP_COUNTS, "fire_after_life_loss": bool(args.fire_after_life_loss),
        "repeat_action_probability": env_kwargs.get("repeat_action_probability"), "from_reset": bool(column >= 2 and args.memento_buffer is None),
        "foreign_buffer": bool(args.memento_buffer is not None and source["source_buffer_sha256"] != trained_on),
        "num_envs": args.num_envs, "env_groups": len(group_sizes(args.num_envs, args.env_groups)),
        "device": str(device), "partial": False, **selection,
    }
    return Setup(args=args, ckpt_path=ckpt_path, output=output, env_id=env_id, env_info=env_info,
                 env_kwargs=env_kwargs, model=model, column=column, device=device, episodes=episodes,
                 provenance=provenance, make_selector=make_selector)


def whole_game_selector(args: Args, ckpt_path: Path, ckpt: dict, num_columns: int) -> tuple[Callable, dict]:
    """The `score` or `learned` selector for a K-column checkpoint, and what the provenance records of it."""
    if num_columns < 2:
        raise EvaluatorError(f"{ckpt_path}: --policy {args.policy} needs a checkpoint with >= 2 columns, it has 1")
    if args.memento_buffer is not None:
        raise EvaluatorError(f"--policy {args.policy} plays whole games from the real start; drop --memento-buffer")
    if args.column is not None:
        raise EvaluatorError(f"--policy {args.policy} chooses the column itself; drop --column")
    if args.policy == "score":
        if not 0.0 <= args.switch_quantile <= 1.0:
            raise EvaluatorError(f"--switch-quantile is {args.switch_quantile}, expected a value in [0, 1]")
        buffers = column_selector.resolve_context_buffers(ckpt_path, ckpt, list(args.context_buffers))
        check_disjoint_seed(args.seed, buffer_seeds(buffers), "the stage-2 seed of its context buffers")
        bounds = column_selector.score_boundaries(buffers, args.switch_quantile)
        return (lambda n: column_selector.ScoreSelector(bounds, n)), {
            "column_policy": "score", "switch_quantile": args.switch_quantile, "switch_scores": bounds,
            "context_buffers": [{"path": str(Path(b).resolve()), "sha256": sha256_file(b)} for b in buffers]}
    if not args.selector:
        raise EvaluatorError("--policy learned needs --selector, a probe file written by "
                             "python -m evaluation.column_selector")
    probe = column_selector.load_probe(args.selector, sha256_file(ckpt_path))
    buffers = [b["path"] for b in probe["provenance"]["buffers"] if Path(b["path"]).is_file()]
    check_disjoint_seed(args.seed, buffer_seeds(buffers), "the stage-2 seed of the probe's buffers")
    check_disjoint_seed(args.seed, column_selector.collection_seeds(probe["provenance"]),
                        f"a seed {args.selector} collected its training games with")
    if int(probe["num_columns"]) != num_columns:
        raise EvaluatorError(f"{args.selector}: field 'num_columns' is {probe['num_columns']}, expected {num_columns}")
    return (lambda n: column_selector.LearnedSelector(probe, args.switch_patience, n)), {
        "column_policy": "learned", "selector": str(Path(args.selector).resolve()),
        "selector_sha256": sha256_file(args.selector), "switch_patience": args.switch_patience,
        "selector_held_out_accuracy": probe["provenance"]["held_out_balanced_accuracy"]}


def buffer_seeds(buffers: list[str]) -> set[int]:
    """The evaluator seeds that made these buffers (and the buffers they started from): their games' streams."""
    seeds: set[int] = set()
    for path in buffers:
        prov = MementoBuffer.load(path).metadata.get("provenance") or {}
        if prov.get("seed") is not None:
            seeds.add(int(prov["seed"]))
        source = prov.get("source_buffer")
        if source and Path(source).is_file() and Path(source).resolve() != Path(path).resolve():
            seeds |= buffer_seeds([source])
    return seeds


def check_disjoint_seed(seed: int, used: set[int], what: str) -> None:
    # whole-game test games must not replay the games the agent's buffers or probe were made from
    if int(seed) in used:
        free = next(s for s in range(max(used) + 1, max(used) + 10**6) if s not in used)
        raise EvaluatorError(f"--seed {seed}: is {what} (seeds {sorted(used)}), expected a disjoint seed for whole-game "
                             f"test games, e.g. --seed {free}")


def trained_buffer_sha256(ckpt: dict, column: int, num_columns: int) -> str | None:
    """sha256 of the Memento buffer that column `column` (1-based) trained on, from the checkpoint's lineage: the
    newest memento_pnn stage added the last column, the one before it the column before, and so on. None if the
    lineage names no buffer for that column (column 1, or a checkpoint without lineage)."""
    newest = ckpt.get("lineage") or {}
    if column == num_columns and newest.get("mode") in ("memento", "memento_pnn", "random_column_pnn"):
        return newest.get("memento_buffer_sha256")  # the last column's latest training stage
    added = column_selector.lineage_buffers(ckpt)  # oldest first: the buffers of columns K - len + 1, ..., K
    index = len(added) - 1 - (num_columns - column)
    return added[index]["sha256"] if 0 <= index < len(added) else None


def group_sizes(num_envs: int, env_groups: int) -> list[int]:
    """Split the slots into at most `env_groups` vector envs of near-equal size (each a fixed inference batch)."""
    g = max(1, min(env_groups, num_envs))
    return [num_envs // g + (i < num_envs % g) for i in range(g)]


def make_envs(setup: Setup):
    """The evaluation env groups and the start-state stream (prepare() checked the game against the checkpoint)."""
    a = setup.args
    sizes = group_sizes(a.num_envs, a.env_groups)
    cpus = os.cpu_count() or 1
    groups = []
    try:
        for g, size in enumerate(sizes):
            # worker processes split between the groups; the env's seed is irrelevant (start states are restored)
            groups.append(make_vector_env(setup.env_id, size, a.seed + g, memento_buffer=a.memento_buffer,
                                          num_workers=max(1, min(size, cpus // len(sizes))), **setup.env_kwargs))
        if tuple(groups[0].single_observation_space.shape) != tuple(setup.model.obs_shape):
            raise EvaluatorError(f"{setup.ckpt_path}: model obs_shape {setup.model.obs_shape}, expected the env's "
                                 f"{tuple(groups[0].single_observation_space.shape)}")
        starts = StartStates(setup.env_id, a.seed, a.memento_buffer, setup.env_kwargs)
    except BaseException:
        for envs in groups:
            envs.close()
        raise
    return groups, starts


def evaluate(setup: Setup, record_trajectories: bool = False, progress: bool = True,
             should_stop: Callable[[], bool] | None = None) -> tuple[list[EpisodeResult], LoopStats]:
    if setup.args.torch_threads > 0:
        torch.set_num_threads(setup.args.torch_threads)
    model = setup.model.to(setup.device).eval()
    groups, starts = make_envs(setup)
    try:
        return run_episodes(groups, model, setup.column - 1, setup.episodes, starts, seed=setup.args.seed,
                            epsilon=setup.args.epsilon, sample=setup.args.sample, device=setup.device,
                            record_trajectories=record_trajectories,
                            progress=Progress(len(setup.episodes), progress, setup.args.progress_interval_s),
                            should_stop=should_stop, make_selector=setup.make_selector,
                            frame_skip=setup.env_kwargs.get("frame_skip", 1),
                            video_episodes=setup.args.capture_video, video_dir=setup.output.parent / "videos")
    finally:
        starts.close()
        for envs in groups:
            envs.close()


def finish(setup: Setup, results: list[EpisodeResult], stats: LoopStats) -> tuple[Path, dict] | None:
    """Restore-fidelity check, then write the buffer + summary (to the .partial path after an interrupt)."""
    if not results:
        return None
    partial = stats.interrupted or len(results) < len(setup.episodes)
    path = partial_path(setup.output) if partial else setup.output
    states = [r.memento_state for r in results]
    # refuse states that do not replay identically in another emulator (message names the game)
    check_restore_fidelity(setup.env_id, states, seed=setup.args.seed, max_states=setup.args.fidelity_states,
                           frame_skip=setup.env_kwargs.get("frame_skip", 4))
    created_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    provenance = {**setup.provenance, "partial": partial, "created_at": created_at,
                  "wall_s": round(stats.wall_s, 3), "agent_steps_per_s": round(stats.agent_steps / max(stats.wall_s,
                                                                                                    1e-9), 1)}
    buffer = build_buffer(results, setup.env_info, provenance)
    summary = write_outputs(buffer, path)
    if not partial:  # a complete buffer supersedes what an earlier interrupted run of this output left
        for stale in (partial_path(path), summary_path(partial_path(path))):
            stale.unlink(missing_ok=True)
    return path, summary


# ----- merge -----------------------------------------------------------------------------------------------------
def merge_buffers(paths: list[str], output: str) -> tuple[Path, dict]:
    """Join all shards of one run into the buffer the unsharded run would have written."""
    out = check_output_path(output)
    if len(paths) < 1:
        raise EvaluatorError("--merge needs at least one shard buffer")
    loaded = []
    for p in paths:
        if Path(p).resolve() == out.resolve():
            raise EvaluatorError(f"--output {output}: is one of the --merge inputs, expected a new path")
        buf = MementoBuffer.load(p)
        prov = buf.metadata["provenance"]
        if prov.get("tool") != TOOL or "episodes" not in prov:
            raise EvaluatorError(f"{p}: field 'metadata.provenance.tool' is {prov.get('tool')!r}, expected {TOOL!r} "
                                 f"(a shard written by the evaluator)")
        if prov.get("partial"):
            raise EvaluatorError(f"{p}: field 'metadata.provenance.partial' is true, expected a complete shard")
        loaded.append((p, buf, prov))
    p0, b0, prov0 = loaded[0]
    for p, buf, prov in loaded[1:]:
        check_same_game(b0.metadata, buf.metadata, p)
        for key in SETTING_KEYS:
            if prov.get(key) != prov0.get(key):
                raise EvaluatorError(f"{p}: field 'metadata.provenance.{key}' is {prov.get(key)!r}, expected "
                                     f"{prov0.get(key)!r} (as in {p0}): shards of different runs")
    num_shards = int(prov0["num_shards"])
    seen = {}
    for p, _, prov in loaded:
        i = int(prov["shard_index"])
        if i in seen:
            raise EvaluatorError(f"{p}: field 'metadata.provenance.shard_index' is {i}, also in {seen[i]}")
        seen[i] = p
    missing = sorted(set(range(num_shards)) - set(seen))
    if missing:
        raise EvaluatorError(f"--merge: shard(s) {missing} of {num_shards} missing, expected all shards of the run")
    rows = []  # (episode index, buffer, row, per-episode stats)
    keys = list(prov0["episodes"])
    for _, buf, prov in loaded:
        table = prov["episodes"]
        for row, e in enumerate(table["index"]):
            rows.append((int(e), buf, row, {k: table[k][row] for k in keys}))
    rows.sort(key=lambda r: r[0])
    if [r[0] for r in rows] != list(range(int(prov0["num_episodes"]))):
        raise EvaluatorError(f"--merge: the shards hold {len(rows)} episodes, expected episodes "
                             f"0..{prov0['num_episodes'] - 1} exactly once")
    env_info = {k: b0.metadata[k] for k in ("env_id", "rom", "ale_py_version", "num_actions", "action_meanings",
                                            "preprocessing")}
    provenance = {k: v for k, v in prov0.items() if k not in ("wall_s", "agent_steps_per_s")}
    provenance.update({
        "num_shards": 1, "shard_index": 0, "source_num_shards": num_shards,
        "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "merged_from": [{"path": str(Path(p).resolve()), "sha256": sha256_file(p),
                         "shard_index": int(prov["shard_index"])} for p, _, prov in sorted(
                             loaded, key=lambda x: int(x[2]["shard_index"]))],
        "episodes": {k: [r[3][k] for r in rows] for k in keys},
    })
    merged = MementoBuffer.from_states([buf.state(row) for _, buf, row, _ in rows],
                                       [buf.max_returns[row] for _, buf, row, _ in rows], env_info, provenance)
    return out, write_outputs(merged, out)


# ----- command line ----------------------------------------------------------------------------------------------
def _on_signal(signum, frame):
    # Ctrl-C and SIGTERM (a batch scheduler's time limit) both stop the evaluation the same way
    _signals_received.append(signum)
    raise KeyboardInterrupt()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.merge:
            path, summary = merge_buffers(list(args.merge), args.output)
            print(f"merged {len(args.merge)} shard(s) into {path}")
            print(format_summary(summary))
            return 0
        setup = prepare(args)
        on_main = threading.current_thread() is threading.main_thread()  # signal handlers: main thread only
        previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)} if on_main else {}
        try:
            results, stats = evaluate(setup)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        written = finish(setup, results, stats)
    except KeyboardInterrupt:  # before the loop started or while writing: atomic writes leave nothing torn
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    except (ValueError, memento_env.WorkerError) as e:  # one-line errors of this file, pnn.py and memento_env.py
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    if written is None:
        print(f"interrupted before any episode finished: nothing written ({setup.output} untouched)", file=sys.stderr)
        return 130
    path, summary = written
    print(format_summary(summary))
    print(f"  {stats.agent_steps:,} agent steps in {stats.wall_s:.1f} s "
          f"({stats.agent_steps / max(stats.wall_s, 1e-9):,.0f} agent steps/s)")
    if stats.interrupted:
        print(f"interrupted: wrote the {len(results)} finished episode(s) to {path} (partial=true); "
              f"{setup.output} untouched", file=sys.stderr)
        return 130
    print(f"wrote {path} and {summary_path(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
