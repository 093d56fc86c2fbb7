"""memento_env.py — Atari environments (deepmind stack), the Memento environment and the Memento buffer file.

Everything that touches the emulator lives here, so a column trained in stage 1 sees exactly the observations it
sees in stages 2 and 3 (thesis Sec. 3.2.2, 4.1.2). This module must not import torch: its worker processes stay
small (they import numpy, cv2, gymnasium and ale_py only).

Two game backends behind one `make_vector_env` (the seam is that function and `env_info_for`):
- Atari ids (`*NoFrameskip-v4`) run in worker processes that each drive several `ale_py.ALEInterface`s and write
  observations straight into shared memory; the parent sends commands over pipes.
- MinAtar ids (`MinAtar/<Game>-v1`, minimal action set; `-v0` all 6 actions; Young & Tian 2019) run in-process:
  a 10x10 game steps ~10^5 times a second, so pipes would cost more than the game. States are cloned as JSON
  (no pickle), RNGs included, so a restored state replays exactly.
Non-Atari, non-MinAtar ids with 1-D observations (CartPole-v1) get a plain in-process vector env with the same
step/info contract (no clone/restore).

The frame cap (`max_episode_frames`) counts the frames since the episode's start state, a fresh game or a
Memento state alike (gym's TimeLimit restarted at every reset() in the thesis's pipeline); the "frames" reported
per episode stay the game's absolute frame number (what the next buffer stores).
"""

from __future__ import annotations

import base64
import contextlib
import datetime
import hashlib
import json
import multiprocessing as mp
import os
import signal
import re
import sys
import tempfile
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import ale_py
from ale_py import roms

FORMAT_VERSION = 1  # Memento buffer file format
SCREEN_SIZE = 84  # WarpFrame
FRAME_STACK = 4  # FrameStack
_ATARI_SUFFIX = "NoFrameskip-v4"
FRAME_CAP_COUNTS = "frames since the episode's start state"  # recorded in env_info, buffers and checkpoints
# MinAtar games: gymnasium id name -> module name, observation channels (FACTS.md; minatar 1.0.15)
MINATAR_GAMES = {"Asterix": ("asterix", 4), "Breakout": ("breakout", 4), "Freeway": ("freeway", 7),
                 "Seaquest": ("seaquest", 10), "SpaceInvaders": ("space_invaders", 6)}
MINATAR_GRID = 10
_HERE = os.path.dirname(os.path.abspath(__file__))
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # no banner per emulator


class EnvError(ValueError):
    """Bad env id / unsupported request (one line)."""


class WorkerError(RuntimeError):
    """A worker process failed; the message is one line."""


class IncompatibleError(ValueError):
    """Two env_info dicts (checkpoint, buffer, env) describe different games or preprocessing."""


class BufferError(ValueError):  # noqa: A001 - name fixed by the contract
    """A Memento buffer file is missing, corrupt or does not match (one line naming file and field)."""


class BufferIncompatibleError(BufferError, IncompatibleError):
    """A readable buffer made for another game / action count / preprocessing."""


class RestoreFidelityError(ValueError):
    """Restored emulator states of this ROM do not replay identically across emulator instances."""


# ----------------------------------------------------------------------------------------------------------------
# Atari game description
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AtariSpec:
    env_id: str
    rom: str
    rom_path: str
    action_meanings: tuple[str, ...]
    fire_reset: bool  # SB3 FireResetEnv condition: meanings[1] == "FIRE" and >= 3 actions

    @property
    def num_actions(self) -> int:
        return len(self.action_meanings)


def is_atari_id(env_id: str) -> bool:
    return isinstance(env_id, str) and env_id.endswith(_ATARI_SUFFIX) and len(env_id) > len(_ATARI_SUFFIX)


def rom_name(env_id: str) -> str:
    """'BreakoutNoFrameskip-v4' -> 'breakout', 'MontezumaRevengeNoFrameskip-v4' -> 'montezuma_revenge'."""
    camel = env_id[: -len(_ATARI_SUFFIX)]
    return re.sub(r"(?<!^)(?=[A-Z])", "_", camel).lower()


def _new_ale(rom_path: str, ale_seed: int) -> ale_py.ALEInterface:
    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # before construction: no banner per emulator
    ale = ale_py.ALEInterface()
    ale.setFloat("repeat_action_probability", 0.0)  # v4 semantics: no sticky actions
    ale.setInt("frame_skip", 1)  # we skip (and max-pool) ourselves
    ale.setInt("max_num_frames_per_episode", 0)  # no cap inside the emulator (its counter is restored with a state)
    ale.setInt("random_seed", int(ale_seed) % (2**31 - 1))
    ale.loadROM(rom_path)  # the seed only takes effect at loadROM
    return ale


def atari_spec(env_id: str) -> AtariSpec:
    if not is_atari_id(env_id):
        raise EnvError(f"env id {env_id!r}: expected an ale-py '<Game>{_ATARI_SUFFIX}' id")
    rom = rom_name(env_id)
    if rom not in roms.get_all_rom_ids():
        raise EnvError(f"env id {env_id!r}: no ale-py ROM named {rom!r} (expected e.g. 'BreakoutNoFrameskip-v4')")
    rom_path = str(roms.get_rom_path(rom))
    ale = _new_ale(rom_path, 0)
    meanings = tuple(a.name for a in ale.getMinimalActionSet())
    fire = len(meanings) >= 3 and meanings[1] == "FIRE"
    return AtariSpec(env_id=env_id, rom=rom, rom_path=rom_path, action_meanings=meanings, fire_reset=fire)


def atari_env_info(spec: AtariSpec, frame_skip: int = 4, noop_max: int = 30) -> dict:
    """Json-able description; `preprocessing` holds only observation/action-affecting settings."""
    return {
        "env_id": spec.env_id,
        "rom": spec.rom,
        "ale_py_version": ale_py.__version__,
        "num_actions": spec.num_actions,
        "action_meanings": list(spec.action_meanings),
        "preprocessing": {
            "frame_skip": int(frame_skip),
            "noop_max": int(noop_max),
            "screen_size": SCREEN_SIZE,
            "frame_stack": FRAME_STACK,
            "grayscale": True,
            "max_pool": True,
            "resize_interpolation": "INTER_AREA",
            "repeat_action_probability": 0.0,
            "full_action_space": False,
            "fire_reset": bool(spec.fire_reset),
        },
    }


def env_info_for(env_id: str, preprocessing: dict | None = None) -> dict:
    """The env_info memento_env would build now for `env_id` with a checkpoint's `preprocessing` settings (the
    game-defining fields only), and the make_vector_env keyword arguments that reproduce them."""
    p = preprocessing or {}
    if is_minatar_id(env_id):
        kwargs = {"sticky_action_prob": float(p.get("sticky_action_prob", 0.1)),
                  "difficulty_ramping": bool(p.get("difficulty_ramping", True))}
        return minatar_env_info(minatar_spec(env_id), **kwargs), kwargs
    kwargs = {"noop_max": int(p.get("noop_max", 30)), "frame_skip": int(p.get("frame_skip", 4))}
    return atari_env_info(atari_spec(env_id), kwargs["frame_skip"], kwargs["noop_max"]), kwargs


def observation_shape(env_id: str) -> tuple[int, ...]:
    """One observation of a clonable game: Atari's frame stack or MinAtar's channel grid."""
    if is_minatar_id(env_id):
        return minatar_spec(env_id).obs_shape
    return (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE)


def load_buffer_for(memento_buffer, env_info: dict):
    """None, or the Memento buffer (a path or a loaded MementoBuffer) checked against the env's game."""
    if memento_buffer is None:
        return None
    if isinstance(memento_buffer, MementoBuffer):
        check_same_game(env_info, memento_buffer.metadata, "memento buffer")
        return memento_buffer
    return MementoBuffer.load(memento_buffer, expect_env_info=env_info)


def atomic_write(path: str | Path, write) -> None:
    """Write `path` through `write(binary file)` atomically (temp file in the same folder, then os.replace): the
    next stage or job never reads a torn file. The file gets the permissions open() would give, not mkstemp's 0600."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def sha256_file(path: str | Path) -> str:
    """sha256 of a file that travels between stages (checkpoint, buffer): the provenance in every output."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def check_same_game(expected: dict, found: dict, where: str) -> None:
    """Raise IncompatibleError naming `where` and the first mismatching field of env_id/num_actions/preprocessing."""
    for key in ("env_id", "num_actions"):
        if expected.get(key) != found.get(key):
            raise IncompatibleError(f"{where}: field '{key}' is {found.get(key)!r}, expected {expected.get(key)!r}")
    exp_p, got_p = expected.get("preprocessing") or {}, found.get("preprocessing") or {}
    for key in sorted(set(exp_p) | set(got_p)):
        if exp_p.get(key) != got_p.get(key):
            raise IncompatibleError(
                f"{where}: field 'preprocessing.{key}' is {got_p.get(key)!r}, expected {exp_p.get(key)!r}"
            )


# ----------------------------------------------------------------------------------------------------------------
# Worker side: a block of emulators writing into shared arrays
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class _Config:
    rom_path: str
    fire_reset: bool
    frame_skip: int
    noop_max: int
    episodic_life: bool
    max_episode_frames: int
    fire_after_life_loss: bool  # full games: press FIRE for the agent after a lost life (as training's soft reset)
    seed: int


class _Game:
    """One emulator plus its episode bookkeeping (an episode = a whole game, all lives)."""

    __slots__ = ("ale", "pristine", "actions", "noop_rng", "memento_rng", "lives", "episode_return",
                 "start_game_score", "agent_step", "frame", "start_frame")

    def __init__(self, rom_path: str, seed: int, env_index: int, ale: ale_py.ALEInterface | None = None,
                 pristine: ale_py.ALEState | None = None):
        # per-env streams from (seed, env index): ALE seed, no-op counts, Memento start-state sampling. A reseed
        # keeps the emulator (`ale`, rewound to its `pristine` state as loaded, so that its states' bytes do not
        # depend on the games it played before): a new one costs ~0.4 s (loadROM), and with
        # repeat_action_probability 0 its RNG plays no part in a game (the no-ops come from noop_rng)
        ss_ale, ss_noop, ss_mem = np.random.SeedSequence([int(seed), int(env_index)]).spawn(3)
        if ale is None:
            ale = _new_ale(rom_path, int(ss_ale.generate_state(1)[0]))
            pristine = ale.cloneState(include_rng=True)
        else:
            ale.restoreState(pristine)
        self.ale, self.pristine = ale, pristine
        self.actions = self.ale.getMinimalActionSet()
        self.noop_rng = np.random.Generator(np.random.PCG64(ss_noop))
        self.memento_rng = np.random.Generator(np.random.PCG64(ss_mem))
        self.lives = self.ale.lives()
        self.episode_return = 0.0
        self.start_game_score = 0.0
        self.agent_step = 0
        self.frame = 0  # the game's absolute frame number
        self.start_frame = 0  # frame of the episode's start state: the frame cap counts from here


class _Block:
    """Envs [lo, hi) of the vector env; views into the shared arrays; runs in a worker (or in-process)."""

    def __init__(self, lo: int, hi: int, cfg: _Config, shared: dict, memento: dict | None):
        self.lo, self.hi, self.cfg = lo, hi, cfg
        self.sh = _views(shared)
        self.memento = memento
        if memento is not None:
            self.m_obs = np.frombuffer(memento["observations"], np.uint8).reshape(-1, FRAME_STACK, SCREEN_SIZE,
                                                                                  SCREEN_SIZE)
            self.m_states = np.frombuffer(memento["ale_states"], np.uint8).reshape(len(self.m_obs), -1)
        h, w = 210, 160
        self.fb0 = np.zeros((h, w), np.uint8)  # second-to-last frame of a skip
        self.fb1 = np.zeros((h, w), np.uint8)  # last frame of a skip
        self.seed(cfg.seed)

    def seed(self, seed: int) -> None:
        reused = [(g.ale, g.pristine) for g in getattr(self, "games", [])]
        self.games = [_Game(self.cfg.rom_path, seed, i, *(reused[i - self.lo] if reused else ()))
                      for i in range(self.lo, self.hi)]
        h, w = self.games[0].ale.getScreenDims()
        if self.fb0.shape != (h, w):
            self.fb0, self.fb1 = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)

    # -- primitive pieces of the deepmind stack -------------------------------------------------------------
    def _skip(self, g: _Game, action: int) -> tuple[float, int]:
        """MaxAndSkip: repeat `action` frame_skip frames, sum raw rewards; screen max of last two in self.fb0."""
        ale, act, skip = g.ale, g.actions[action], self.cfg.frame_skip
        reward, frames, fb0 = 0.0, 0, self.fb0
        for f in range(skip):
            reward += ale.act(act)
            frames += 1
            if f == skip - 2:
                ale.getScreenGrayscale(fb0)
            if ale.game_over():  # SB3 MaxAndSkip stops at a game end
                break
        ale.getScreenGrayscale(self.fb1)
        if skip >= 2:
            np.maximum(fb0, self.fb1, out=fb0)
        else:
            fb0[...] = self.fb1
        g.frame += frames
        return reward, frames

    def _push(self, i: int) -> None:
        """WarpFrame (84x84 INTER_AREA of the max-pooled gray frame) + FrameStack roll, in shared memory."""
        stack = self.sh["obs"][i]
        stack[:-1] = stack[1:]
        cv2.resize(self.fb0, (SCREEN_SIZE, SCREEN_SIZE), dst=stack[-1], interpolation=cv2.INTER_AREA)

    def _fill(self, i: int, frame: np.ndarray) -> None:
        """Reset frame repeated over the stack (gym FrameStack semantics)."""
        stack = self.sh["obs"][i]
        cv2.resize(frame, (SCREEN_SIZE, SCREEN_SIZE), dst=stack[-1], interpolation=cv2.INTER_AREA)
        stack[:-1] = stack[-1]

    def _fire(self, g: _Game) -> bool:
        """FireReset (SB3): FIRE then action 2, each a full MaxAndSkip step. Returns False on a game over."""
        for a in (1, 2):
            r, _ = self._skip(g, a)
            g.episode_return += r  # reset-step rewards count for the raw episode stats, not for training
            if g.ale.game_over():
                return False
        return True

    def _new_game(self, i: int, g: _Game) -> None:
        """Real reset without a buffer: reset_game, NoopReset (1..noop_max single-frame NOOPs), FireReset."""
        ale = g.ale
        for _ in range(10):  # a game that ends during its own reset is restarted (as SB3 does)
            ale.reset_game()
            g.episode_return, g.start_game_score, g.agent_step, g.frame, g.start_frame = 0.0, 0.0, 0, 0, 0
            ok = True
            noops = int(g.noop_rng.integers(1, self.cfg.noop_max + 1)) if self.cfg.noop_max > 0 else 0
            for _ in range(noops):
                g.episode_return += ale.act(g.actions[0])
                g.frame += 1
                if ale.game_over():
                    ok = False
                    break
            if ok and self.cfg.fire_reset:
                ok = self._fire(g)
                frame = self.fb0
            else:
                ale.getScreenGrayscale(self.fb1)  # NoopReset returns the raw last frame (no max-pool)
                frame = self.fb1
            if ok:
                break
        g.lives = ale.lives()
        self._fill(i, frame)

    def _memento_reset(self, i: int, g: _Game) -> None:
        """Memento reset (Sec. 3.2.2): restore a uniformly sampled buffer state; no no-ops, no FIRE. The restored
        ALE RNG drives only sticky actions, which v4 turns off: the future depends on the agent's actions alone."""
        m = self.memento
        k = int(g.memento_rng.integers(len(m["lives"])))
        g.ale.restoreState(ale_py.ALEState(self.m_states[k, : m["lengths"][k]].tobytes()))
        # restoreState does not refresh the screen: the first obs is the stored stack, never the screen
        self.sh["obs"][i] = self.m_obs[k]
        g.lives = int(m["lives"][k])
        g.start_game_score = float(m["game_scores"][k])  # score offset kept out of the rewards
        g.episode_return = 0.0
        g.agent_step = int(m["agent_steps"][k])
        g.frame = g.start_frame = int(m["frames"][k])  # the episode's frame budget starts here

    def _real_reset(self, i: int, g: _Game) -> None:
        if self.memento is not None:
            self._memento_reset(i, g)
        else:
            self._new_game(i, g)

    # -- commands ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        for j, g in enumerate(self.games):
            self._real_reset(self.lo + j, g)

    def step(self) -> None:
        sh, cfg = self.sh, self.cfg
        actions, rew, term, trunc, ended = sh["actions"], sh["rewards"], sh["terminated"], sh["truncated"], sh["ended"]
        ep_r, ep_score, ep_l, ep_frames = sh["ep_r"], sh["ep_score"], sh["ep_l"], sh["ep_frames"]
        for j, g in enumerate(self.games):
            i = self.lo + j
            r, _ = self._skip(g, int(actions[i]))
            self._push(i)
            g.agent_step += 1
            g.episode_return += r
            rew[i] = r
            lives = g.ale.lives()
            game_over = g.ale.game_over()
            # the frame cap counts from the episode's start state (a Memento episode gets the full budget)
            truncated = (not game_over) and g.frame - g.start_frame >= cfg.max_episode_frames
            life_lost = 0 < lives < g.lives  # SB3 EpisodicLifeEnv
            g.lives = lives
            term[i] = game_over or (cfg.episodic_life and life_lost)
            trunc[i] = truncated
            if not (game_over or truncated) and (cfg.episodic_life or cfg.fire_after_life_loss) and life_lost:
                # EpisodicLife soft reset: the game continues (unlike gymnasium's AtariPreprocessing, whose
                # terminal_on_life_loss makes the next reset() a full game reset); SB3/CleanRL step NOOP once,
                # then FireReset. Rewards of these injected steps go to the raw stats only (in training; in full
                # games with fire_after_life_loss they count for this step, so that returns add up).
                return_before = g.episode_return
                r0, _ = self._skip(g, 0)
                g.episode_return += r0
                if not g.ale.game_over() and cfg.fire_reset:
                    self._fire(g)
                if not cfg.episodic_life:
                    rew[i] += g.episode_return - return_before
                g.lives = g.ale.lives()
                game_over = g.ale.game_over()
                if not game_over:
                    self._fill(i, self.fb0)
            if game_over or truncated:
                ended[i] = True
                ep_r[i] = g.episode_return
                ep_score[i] = g.start_game_score + g.episode_return
                ep_l[i] = g.agent_step
                ep_frames[i] = g.frame
                sh["ep_episode_frames"][i] = g.frame - g.start_frame
                self._real_reset(i, g)
            else:
                ended[i] = False

    def clone(self, indices: list[int]) -> list[dict]:
        out = []
        for i in indices:
            g = self.games[i - self.lo]
            out.append({
                "ale_state": g.ale.cloneState(include_rng=True).serialize(),
                "lives": int(g.lives),
                "game_score": float(g.start_game_score + g.episode_return),
                "episode_return": float(g.episode_return),
                "start_game_score": float(g.start_game_score),
                "agent_step": int(g.agent_step),
                "frame": int(g.frame),
                "start_frame": int(g.start_frame),
                # the per-env no-op and start-state streams, so a resumed run replays the same future resets
                "rng_state": {"noop": g.noop_rng.bit_generator.state, "memento": g.memento_rng.bit_generator.state},
            })
        return out

    def restore(self, indices: list[int], states: list[dict]) -> None:
        for i, s in zip(indices, states):
            g = self.games[i - self.lo]
            g.ale.restoreState(ale_py.ALEState(bytes(s["ale_state"])))
            self.sh["obs"][i] = s["observation"]
            g.lives = int(s["lives"])
            g.episode_return = float(s["episode_return"])
            g.start_game_score = float(s["start_game_score"])
            g.agent_step = int(s["agent_step"])
            g.frame = int(s["frame"])
            g.start_frame = int(s.get("start_frame", 0))  # checkpoints before the per-episode cap: 0
            if "rng_state" in s:
                g.noop_rng.bit_generator.state = s["rng_state"]["noop"]
                g.memento_rng.bit_generator.state = s["rng_state"]["memento"]


_SHARED_FIELDS = {  # name -> (dtype, per-env shape)
    "obs": (np.uint8, (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE)),
    "actions": (np.int64, ()),
    "rewards": (np.float64, ()),
    "terminated": (np.bool_, ()),
    "truncated": (np.bool_, ()),
    "ended": (np.bool_, ()),
    "ep_r": (np.float64, ()),
    "ep_score": (np.float64, ()),
    "ep_l": (np.int64, ()),
    "ep_frames": (np.int64, ()),
    "ep_episode_frames": (np.int64, ()),
}


def _alloc_shared(ctx, num_envs: int) -> dict:
    shared = {}
    for name, (dtype, shape) in _SHARED_FIELDS.items():
        nbytes = int(np.dtype(dtype).itemsize * num_envs * int(np.prod(shape, dtype=np.int64)))
        shared[name] = (ctx.RawArray("B", max(nbytes, 1)), num_envs)
    return shared


def _views(shared: dict) -> dict:
    out = {}
    for name, (raw, n) in shared.items():
        dtype, shape = _SHARED_FIELDS[name]
        out[name] = np.frombuffer(raw, dtype=dtype, count=n * int(np.prod(shape, dtype=np.int64))).reshape(
            (n, *shape))
    return out


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}"


def _dispatch(block: _Block, cmd: str, arg):
    if cmd == "step":
        return block.step()
    if cmd == "reset":
        if arg is not None:  # a new seed: fresh emulators and generators
            block.seed(arg)
        return block.reset()
    if cmd == "clone":
        return block.clone(arg)
    if cmd == "restore":
        return block.restore(*arg)
    raise ValueError(f"unknown command {cmd!r}")


def _worker_main(conn, lo: int, hi: int, cfg: _Config, shared: dict, memento: dict | None) -> None:
    cv2.setNumThreads(1)  # one core per worker; the resize is tiny
    # Ctrl-C reaches the whole process group: the parent decides when to stop (and first saves env states)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        block = _Block(lo, hi, cfg, shared, memento)
        conn.send(("ok", None))
    except Exception as e:  # noqa: BLE001 - surfaced as one line in the parent
        conn.send(("error", _one_line(e)))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, KeyboardInterrupt, OSError):
            return
        if cmd == "close":
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", _dispatch(block, cmd, arg)))
        except KeyboardInterrupt:
            return
        except Exception as e:  # noqa: BLE001
            conn.send(("error", _one_line(e)))


@contextlib.contextmanager
def _bare_main():
    """Spawned workers would re-import the parent's __main__ script (and so torch); hide it while starting."""
    main = sys.modules.get("__main__")
    added = _HERE not in sys.path
    if added:
        sys.path.append(_HERE)  # so the child can import this module by name
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main
        if added:
            sys.path.remove(_HERE)


# ----------------------------------------------------------------------------------------------------------------
# Parent side: the Atari vector env
# ----------------------------------------------------------------------------------------------------------------


class MementoAtariVectorEnv(VectorEnv):
    """N deepmind-preprocessed Atari games in worker processes; SAME_STEP autoreset; optional Memento buffer."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env_id: str, num_envs: int, seed: int, *, memento_buffer=None, episodic_life: bool = True,
                 clip_rewards: bool = True, max_episode_frames: int = 108_000, noop_max: int = 30,
                 frame_skip: int = 4, num_workers: int | None = None, fire_after_life_loss: bool = False):
        self._procs, self._conns, self._blocks = [], [], []
        self.closed = False
        if int(num_envs) < 1:
            raise EnvError(f"num_envs is {num_envs}, expected >= 1")
        if int(frame_skip) < 1:
            raise EnvError(f"frame_skip is {frame_skip}, expected >= 1")
        self.spec_atari = atari_spec(env_id)
        self.num_envs = int(num_envs)
        self.env_id = env_id
        self.seed = int(seed)
        self.clip_rewards = bool(clip_rewards)
        self.env_info = {**atari_env_info(self.spec_atari, frame_skip, noop_max),
                         "max_episode_frames": int(max_episode_frames), "frame_cap_counts": FRAME_CAP_COUNTS}
        self.single_observation_space = gym.spaces.Box(0, 255, (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE), np.uint8)
        self.single_action_space = gym.spaces.Discrete(self.spec_atari.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.memento_buffer = load_buffer_for(memento_buffer, self.env_info)
        cfg = _Config(rom_path=self.spec_atari.rom_path, fire_reset=self.spec_atari.fire_reset,
                      frame_skip=int(frame_skip), noop_max=int(noop_max), episodic_life=bool(episodic_life),
                      max_episode_frames=int(max_episode_frames), seed=self.seed,
                      fire_after_life_loss=bool(fire_after_life_loss))
        self._ctx = mp.get_context("spawn")
        self._shared = _alloc_shared(self._ctx, self.num_envs)
        self._sh = _views(self._shared)
        memento = self._share_buffer(self.memento_buffer) if self.memento_buffer is not None else None
        self._memento = memento  # keep the shared blocks alive: freed blocks get reused by the heap
        nw = min(self.num_envs, os.cpu_count() or 1) if num_workers is None else int(num_workers)
        bounds = np.linspace(0, self.num_envs, max(nw, 1) + 1).round().astype(int)
        self._ranges = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        self._stepped = False
        if nw == 0:  # in-process (debugging, tiny tests)
            self._blocks = [_Block(0, self.num_envs, cfg, self._shared, memento)]
            self._ranges = [(0, self.num_envs)]
            return
        try:
            with _bare_main():
                for w, (lo, hi) in enumerate(self._ranges):
                    parent, child = self._ctx.Pipe()
                    p = self._ctx.Process(target=_worker_main, args=(child, lo, hi, cfg, self._shared, memento),
                                          daemon=True, name=f"memento_env-{w}")
                    p.start()
                    child.close()
                    self._procs.append(p)
                    self._conns.append(parent)
            for w in range(len(self._conns)):
                self._recv(w)
        except BaseException:
            self.close()
            raise

    def _share_buffer(self, buf: MementoBuffer) -> dict:
        m = len(buf)
        width = max(len(s) for s in buf.ale_states)
        states = self._ctx.RawArray("B", m * width)
        st = np.frombuffer(states, np.uint8).reshape(m, width)
        for k, s in enumerate(buf.ale_states):
            st[k, : len(s)] = np.frombuffer(s, np.uint8)
        obs = self._ctx.RawArray("B", buf.observations.nbytes)
        np.frombuffer(obs, np.uint8)[:] = buf.observations.reshape(-1)
        return {"observations": obs, "ale_states": states,
                "lengths": np.array([len(s) for s in buf.ale_states], np.int64),
                "lives": buf.lives.copy(), "game_scores": buf.game_scores.copy(),
                "agent_steps": buf.agent_steps.copy(), "frames": buf.frames.copy()}

    # -- plumbing ---------------------------------------------------------------------------------------------
    def _died(self, w: int) -> WorkerError:
        p = self._procs[w]
        p.join(timeout=1.0)
        return WorkerError(f"{self.env_id}: worker {w} died (exit code {p.exitcode})")

    def _send(self, w: int, msg) -> None:
        try:
            self._conns[w].send(msg)
        except OSError:  # a dead worker's pipe is broken: BrokenPipeError, ConnectionResetError
            raise self._died(w) from None

    def _recv(self, w: int):
        try:
            status, res = self._conns[w].recv()
        except (EOFError, OSError):
            raise self._died(w) from None
        if status != "ok":
            raise WorkerError(f"{self.env_id}: worker {w}: {res}")
        return res

    def _broadcast(self, cmd: str, arg=None) -> list:
        self._check_open()
        if self._blocks:
            return [_dispatch(self._blocks[0], cmd, arg)]
        for w in range(len(self._conns)):
            self._send(w, (cmd, arg))
        return [self._recv(w) for w in range(len(self._conns))]

    def _check_open(self) -> None:
        if self.closed:
            raise EnvError(f"{self.env_id}: the vector env is closed")

    def _worker_of(self, i: int) -> int:
        for w, (lo, hi) in enumerate(self._ranges):
            if lo <= i < hi:
                return w
        raise EnvError(f"env index {i} is out of range, expected 0..{self.num_envs - 1}")

    def _per_worker(self, cmd: str, indices: list[int], make_arg) -> dict:
        """One round trip to only the workers that own `indices`; returns {env index: result}."""
        self._check_open()
        groups: dict[int, list[int]] = {}
        for i in indices:
            groups.setdefault(self._worker_of(int(i)), []).append(int(i))
        results: dict[int, Any] = {}
        if self._blocks:
            replies = {w: _dispatch(self._blocks[0], cmd, make_arg(idx)) for w, idx in groups.items()}
        else:
            for w, idx in groups.items():
                self._send(w, (cmd, make_arg(idx)))
            replies = {w: self._recv(w) for w in groups}
        for w, idx in groups.items():
            results.update(zip(idx, replies[w] or [None] * len(idx)))
        return results

    # -- gymnasium API ----------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        reseed = None
        if seed is not None and (int(seed) != self.seed or self._stepped):
            reseed = int(seed)
            self.seed = reseed
        self._broadcast("reset", reseed)
        self._stepped = True
        return self._sh["obs"].copy(), {}

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise EnvError(f"actions have shape {actions.shape}, expected ({self.num_envs},)")
        self._sh["actions"][:] = actions
        self._broadcast("step")
        self._stepped = True
        sh = self._sh
        raw = sh["rewards"].astype(np.float32)
        rewards = np.sign(raw) if self.clip_rewards else raw  # reward clipping for training only
        infos: dict = {}
        ended = sh["ended"]
        if ended.any():
            infos["episode"] = {"r": sh["ep_r"].copy(), "score": sh["ep_score"].copy(), "l": sh["ep_l"].copy(),
                                "frames": sh["ep_frames"].copy(), "episode_frames": sh["ep_episode_frames"].copy()}
            infos["_episode"] = ended.copy()
        return sh["obs"].copy(), rewards, sh["terminated"].copy(), sh["truncated"].copy(), infos

    def clone_states(self, indices: list[int]) -> list[dict]:
        """Full state of envs `indices` now (agent-step boundary). Note: an env whose game ended in the last
        step has already been reset (SAME_STEP), so this clones the next episode's start state."""
        res = self._per_worker("clone", [int(i) for i in indices], lambda idx: idx)
        out = []
        for i in indices:
            d = dict(res[int(i)])
            d["observation"] = self._sh["obs"][int(i)].copy()
            out.append(d)
        return out

    def restore_states(self, indices: list[int], states: list[dict]) -> np.ndarray:
        """Continue envs `indices` exactly from `states` (bookkeeping included); returns their observations."""
        indices = check_states(indices, states, self.single_observation_space.shape)
        by_index = dict(zip(indices, states))
        self._per_worker("restore", indices, lambda idx: (idx, [by_index[i] for i in idx]))
        self._stepped = True
        return self._sh["obs"][indices].copy()

    def close_extras(self, **kwargs) -> None:
        for c in self._conns:
            with contextlib.suppress(Exception):
                c.send(("close", None))
        for p in self._procs:
            p.join(timeout=2.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=1.0)
            if p.is_alive():
                p.kill()
                p.join(timeout=1.0)
        for c in self._conns:
            with contextlib.suppress(Exception):
                c.close()
        self._procs, self._conns, self._blocks = [], [], []

    def close(self, **kwargs) -> None:
        if getattr(self, "closed", True) and not getattr(self, "_procs", None):
            return
        self.close_extras()
        self.closed = True

    def __del__(self):
        with contextlib.suppress(Exception):
            self.close()

    def __repr__(self) -> str:
        return f"MementoAtariVectorEnv({self.env_id}, num_envs={self.num_envs}, workers={max(len(self._procs), 1)})"


_STATE_KEYS = ("ale_state", "observation", "lives", "game_score", "episode_return", "start_game_score",
               "agent_step", "frame")


def check_states(indices: list[int], states: list[dict], obs_shape: tuple) -> list[int]:
    """One-line errors for states restore_states cannot take (either backend); returns the indices as ints."""
    indices = [int(i) for i in indices]
    if len(indices) != len(states):
        raise EnvError(f"restore_states: {len(indices)} indices but {len(states)} states")
    for s in states:
        missing = [k for k in _STATE_KEYS if k not in s]
        if missing:
            raise EnvError(f"restore_states: state is missing field '{missing[0]}'")
        if np.asarray(s["observation"]).shape != tuple(obs_shape):
            raise EnvError(f"restore_states: field 'observation' has shape {np.asarray(s['observation']).shape}"
                           f", expected {tuple(obs_shape)}")
    return indices


# ----------------------------------------------------------------------------------------------------------------
# MinAtar (Young & Tian 2019): the second game backend, in-process
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MinAtarSpec:
    env_id: str
    game: str  # minatar module name, e.g. "space_invaders"
    channels: int
    minimal_action_set: bool  # -v1: the game's minimal action set; -v0: all 6 actions (as minatar.gym)
    actions: tuple[int, ...]  # minatar action index of each agent action
    action_meanings: tuple[str, ...]

    @property
    def num_actions(self) -> int:
        return len(self.action_meanings)

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.channels, MINATAR_GRID, MINATAR_GRID)


def is_minatar_id(env_id: str) -> bool:
    return isinstance(env_id, str) and env_id.startswith("MinAtar/")


def _minatar_environment():
    import logging

    logging.getLogger().setLevel(max(logging.getLogger().level, logging.ERROR))  # its rendering-import warning
    from minatar.environment import Environment
    return Environment


def minatar_spec(env_id: str) -> MinAtarSpec:
    match = re.fullmatch(r"MinAtar/(\w+)-v([01])", env_id) if is_minatar_id(env_id) else None
    if match is None or match.group(1) not in MINATAR_GAMES:
        raise EnvError(f"env id {env_id!r}: expected 'MinAtar/<Game>-v1' (or -v0) with <Game> one of "
                       f"{', '.join(MINATAR_GAMES)}")
    game, channels = MINATAR_GAMES[match.group(1)]
    minimal = match.group(2) == "1"
    names = ("NOOP", "LEFT", "UP", "RIGHT", "DOWN", "FIRE")  # minatar's action_map n, l, u, r, d, f
    actions = _minatar_environment()(game).minimal_action_set() if minimal else list(range(6))
    return MinAtarSpec(env_id=env_id, game=game, channels=channels, minimal_action_set=minimal,
                       actions=tuple(int(a) for a in actions), action_meanings=tuple(names[a] for a in actions))


def minatar_env_info(spec: MinAtarSpec, sticky_action_prob: float = 0.1, difficulty_ramping: bool = True) -> dict:
    """Json-able description, the same fields as atari_env_info; `preprocessing` holds MinAtar's settings."""
    import minatar

    return {
        "env_id": spec.env_id,
        "rom": None,
        "ale_py_version": None,
        "minatar_version": getattr(minatar, "__version__", _package_version("minatar")),
        "num_actions": spec.num_actions,
        "action_meanings": list(spec.action_meanings),
        "preprocessing": {
            "backend": "minatar",
            "sticky_action_prob": float(sticky_action_prob),  # MinAtar's benchmark setting: 0.1
            "difficulty_ramping": bool(difficulty_ramping),  # MinAtar's benchmark setting: on
            "minimal_action_set": bool(spec.minimal_action_set),
            "obs_shape": list(spec.obs_shape),  # the bool grid, channels first, as uint8 0/1
        },
    }


def _package_version(name: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _encode(value):
    """A MinAtar game field as JSON: every dict is a type tag, so plain lists and scalars stay themselves."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, np.generic):
        return value
    if isinstance(value, np.generic):
        return {"np": value.dtype.str, "v": value.item()}
    if isinstance(value, np.ndarray):
        return {"nd": value.dtype.str, "shape": list(value.shape),
                "b64": base64.b64encode(np.ascontiguousarray(value).tobytes()).decode()}
    if isinstance(value, list):
        return [_encode(v) for v in value]
    if isinstance(value, tuple):
        return {"tuple": [_encode(v) for v in value]}
    if isinstance(value, dict):
        return {"dict": [[k, _encode(v)] for k, v in value.items()]}
    if isinstance(value, np.random.RandomState):
        name, key, pos, has_gauss, cached = value.get_state()
        return {"rs": [name, _encode(key), int(pos), int(has_gauss), float(cached)]}
    raise EnvError(f"MinAtar state: field of type {type(value).__name__} cannot be cloned")


def _decode(value):
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if not isinstance(value, dict):
        return value
    if "np" in value:
        return np.dtype(value["np"]).type(value["v"])
    if "nd" in value:
        return np.frombuffer(base64.b64decode(value["b64"]), np.dtype(value["nd"])).reshape(value["shape"]).copy()
    if "tuple" in value:
        return tuple(_decode(v) for v in value["tuple"])
    if "dict" in value:
        return {k: _decode(v) for k, v in value["dict"]}
    if "rs" in value:
        name, key, pos, has_gauss, cached = value["rs"]
        rng = np.random.RandomState()
        rng.set_state((name, _decode(key), pos, has_gauss, cached))
        return rng
    raise EnvError(f"MinAtar state: unknown tag {sorted(value)}")


def minatar_clone(env) -> bytes:
    """Everything a minatar.Environment's future depends on: the game object's fields, the sticky-action state
    (last action) and the RandomState (shared by wrapper and game after seed(), kept shared on restore)."""
    shared = env.env.random is env.random
    game = {k: v for k, v in vars(env.env).items() if not (shared and k == "random")}
    state = {"game": {k: _encode(v) for k, v in sorted(game.items())}, "last_action": int(env.last_action),
             "random": _encode(env.random), "shared_random": bool(shared)}
    return json.dumps(state, sort_keys=True, allow_nan=False).encode()


def minatar_restore(env, data: bytes) -> None:
    try:
        state = json.loads(bytes(data).decode())
        fields = {k: _decode(v) for k, v in state["game"].items()}
        rng = _decode(state["random"])
        last_action = int(state["last_action"])
    except (ValueError, KeyError, TypeError) as e:
        raise EnvError(f"MinAtar state: not a state of this backend ({_one_line(e)})") from None
    expected = set(vars(env.env)) - ({"random"} if state.get("shared_random") else set())
    if set(fields) != expected:
        missing = sorted(expected ^ set(fields))
        raise EnvError(f"MinAtar state: field '{missing[0]}' does not belong to game {env.env_name!r}")
    for k, v in fields.items():
        setattr(env.env, k, v)
    env.random, env.last_action = rng, last_action
    if state.get("shared_random"):
        env.env.random = rng


class MinAtarVectorEnv(VectorEnv):
    """N MinAtar games stepped in this process, with the same contract as MementoAtariVectorEnv: SAME_STEP
    autoreset, episode stats {"r", "score", "l", "frames", "episode_frames"}, clone/restore, Memento resets.
    One frame = one agent step (MinAtar has no frame skip); an episode is a whole game (no lives)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env_id: str, num_envs: int, seed: int, *, memento_buffer=None, clip_rewards: bool = True,
                 max_episode_frames: int = 108_000, sticky_action_prob: float = 0.1,
                 difficulty_ramping: bool = True):
        self.closed = False
        if int(num_envs) < 1:
            raise EnvError(f"num_envs is {num_envs}, expected >= 1")
        if not 0.0 <= float(sticky_action_prob) <= 1.0:
            raise EnvError(f"sticky_action_prob is {sticky_action_prob}, expected a probability in [0, 1]")
        self.spec_minatar = minatar_spec(env_id)
        self.env_id, self.num_envs, self.seed = env_id, int(num_envs), int(seed)
        self.clip_rewards, self.max_episode_frames = bool(clip_rewards), int(max_episode_frames)
        self.sticky_action_prob, self.difficulty_ramping = float(sticky_action_prob), bool(difficulty_ramping)
        self.env_info = {**minatar_env_info(self.spec_minatar, sticky_action_prob, difficulty_ramping),
                         "max_episode_frames": self.max_episode_frames, "frame_cap_counts": FRAME_CAP_COUNTS}
        shape = self.spec_minatar.obs_shape
        self.single_observation_space = gym.spaces.Box(0, 1, shape, np.uint8)
        self.single_action_space = gym.spaces.Discrete(self.spec_minatar.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.memento_buffer = load_buffer_for(memento_buffer, self.env_info)
        self._actions = np.asarray(self.spec_minatar.actions, np.int64)
        self._obs = np.zeros((self.num_envs, *shape), np.uint8)
        n = self.num_envs
        self._episode_return, self._start_game_score = np.zeros(n), np.zeros(n)
        self._agent_step, self._frame, self._start_frame = (np.zeros(n, np.int64) for _ in range(3))
        self._seed_games(self.seed)
        self._stepped = False

    def _seed_games(self, seed: int) -> None:
        # per-env streams from (seed, env index): the seeds of each episode's game RandomState (sticky actions and
        # spawns share it, as after minatar's seed()) and the Memento start-state sampling
        Environment = _minatar_environment()
        self.games, self._game_rngs, self._memento_rngs = [], [], []
        for i in range(self.num_envs):
            ss_game, ss_mem = np.random.SeedSequence([int(seed), i]).spawn(2)
            self.games.append(Environment(self.spec_minatar.game, sticky_action_prob=self.sticky_action_prob,
                                          difficulty_ramping=self.difficulty_ramping))
            self._game_rngs.append(np.random.Generator(np.random.PCG64(ss_game)))
            self._memento_rngs.append(np.random.Generator(np.random.PCG64(ss_mem)))

    def _fresh_future(self, i: int) -> None:
        """A new random stream for the episode starting on env i. MinAtar's reset draws (almost) nothing from the
        game's RandomState, so without this consecutive games replay shifted copies of one stream, and every
        restore of a stored state (which carries its RandomState) would replay that state's one fixed future."""
        self.games[i].seed(int(self._game_rngs[i].integers(2**31 - 1)))

    def _write_obs(self, i: int) -> None:
        self._obs[i] = self.games[i].state().transpose(2, 0, 1)  # (10, 10, C) bool -> (C, 10, 10) uint8

    def _real_reset(self, i: int) -> None:
        game = self.games[i]
        self._episode_return[i] = 0.0
        if self.memento_buffer is None:
            self._fresh_future(i)
            game.reset()
            self._start_game_score[i] = self._agent_step[i] = self._frame[i] = self._start_frame[i] = 0
            self._write_obs(i)
            return
        buf = self.memento_buffer  # Memento reset (Sec. 3.2.2): a uniformly sampled buffer state
        k = int(self._memento_rngs[i].integers(len(buf)))
        minatar_restore(game, buf.ale_states[k])
        self._fresh_future(i)  # the state's game, a future of its own (the stored RNG is for the fidelity check)
        self._obs[i] = buf.observations[k]
        self._start_game_score[i] = buf.game_scores[k]  # score offset kept out of the rewards
        self._agent_step[i] = buf.agent_steps[k]
        self._frame[i] = self._start_frame[i] = buf.frames[k]  # the episode's frame budget starts here

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (int(seed) != self.seed or self._stepped):
            self.seed = int(seed)
            self._seed_games(self.seed)
        for i in range(self.num_envs):
            self._real_reset(i)
        self._stepped = True
        return self._obs.copy(), {}

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise EnvError(f"actions have shape {actions.shape}, expected ({self.num_envs},)")
        n = self.num_envs
        raw = np.zeros(n, np.float32)
        terminated, truncated, ended = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        ep = {"r": np.zeros(n), "score": np.zeros(n), "l": np.zeros(n, np.int64), "frames": np.zeros(n, np.int64),
              "episode_frames": np.zeros(n, np.int64)}
        for i, game in enumerate(self.games):
            reward, terminal = game.act(int(self._actions[int(actions[i])]))
            self._write_obs(i)
            raw[i] = reward
            self._episode_return[i] += reward
            self._agent_step[i] += 1
            self._frame[i] += 1
            terminated[i] = terminal
            # the frame cap counts from the episode's start state, as for ALE
            truncated[i] = (not terminal) and self._frame[i] - self._start_frame[i] >= self.max_episode_frames
            if terminal or truncated[i]:
                ended[i] = True
                ep["r"][i] = self._episode_return[i]
                ep["score"][i] = self._start_game_score[i] + self._episode_return[i]
                ep["l"][i], ep["frames"][i] = self._agent_step[i], self._frame[i]
                ep["episode_frames"][i] = self._frame[i] - self._start_frame[i]
                self._real_reset(i)
        self._stepped = True
        infos: dict = {}
        if ended.any():
            infos["episode"], infos["_episode"] = ep, ended
        return self._obs.copy(), (np.sign(raw) if self.clip_rewards else raw), terminated, truncated, infos

    def clone_states(self, indices: list[int]) -> list[dict]:
        """Full state of envs `indices` now, in the Atari backend's format ("ale_state" holds MinAtar's JSON)."""
        out = []
        for i in (int(i) for i in indices):
            out.append({
                "ale_state": minatar_clone(self.games[i]), "observation": self._obs[i].copy(), "lives": 0,
                "game_score": float(self._start_game_score[i] + self._episode_return[i]),
                "episode_return": float(self._episode_return[i]),
                "start_game_score": float(self._start_game_score[i]), "agent_step": int(self._agent_step[i]),
                "frame": int(self._frame[i]), "start_frame": int(self._start_frame[i]),
                "rng_state": {"memento": self._memento_rngs[i].bit_generator.state,
                              "game": self._game_rngs[i].bit_generator.state}})
        return out

    def restore_states(self, indices: list[int], states: list[dict]) -> np.ndarray:
        indices = check_states(indices, states, self.single_observation_space.shape)
        for i, s in zip(indices, states):
            minatar_restore(self.games[i], s["ale_state"])
            self._obs[i] = s["observation"]
            self._episode_return[i], self._start_game_score[i] = s["episode_return"], s["start_game_score"]
            self._agent_step[i], self._frame[i] = s["agent_step"], s["frame"]
            self._start_frame[i] = s.get("start_frame", 0)
            if "rng_state" in s:
                self._memento_rngs[i].bit_generator.state = s["rng_state"]["memento"]
                if "game" in s["rng_state"]:  # states cloned before per-episode streams have none
                    self._game_rngs[i].bit_generator.state = s["rng_state"]["game"]
        self._stepped = True
        return self._obs[indices].copy()

    def close_extras(self, **kwargs) -> None:
        self.games = []

    def __repr__(self) -> str:
        return f"MinAtarVectorEnv({self.env_id}, num_envs={self.num_envs})"


# ----------------------------------------------------------------------------------------------------------------
# Non-Atari ids with vector observations (CartPole-v1): same step/info contract, in-process
# ----------------------------------------------------------------------------------------------------------------


class GymVectorEnv(VectorEnv):
    """Plain gymnasium envs, SAME_STEP autoreset, episode stats with "r", "score" (= r), "l", "frames" (= l)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env_id: str, num_envs: int, seed: int, clip_rewards: bool = False):
        self.closed = False
        self.envs = []
        try:
            self.envs = [gym.make(env_id) for _ in range(int(num_envs))]
        except gym.error.Error as e:
            raise EnvError(f"env id {env_id!r}: unknown to gymnasium and not an ale-py "
                           f"'<Game>{_ATARI_SUFFIX}' id ({_one_line(e)})") from None
        space = self.envs[0].observation_space
        if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
            raise EnvError(f"env id {env_id!r}: expected a 1-D Box observation space or an Atari "
                           f"'<Game>{_ATARI_SUFFIX}' id, got {space}")
        if not isinstance(self.envs[0].action_space, gym.spaces.Discrete):
            raise EnvError(f"env id {env_id!r}: expected a Discrete action space, got {self.envs[0].action_space}")
        self.env_id, self.num_envs, self.seed, self.clip_rewards = env_id, int(num_envs), int(seed), clip_rewards
        self.single_observation_space = gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32),
                                                       space.shape, np.float32)
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.env_info = {"env_id": env_id, "rom": None, "ale_py_version": None,
                         "num_actions": int(self.single_action_space.n), "action_meanings": None,
                         "preprocessing": {}}
        self._ret = np.zeros(self.num_envs)
        self._len = np.zeros(self.num_envs, np.int64)
        self._obs = np.zeros((self.num_envs, *space.shape), np.float32)
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None or not self._seeded:
            base = self.seed if seed is None else int(seed)
            seeds = [base + i for i in range(self.num_envs)]
            self._seeded = True
        else:
            seeds = [None] * self.num_envs
        for i, (env, s) in enumerate(zip(self.envs, seeds)):
            self._obs[i] = env.reset(seed=s)[0]
        self._ret[:] = 0
        self._len[:] = 0
        return self._obs.copy(), {}

    def step(self, actions):
        actions = np.asarray(actions)
        rew = np.zeros(self.num_envs, np.float32)
        term = np.zeros(self.num_envs, bool)
        trunc = np.zeros(self.num_envs, bool)
        ended = np.zeros(self.num_envs, bool)
        ep_r, ep_l = np.zeros(self.num_envs), np.zeros(self.num_envs, np.int64)
        for i, env in enumerate(self.envs):
            obs, r, te, tr, _ = env.step(int(actions[i]))
            rew[i], term[i], trunc[i] = r, te, tr
            self._ret[i] += r
            self._len[i] += 1
            if te or tr:
                ended[i], ep_r[i], ep_l[i] = True, self._ret[i], self._len[i]
                self._ret[i], self._len[i] = 0.0, 0
                obs, _ = env.reset()
            self._obs[i] = obs
        infos: dict = {}
        if ended.any():
            infos["episode"] = {"r": ep_r, "score": ep_r.copy(), "l": ep_l, "frames": ep_l.copy()}
            infos["_episode"] = ended
        return self._obs.copy(), (np.sign(rew) if self.clip_rewards else rew), term, trunc, infos

    # no clone_states / restore_states: only Atari ids can be cloned (callers test hasattr)

    def close_extras(self, **kwargs) -> None:
        for env in self.envs:
            env.close()


def make_vector_env(env_id: str, num_envs: int, seed: int, *, memento_buffer: str | Path | None = None,
                    episodic_life: bool = True, clip_rewards: bool = True, max_episode_frames: int = 108_000,
                    noop_max: int = 30, frame_skip: int = 4, num_workers: int | None = None,
                    sticky_action_prob: float = 0.1, difficulty_ramping: bool = True,
                    fire_after_life_loss: bool = False) -> VectorEnv:
    """Atari `*NoFrameskip-v4` -> deepmind-stack MementoAtariVectorEnv; `MinAtar/<Game>-v1` -> MinAtarVectorEnv
    (sticky_action_prob, difficulty_ramping: MinAtar's settings; episodic_life, noop_max, frame_skip, num_workers:
    Atari's); 1-D-obs gymnasium ids -> GymVectorEnv.

    SAME_STEP autoreset. infos["episode"] = {"r", "score", "l", "frames", "episode_frames"} and infos["_episode"]
    appear only on steps where some env's game ended (game over or frame cap), never on a mere life loss. In a
    Memento episode "r" is the return since the restored start state, "score" = the start state's game score +
    "r", "l" / "frames" continue the stored game's counters, and "episode_frames" counts the frames since the start
    state (the frame cap counts those). `memento_buffer` may also be an already loaded MementoBuffer.
    num_workers: None = min(num_envs, cpu count); 0 = run in-process. fire_after_life_loss (Atari, full games): the
    NOOP + FIRE that training's EpisodicLife soft reset injects after a lost life, also without episodic_life.
    """
    if is_minatar_id(env_id):
        return MinAtarVectorEnv(env_id, num_envs, seed, memento_buffer=memento_buffer, clip_rewards=clip_rewards,
                                max_episode_frames=max_episode_frames, sticky_action_prob=sticky_action_prob,
                                difficulty_ramping=difficulty_ramping)
    if is_atari_id(env_id):
        return MementoAtariVectorEnv(env_id, num_envs, seed, memento_buffer=memento_buffer,
                                     episodic_life=episodic_life, clip_rewards=clip_rewards,
                                     max_episode_frames=max_episode_frames, noop_max=noop_max,
                                     frame_skip=frame_skip, num_workers=num_workers,
                                     fire_after_life_loss=fire_after_life_loss)
    if memento_buffer is not None:
        raise EnvError(f"env id {env_id!r}: a Memento buffer needs an Atari '<Game>{_ATARI_SUFFIX}' or a "
                       f"'MinAtar/<Game>-v1' id")
    # CartPole has no reward to clip (all +1); clip_rewards is honoured anyway for symmetry
    return GymVectorEnv(env_id, num_envs, seed, clip_rewards=clip_rewards)


# ----------------------------------------------------------------------------------------------------------------
# The Memento buffer file
# ----------------------------------------------------------------------------------------------------------------

_ROW_FIELDS = {  # npz field -> (dtype, per-row shape or None for "any"), besides ale_states / metadata
    "ale_state_lengths": (np.int64, ()),
    "observations": (np.uint8, None),  # (4, 84, 84) for Atari, (C, 10, 10) for MinAtar: checked per game
    "max_returns": (np.float64, ()),
    "game_scores": (np.float64, ()),
    "start_game_scores": (np.float64, ()),
    "agent_steps": (np.int64, ()),
    "frames": (np.int64, ()),
    "lives": (np.int64, ()),
}
_META_TYPES = {"format_version": int, "env_id": str, "rom": (str, type(None)), "ale_py_version": (str, type(None)),
               "num_actions": int, "action_meanings": (list, type(None)), "preprocessing": dict, "provenance": dict,
               "created_at": str}


@dataclass
class MementoBuffer:
    ale_states: list[bytes]  # emulator states: ALE's serialization, or a MinAtar game's JSON (memento_env clones)
    observations: np.ndarray  # uint8 (M, 4, 84, 84) Atari frame stacks, or (M, C, 10, 10) MinAtar grids
    max_returns: np.ndarray  # float64 (M,) max raw return of the state's episode (eq. 3.3)
    game_scores: np.ndarray  # float64 (M,) game score at the state
    start_game_scores: np.ndarray  # float64 (M,) game score at the start state of the state's episode
    agent_steps: np.ndarray  # int64 (M,)
    frames: np.ndarray  # int64 (M,) emulator frames within the game
    lives: np.ndarray  # int64 (M,)
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ale_states)

    def state(self, i: int) -> dict:
        """The state dict of row i, as clone_states returns it (restore_states accepts it)."""
        return {"ale_state": self.ale_states[i], "observation": self.observations[i].copy(),
                "lives": int(self.lives[i]), "game_score": float(self.game_scores[i]),
                "episode_return": float(self.game_scores[i] - self.start_game_scores[i]),
                "start_game_score": float(self.start_game_scores[i]), "agent_step": int(self.agent_steps[i]),
                "frame": int(self.frames[i])}

    @classmethod
    def from_states(cls, states: list[dict], max_returns, env_info: dict, provenance: dict) -> MementoBuffer:
        if not isinstance(provenance, dict):
            raise BufferError(f"memento buffer: field 'provenance' is {type(provenance).__name__}, expected a dict")
        max_returns = np.asarray(max_returns, np.float64).reshape(-1)
        if len(max_returns) != len(states):
            raise BufferError(f"memento buffer: field 'max_returns' has {len(max_returns)} entries, "
                              f"expected {len(states)} (one per state)")
        meta = {"format_version": FORMAT_VERSION, "env_id": env_info["env_id"], "rom": env_info.get("rom"),
                "ale_py_version": env_info.get("ale_py_version"), "num_actions": int(env_info["num_actions"]),
                "action_meanings": env_info.get("action_meanings"),
                "preprocessing": dict(env_info.get("preprocessing") or {}), "provenance": dict(provenance),
                "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        obs_shape = (0, FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE)
        return cls(
            ale_states=[bytes(s["ale_state"]) for s in states],
            observations=np.stack([np.asarray(s["observation"], np.uint8) for s in states]) if states else
            np.zeros(obs_shape, np.uint8),
            max_returns=max_returns,
            game_scores=np.array([s["game_score"] for s in states], np.float64),
            start_game_scores=np.array([s["start_game_score"] for s in states], np.float64),
            agent_steps=np.array([s["agent_step"] for s in states], np.int64),
            frames=np.array([s["frame"] for s in states], np.int64),
            lives=np.array([s["lives"] for s in states], np.int64),
            metadata=meta,
        )

    def _arrays(self) -> dict:
        m = len(self)
        width = max((len(s) for s in self.ale_states), default=0)
        states = np.zeros((m, width), np.uint8)
        for k, s in enumerate(self.ale_states):
            states[k, : len(s)] = np.frombuffer(s, np.uint8)
        return {
            "ale_states": states,
            "ale_state_lengths": np.array([len(s) for s in self.ale_states], np.int64),
            "observations": np.ascontiguousarray(self.observations, np.uint8),
            "max_returns": np.asarray(self.max_returns, np.float64),
            "game_scores": np.asarray(self.game_scores, np.float64),
            "start_game_scores": np.asarray(self.start_game_scores, np.float64),
            "agent_steps": np.asarray(self.agent_steps, np.int64),
            "frames": np.asarray(self.frames, np.int64),
            "lives": np.asarray(self.lives, np.int64),
            "metadata": np.array(_dump_metadata(self.metadata)),  # 0-d unicode, no pickle
        }

    def save(self, path: str | Path) -> None:
        """Atomic write: temp file in the same folder, then os.replace. Validates first (never writes a bad file)."""
        path = Path(path)
        try:
            arrays = self._arrays()
        except TypeError as e:
            raise BufferError(f"{path}: field 'metadata' is not JSON-serialisable ({_one_line(e)})") from None
        _check_arrays(arrays, str(path))
        _check_observations(arrays["observations"], _parse_metadata(arrays["metadata"], str(path)), str(path))
        # through a file object: np.savez would append ".npz" to a bare name
        atomic_write(path, lambda f: np.savez_compressed(f, **arrays))

    @classmethod
    def load(cls, path: str | Path, expect_env_info: dict | None = None) -> MementoBuffer:
        """Validate everything; every problem is a one-line BufferError naming the file and the field."""
        p = str(path)
        if not os.path.exists(p):
            raise BufferError(f"{p}: file not found (expected a Memento buffer .npz)")
        try:
            npz = np.load(p, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - truncated / not a zip / not npy
            raise BufferError(f"{p}: not a readable .npz file ({_one_line(e)}); expected a Memento buffer") from None
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise BufferError(f"{p}: is a single .npy array, expected a Memento buffer .npz")
        arrays = {}
        with npz:
            for name in ("metadata", "ale_states", *_ROW_FIELDS):
                if name not in npz.files:
                    raise BufferError(f"{p}: missing field '{name}'")
                try:
                    arrays[name] = npz[name]
                except ValueError as e:
                    if "allow_pickle" in str(e) or "Object arrays" in str(e):
                        raise BufferError(f"{p}: field '{name}' is a pickled object array, expected a plain "
                                          f"numeric array (allow_pickle=False)") from None
                    raise BufferError(f"{p}: field '{name}' is unreadable ({_one_line(e)})") from None
                except Exception as e:  # noqa: BLE001 - zip member truncated / crc error
                    raise BufferError(f"{p}: field '{name}' is unreadable ({_one_line(e)})") from None
        _check_arrays(arrays, p)
        meta = _parse_metadata(arrays["metadata"], p)
        _check_observations(arrays["observations"], meta, p)
        if meta["format_version"] != FORMAT_VERSION:
            raise BufferError(f"{p}: field 'metadata.format_version' is {meta['format_version']!r}, "
                              f"expected {FORMAT_VERSION}")
        if meta["ale_py_version"] is not None and meta["ale_py_version"] != ale_py.__version__:
            raise BufferError(f"{p}: field 'metadata.ale_py_version' is {meta['ale_py_version']!r}, expected "
                              f"{ale_py.__version__!r} (serialized ALE states are not portable across versions)")
        if expect_env_info is not None:
            try:
                check_same_game(expect_env_info, meta, p)
            except IncompatibleError as e:
                raise BufferIncompatibleError(str(e)) from None
        lengths = arrays["ale_state_lengths"]
        states = arrays["ale_states"]
        return cls(
            ale_states=[states[k, : lengths[k]].tobytes() for k in range(len(lengths))],
            observations=arrays["observations"], max_returns=arrays["max_returns"],
            game_scores=arrays["game_scores"], start_game_scores=arrays["start_game_scores"],
            agent_steps=arrays["agent_steps"], frames=arrays["frames"], lives=arrays["lives"], metadata=meta,
        )


def _dump_metadata(meta: dict) -> str:
    return json.dumps(meta, sort_keys=True, allow_nan=False)


def _check_arrays(arrays: dict, where: str) -> None:
    st = arrays["ale_states"]
    if st.dtype != np.uint8 or st.ndim != 2:
        raise BufferError(f"{where}: field 'ale_states' has dtype {st.dtype} shape {st.shape}, expected uint8 (M, L)")
    m = st.shape[0]
    if m == 0:
        raise BufferError(f"{where}: field 'ale_states' is empty, expected at least one state")
    for name, (dtype, shape) in _ROW_FIELDS.items():
        a = arrays[name]
        if shape is None:  # per-game row shape, checked once the metadata names the game
            shape = a.shape[1:] if a.ndim >= 2 else (None,)
        if a.dtype != dtype or a.shape != (m, *shape):
            raise BufferError(f"{where}: field '{name}' has dtype {a.dtype} shape {a.shape}, expected "
                              f"{np.dtype(dtype).name} shape {(m, *shape)}")
    lengths = arrays["ale_state_lengths"]
    if (lengths <= 0).any() or (lengths > st.shape[1]).any():
        raise BufferError(f"{where}: field 'ale_state_lengths' has values outside 1..{st.shape[1]}")
    md = arrays["metadata"]
    if md.shape != () or md.dtype.kind != "U":
        raise BufferError(f"{where}: field 'metadata' has dtype {md.dtype} shape {md.shape}, expected a 0-d "
                          f"unicode JSON string")


def _check_observations(observations: np.ndarray, meta: dict, where: str) -> None:
    env_id = meta.get("env_id")
    if not (is_atari_id(env_id) or is_minatar_id(env_id)):
        return
    try:
        expected = observation_shape(env_id)
    except EnvError as e:
        raise BufferError(f"{where}: field 'metadata.env_id': {e}") from None
    if tuple(observations.shape[1:]) != tuple(expected):
        raise BufferError(f"{where}: field 'observations' has rows of shape {tuple(observations.shape[1:])}, "
                          f"expected {tuple(expected)} for {env_id}")


def _parse_metadata(md: np.ndarray, where: str) -> dict:
    try:
        meta = json.loads(str(md[()]))
    except json.JSONDecodeError as e:
        raise BufferError(f"{where}: field 'metadata' is not valid JSON ({e.msg})") from None
    if not isinstance(meta, dict):
        raise BufferError(f"{where}: field 'metadata' is a JSON {type(meta).__name__}, expected an object")
    for key, types_ in _META_TYPES.items():
        if key not in meta:
            raise BufferError(f"{where}: missing field 'metadata.{key}'")
        if not isinstance(meta[key], types_) or (types_ is int and isinstance(meta[key], bool)):
            raise BufferError(f"{where}: field 'metadata.{key}' is {type(meta[key]).__name__}, expected "
                              f"{types_.__name__ if isinstance(types_, type) else types_[0].__name__}")
    return meta


# ----------------------------------------------------------------------------------------------------------------
# Restore fidelity
# ----------------------------------------------------------------------------------------------------------------


def check_restore_fidelity(env_id: str, states: list[dict], num_steps: int = 200, seed: int = 0,
                           max_states: int = 8, frame_skip: int = 4) -> None:
    """Restore a sample of `states` into two emulators with different histories, play the same random actions
    in both for `num_steps` agent steps and compare rewards, game-over flags and screens at every agent step.
    Raises RestoreFidelityError naming the game on the first divergence."""
    if is_minatar_id(env_id):
        return _check_minatar_fidelity(env_id, states, num_steps, seed, max_states)
    spec = atari_spec(env_id)
    if not states:
        return
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(states), size=min(max_states, len(states)), replace=False)
    a, b = _new_ale(spec.rom_path, seed), _new_ale(spec.rom_path, seed + 1)
    acts = a.getMinimalActionSet()
    for _ in range(97):  # b gets a different history than the fresh a
        b.act(acts[int(rng.integers(len(acts)))])
    h, w = a.getScreenDims()
    sa, sb = np.empty((h, w), np.uint8), np.empty((h, w), np.uint8)
    for k in pick:
        data = bytes(states[int(k)]["ale_state"])
        try:
            a.restoreState(ale_py.ALEState(data))
            b.restoreState(ale_py.ALEState(data))
        except Exception as e:  # noqa: BLE001
            raise RestoreFidelityError(f"{env_id}: state {int(k)} cannot be restored ({_one_line(e)})") from None
        for t in range(num_steps):
            act = acts[int(rng.integers(len(acts)))]
            ra = rb = 0
            for _ in range(frame_skip):
                ra += a.act(act)
                rb += b.act(act)
            a.getScreenGrayscale(sa)
            b.getScreenGrayscale(sb)
            if ra != rb or a.game_over() != b.game_over() or a.lives() != b.lives() or not np.array_equal(sa, sb):
                raise RestoreFidelityError(
                    f"{env_id}: restored state {int(k)} diverges between two emulators after {t + 1} agent steps "
                    f"(ale-py {ale_py.__version__} does not restore ROM '{spec.rom}' faithfully); refusing its states")
            if a.game_over():
                break
        for _ in range(int(rng.integers(1, 50))):  # keep the two histories different for the next state
            b.act(acts[int(rng.integers(len(acts)))])


def _check_minatar_fidelity(env_id: str, states: list[dict], num_steps: int, seed: int, max_states: int) -> None:
    """MinAtar's version of the check: two games with different histories (and RNG streams) restore each state,
    show its stored observation, and replay the same random actions identically (sticky-action draws included)."""
    spec = minatar_spec(env_id)
    if not states:
        return
    Environment = _minatar_environment()
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(states), size=min(max_states, len(states)), replace=False)
    a, b = Environment(spec.game), Environment(spec.game)
    a.seed(seed)
    b.seed(seed + 1)
    for _ in range(97):  # b gets a different history than the fresh a
        b.act(int(rng.integers(6)))
    actions = spec.actions
    for k in pick:
        s = states[int(k)]
        try:
            minatar_restore(a, s["ale_state"])
            minatar_restore(b, s["ale_state"])
        except EnvError as e:
            raise RestoreFidelityError(f"{env_id}: state {int(k)} cannot be restored ({e})") from None
        if not np.array_equal(a.state().transpose(2, 0, 1), np.asarray(s["observation"])):
            raise RestoreFidelityError(f"{env_id}: restored state {int(k)} does not show its stored observation")
        for t in range(num_steps):
            act = actions[int(rng.integers(len(actions)))]
            ra, ta = a.act(act)
            rb, tb = b.act(act)
            if ra != rb or ta != tb or not np.array_equal(a.state(), b.state()):
                raise RestoreFidelityError(f"{env_id}: restored state {int(k)} diverges between two games after "
                                           f"{t + 1} steps; refusing its states")
            if ta:
                break
        for _ in range(int(rng.integers(1, 50))):  # keep the two histories different for the next state
            b.act(int(rng.integers(6)))


__all__ = [
    "AtariSpec", "MementoAtariVectorEnv", "BufferError", "BufferIncompatibleError", "EnvError", "GymVectorEnv",
    "IncompatibleError", "MementoBuffer", "RestoreFidelityError", "WorkerError", "atari_env_info", "atari_spec",
    "check_restore_fidelity", "check_same_game", "env_info_for", "is_atari_id", "is_minatar_id", "make_vector_env",
    "MinAtarSpec", "MinAtarVectorEnv", "minatar_spec", "observation_shape", "rom_name", "FRAME_CAP_COUNTS",
]
