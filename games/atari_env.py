"""games/atari_env.py — the Atari backend: ale-py `*NoFrameskip-v4` ids with the deepmind stack, in worker processes.

Each worker process drives several `ale_py.ALEInterface`s (a `_Block`) and writes observations straight into shared
memory; the parent (`MementoAtariVectorEnv`) sends commands over pipes. The deepmind stack is SB3's: NoopReset,
MaxAndSkip, EpisodicLife, FireReset, WarpFrame (84x84 gray, INTER_AREA) and a 4-frame stack; reward clipping is the
parent's, for training only. v4 has no sticky actions; `repeat_action_probability` > 0 (Machado et al. 2018: 0.25) makes
each emulator frame repeat the previous frame's action with that probability, drawn from the env's own stream. States are `cloneState(include_rng=True)` serialized, stored with their observation
(restoreState does not redraw the screen). What the backend shares with MinAtar (the Memento reset, the episode
counters and frame budget, the buffer, the state check) lives in memento_env. This module must not import torch: its
worker processes stay small (numpy, cv2, gymnasium and ale_py only).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import re
import signal
import sys
import types
from dataclasses import dataclass
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import ale_py
from ale_py import roms

from memento_env import (ATARI_SUFFIX, FRAME_CAP_COUNTS, EnvError, Episode, MementoBuffer, RestoreFidelityError,
                         WorkerError, check_states, is_atari_id, load_buffer_for, memento_reset, one_line)

SCREEN_SIZE = 84  # WarpFrame
FRAME_STACK = 4  # FrameStack
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # where `games` is a package
ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # no banner per emulator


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


def rom_name(env_id: str) -> str:
    """'BreakoutNoFrameskip-v4' -> 'breakout', 'MontezumaRevengeNoFrameskip-v4' -> 'montezuma_revenge'."""
    camel = env_id[: -len(ATARI_SUFFIX)]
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
        raise EnvError(f"env id {env_id!r}: expected an ale-py '<Game>{ATARI_SUFFIX}' id")
    rom = rom_name(env_id)
    if rom not in roms.get_all_rom_ids():
        raise EnvError(f"env id {env_id!r}: no ale-py ROM named {rom!r} (expected e.g. 'BreakoutNoFrameskip-v4')")
    rom_path = str(roms.get_rom_path(rom))
    ale = _new_ale(rom_path, 0)
    meanings = tuple(a.name for a in ale.getMinimalActionSet())
    fire = len(meanings) >= 3 and meanings[1] == "FIRE"
    return AtariSpec(env_id=env_id, rom=rom, rom_path=rom_path, action_meanings=meanings, fire_reset=fire)


def atari_env_info(spec: AtariSpec, frame_skip: int = 4, noop_max: int = 30,
                   repeat_action_probability: float = 0.0) -> dict:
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
            "repeat_action_probability": float(repeat_action_probability),  # v4: 0 (no sticky actions)
            "full_action_space": False,
            "fire_reset": bool(spec.fire_reset),
        },
    }


def env_info_for(env_id: str, preprocessing: dict | None = None) -> tuple[dict, dict]:
    """The env_info this backend builds now for `env_id` with a checkpoint's `preprocessing` settings, and the
    make_vector_env keyword arguments that reproduce them (game_backends.env_info_for)."""
    p = preprocessing or {}
    kwargs = {"noop_max": int(p.get("noop_max", 30)), "frame_skip": int(p.get("frame_skip", 4)),
              "repeat_action_probability": float(p.get("repeat_action_probability", 0.0))}
    return atari_env_info(atari_spec(env_id), **kwargs), kwargs


def observation_shape(env_id: str) -> tuple[int, int, int]:
    return (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE)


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
    repeat_action_probability: float = 0.0  # sticky actions per emulator frame (v4: 0)


class _Game:
    """One emulator plus its episode bookkeeping (an episode = a whole game, all lives)."""

    __slots__ = ("ale", "pristine", "actions", "noop_rng", "memento_rng", "sticky_rng", "held", "lives", "ep")

    def __init__(self, rom_path: str, seed: int, env_index: int, ale: ale_py.ALEInterface | None = None,
                 pristine: ale_py.ALEState | None = None):
        # per-env streams from (seed, env index): ALE seed, no-op counts, Memento start-state sampling, sticky
        # actions (ours, not the ALE's: its RNG is part of a state, so a restored state would replay one future). A reseed
        # keeps the emulator (`ale`, rewound to its `pristine` state as loaded, so that its states' bytes do not
        # depend on the games it played before): a new one costs ~0.4 s (loadROM), and with
        # repeat_action_probability 0 its RNG plays no part in a game (the no-ops come from noop_rng)
        ss_ale, ss_noop, ss_mem, ss_sticky = np.random.SeedSequence([int(seed), int(env_index)]).spawn(4)
        if ale is None:
            ale = _new_ale(rom_path, int(ss_ale.generate_state(1)[0]))
            pristine = ale.cloneState(include_rng=True)
        else:
            ale.restoreState(pristine)
        self.ale, self.pristine = ale, pristine
        self.actions = self.ale.getMinimalActionSet()
        self.noop_rng = np.random.Generator(np.random.PCG64(ss_noop))
        self.memento_rng = np.random.Generator(np.random.PCG64(ss_mem))
        self.sticky_rng = np.random.Generator(np.random.PCG64(ss_sticky))
        self.held = 0  # index of the action the emulator plays now (NOOP after a reset, as the ALE's)
        self.lives = self.ale.lives()
        self.ep = Episode()


class _Block:
    """Envs [lo, hi) of the vector env; views into the shared arrays; runs in a worker (or in-process)."""

    def __init__(self, lo: int, hi: int, cfg: _Config, shared: dict, memento: dict | None):
        self.lo, self.hi, self.cfg = lo, hi, cfg
        self.sh = _views(shared)
        self.stats = {"r": self.sh["ep_r"], "score": self.sh["ep_score"], "l": self.sh["ep_l"],
                      "frames": self.sh["ep_frames"], "episode_frames": self.sh["ep_episode_frames"]}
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
        """MaxAndSkip: repeat `action` frame_skip frames, sum raw rewards; screen max of last two in self.fb0. With
        sticky actions each frame keeps the previous frame's action with probability repeat_action_probability."""
        ale, act, skip, p = g.ale, g.actions[action], self.cfg.frame_skip, self.cfg.repeat_action_probability
        reward, frames, fb0 = 0.0, 0, self.fb0
        sticks = g.sticky_rng.random(skip) < p if p > 0 else None
        for f in range(skip):
            if sticks is not None:
                g.held = g.held if sticks[f] else action
                act = g.actions[g.held]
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
        g.ep.frame += frames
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
            g.ep.episode_return += r  # reset-step rewards count for the raw episode stats, not for training
            if g.ale.game_over():
                return False
        return True

    def _new_game(self, i: int, g: _Game) -> None:
        """Real reset without a buffer: reset_game, NoopReset (1..noop_max single-frame NOOPs), FireReset."""
        ale = g.ale
        for _ in range(10):  # a game that ends during its own reset is restarted (as SB3 does)
            ale.reset_game()
            g.ep.new_game()
            g.held = 0
            ok = True
            noops = int(g.noop_rng.integers(1, self.cfg.noop_max + 1)) if self.cfg.noop_max > 0 else 0
            for _ in range(noops):
                g.ep.episode_return += ale.act(g.actions[0])
                g.ep.frame += 1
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
        """memento_env.memento_reset from the buffer in shared memory. Sticky actions, if on, come from the env's own
        stream (a fresh future per reset); without them the future depends on the agent's actions alone."""
        m = self.memento

        def restore(k: int) -> None:
            g.ale.restoreState(ale_py.ALEState(self.m_states[k, : m["lengths"][k]].tobytes()))
            # restoreState does not refresh the screen: the first obs is the stored stack, never the screen
            self.sh["obs"][i] = self.m_obs[k]
            g.lives = int(m["rows"].lives[k])
            g.held = 0

        memento_reset(g.ep, m["rows"], g.memento_rng, restore)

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
        for j, g in enumerate(self.games):
            i = self.lo + j
            r, _ = self._skip(g, int(actions[i]))
            self._push(i)
            g.ep.agent_step += 1
            g.ep.episode_return += r
            rew[i] = r
            lives = g.ale.lives()
            game_over = g.ale.game_over()
            truncated = (not game_over) and g.ep.frame_budget_spent(cfg.max_episode_frames)
            life_lost = 0 < lives < g.lives  # SB3 EpisodicLifeEnv
            g.lives = lives
            term[i] = game_over or (cfg.episodic_life and life_lost)
            trunc[i] = truncated
            if not (game_over or truncated) and (cfg.episodic_life or cfg.fire_after_life_loss) and life_lost:
                # EpisodicLife soft reset: the game continues (unlike gymnasium's AtariPreprocessing, whose
                # terminal_on_life_loss makes the next reset() a full game reset); SB3/CleanRL step NOOP once,
                # then FireReset. Rewards of these injected steps go to the raw stats only (in training; in full
                # games with fire_after_life_loss they count for this step, so that returns add up).
                return_before = g.ep.episode_return
                r0, _ = self._skip(g, 0)
                g.ep.episode_return += r0
                if not g.ale.game_over() and cfg.fire_reset:
                    self._fire(g)
                if not cfg.episodic_life:
                    rew[i] += g.ep.episode_return - return_before
                g.lives = g.ale.lives()
                game_over = g.ale.game_over()
                if not game_over:
                    self._fill(i, self.fb0)
            if game_over or truncated:
                ended[i] = True
                g.ep.write_stats(self.stats, i)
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
                **g.ep.state_fields(),
                # the per-env no-op and start-state streams, so a resumed run replays the same future resets
                "rng_state": {"noop": g.noop_rng.bit_generator.state, "memento": g.memento_rng.bit_generator.state,
                              "sticky": g.sticky_rng.bit_generator.state, "held": int(g.held)},
            })
        return out

    def restore(self, indices: list[int], states: list[dict]) -> None:
        for i, s in zip(indices, states):
            g = self.games[i - self.lo]
            g.ale.restoreState(ale_py.ALEState(bytes(s["ale_state"])))
            self.sh["obs"][i] = s["observation"]
            g.lives = int(s["lives"])
            g.ep.restore(s)
            if "rng_state" in s:
                g.noop_rng.bit_generator.state = s["rng_state"]["noop"]
                g.memento_rng.bit_generator.state = s["rng_state"]["memento"]
                if "sticky" in s["rng_state"]:  # states cloned before sticky actions existed keep the env's stream
                    g.sticky_rng.bit_generator.state = s["rng_state"]["sticky"]
                    g.held = int(s["rng_state"]["held"])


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
        conn.send(("error", one_line(e)))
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
            conn.send(("error", one_line(e)))


@contextlib.contextmanager
def _bare_main():
    """Spawned workers would re-import the parent's __main__ script (and so torch); hide it while starting."""
    main = sys.modules.get("__main__")
    added = _ROOT not in sys.path
    if added:
        sys.path.append(_ROOT)  # so the child can import this module (games.atari_env) by name
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is not None:
            sys.modules["__main__"] = main
        if added:
            sys.path.remove(_ROOT)


# ----------------------------------------------------------------------------------------------------------------
# Parent side: the Atari vector env
# ----------------------------------------------------------------------------------------------------------------


class MementoAtariVectorEnv(VectorEnv):
    """N deepmind-preprocessed Atari games in worker processes; SAME_STEP autoreset; optional Memento buffer
    (memento_env.ClonableVectorEnv)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, env_id: str, num_envs: int, seed: int, *, memento_buffer=None, episodic_life: bool = True,
                 clip_rewards: bool = True, max_episode_frames: int = 108_000, noop_max: int = 30,
                 frame_skip: int = 4, num_workers: int | None = None, fire_after_life_loss: bool = False,
                 repeat_action_probability: float = 0.0):
        self._procs, self._conns, self._blocks = [], [], []
        self.closed = False
        if int(num_envs) < 1:
            raise EnvError(f"num_envs is {num_envs}, expected >= 1")
        if int(frame_skip) < 1:
            raise EnvError(f"frame_skip is {frame_skip}, expected >= 1")
        if not 0.0 <= float(repeat_action_probability) < 1.0:
            raise EnvError(f"repeat_action_probability is {repeat_action_probability}, expected a probability in [0, 1)")
        self.spec_atari = atari_spec(env_id)
        self.num_envs = int(num_envs)
        self.env_id = env_id
        self.seed = int(seed)
        self.clip_rewards = bool(clip_rewards)
        self.env_info = {**atari_env_info(self.spec_atari, frame_skip, noop_max, repeat_action_probability),
                         "max_episode_frames": int(max_episode_frames), "frame_cap_counts": FRAME_CAP_COUNTS}
        self.single_observation_space = gym.spaces.Box(0, 255, (FRAME_STACK, SCREEN_SIZE, SCREEN_SIZE), np.uint8)
        self.single_action_space = gym.spaces.Discrete(self.spec_atari.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.memento_buffer = load_buffer_for(memento_buffer, self.env_info)
        cfg = _Config(rom_path=self.spec_atari.rom_path, fire_reset=self.spec_atari.fire_reset,
                      frame_skip=int(frame_skip), noop_max=int(noop_max), episodic_life=bool(episodic_life),
                      max_episode_frames=int(max_episode_frames), seed=self.seed,
                      fire_after_life_loss=bool(fire_after_life_loss),
                      repeat_action_probability=float(repeat_action_probability))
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
                                          daemon=True, name=f"atari_env-{w}")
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
                "rows": buf.start_rows()}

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


# Restore fidelity
# ----------------------------------------------------------------------------------------------------------------


def check_restore_fidelity(env_id: str, states: list[dict], num_steps: int = 200, seed: int = 0,
                           max_states: int = 8, frame_skip: int = 4) -> None:
    """Restore a sample of `states` into two emulators with different histories, play the same random actions
    in both for `num_steps` agent steps and compare rewards, game-over flags and screens at every agent step.
    Raises RestoreFidelityError naming the game on the first divergence."""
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
            raise RestoreFidelityError(f"{env_id}: state {int(k)} cannot be restored ({one_line(e)})") from None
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

