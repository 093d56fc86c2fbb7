"""memento_env.py — what every game backend shares: the Memento reset, the episode counters and frame budget, the
Memento buffer file and its checks, and the backend contract (ClonableVectorEnv). It imports no backend.

The backends (games/atari_env.py, minatar_env.py, gym_env.py) build on this module; games/game_backends.py picks one
by env id (make_vector_env, env_info_for, observation_shape, check_restore_fidelity). A column trained in stage 1 sees exactly
the observations it sees in stages 2 and 3 (thesis Sec. 3.2.2, 4.1.2) because all of them build their envs there.
A clonable backend's vector env satisfies `ClonableVectorEnv` and starts its Memento episodes with `memento_reset`,
so a third backend (Procgen, a robot simulator: Sec. 5.2) is one more file in games/ and one more branch in
games/game_backends.py.
This module and the backends must not import torch: Atari's worker processes stay small.

The frame cap (`max_episode_frames`) counts the frames since the episode's start state, a fresh game or a
Memento state alike (gym's TimeLimit restarted at every reset() in the thesis's pipeline); the "frames" reported
per episode stay the game's absolute frame number (what the next buffer stores).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np

FORMAT_VERSION = 1  # Memento buffer file format
ATARI_SUFFIX = "NoFrameskip-v4"
FRAME_CAP_COUNTS = "frames since the episode's start state"  # recorded in env_info, buffers and checkpoints
_EMPTY_OBSERVATIONS_SHAPE = (0, 4, 84, 84)  # a buffer of no states (never saved: _check_arrays refuses it)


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
# The backends: which one an env id names, and what each must provide
# ----------------------------------------------------------------------------------------------------------------


def is_atari_id(env_id: str) -> bool:
    return isinstance(env_id, str) and env_id.endswith(ATARI_SUFFIX) and len(env_id) > len(ATARI_SUFFIX)


def is_minatar_id(env_id: str) -> bool:
    return isinstance(env_id, str) and env_id.startswith("MinAtar/")


@runtime_checkable
class ClonableVectorEnv(Protocol):
    """The backend contract: what a clonable game backend's vector env provides (atari_env.MementoAtariVectorEnv,
    minatar_env.MinAtarVectorEnv). A gymnasium VectorEnv with SAME_STEP autoreset whose `step` reports the episode
    stats of make_vector_env's docstring; `env_info` names the game and its observation-defining `preprocessing`
    (plus max_episode_frames and frame_cap_counts); with a `memento_buffer` every real reset is `memento_reset`; each
    env counts its episode in an `Episode` (the frame budget: `Episode.frame_budget_spent`); `clone_states` returns
    state dicts with the fields of `check_states` (what a MementoBuffer row holds, `ale_state` being the backend's
    own bytes) and `restore_states` continues from them exactly. The backend's module also provides
    `env_info_for(env_id, preprocessing) -> (env_info, make_vector_env kwargs)`, `observation_shape(env_id)` and
    `check_restore_fidelity(env_id, states, num_steps, seed, max_states)` (Atari's also takes frame_skip)."""

    num_envs: int
    env_info: dict
    memento_buffer: MementoBuffer | None

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]: ...

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]: ...

    def clone_states(self, indices: list[int]) -> list[dict]: ...

    def restore_states(self, indices: list[int], states: list[dict]) -> np.ndarray: ...

    def close(self, **kwargs) -> None: ...


# ----------------------------------------------------------------------------------------------------------------
# The Memento reset and the episode counters (every clonable backend)
# ----------------------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class Episode:
    """The counters of one env's current episode (an episode = a whole game, all lives). A Memento episode
    continues its start state's agent-step and frame counters; its return starts at 0 and its start state's score
    is an offset kept out of the rewards; its frame budget counts from `start_frame`."""

    episode_return: float = 0.0  # raw return since the start state (eq. 3.2's R)
    start_game_score: float = 0.0  # game score of the start state
    agent_step: int = 0  # the game's agent steps
    frame: int = 0  # the game's absolute frame number (what the next buffer stores)
    start_frame: int = 0  # frame of the start state: the frame cap counts from here

    def new_game(self) -> None:
        self.episode_return, self.start_game_score, self.agent_step, self.frame, self.start_frame = 0.0, 0.0, 0, 0, 0

    def frame_budget_spent(self, max_episode_frames: int) -> bool:
        """The frame cap counts from the episode's start state (a Memento episode gets the full budget)."""
        return self.frame - self.start_frame >= max_episode_frames

    def write_stats(self, stats: dict, i: int) -> None:
        """Row i of infos["episode"] for an episode that just ended (make_vector_env's docstring)."""
        stats["r"][i] = self.episode_return
        stats["score"][i] = self.start_game_score + self.episode_return
        stats["l"][i] = self.agent_step
        stats["frames"][i] = self.frame
        stats["episode_frames"][i] = self.frame - self.start_frame

    def state_fields(self) -> dict:
        """The counters' part of a clone_states dict (after "ale_state", "observation" and "lives")."""
        return {"game_score": float(self.start_game_score + self.episode_return),
                "episode_return": float(self.episode_return), "start_game_score": float(self.start_game_score),
                "agent_step": int(self.agent_step), "frame": int(self.frame), "start_frame": int(self.start_frame)}

    def restore(self, state: dict) -> None:
        self.episode_return = float(state["episode_return"])
        self.start_game_score = float(state["start_game_score"])
        self.agent_step = int(state["agent_step"])
        self.frame = int(state["frame"])
        self.start_frame = int(state.get("start_frame", 0))  # states cloned before the per-episode cap: 0


@dataclass(frozen=True)
class StartRows:
    """A buffer's per-row counters: what a Memento reset needs besides the emulator state and the observation,
    which each backend keeps its own way (Atari's workers read them from shared memory)."""

    lives: np.ndarray  # int64 (M,)
    game_scores: np.ndarray  # float64 (M,)
    agent_steps: np.ndarray  # int64 (M,)
    frames: np.ndarray  # int64 (M,)

    def __len__(self) -> int:
        return len(self.frames)


def memento_reset(episode: Episode, rows: StartRows, rng: np.random.Generator, restore: Callable[[int], None],
                  fresh_future: Callable[[], None] | None = None) -> int:
    """The Memento reset (thesis Sec. 3.2.2), for every backend and so for the evaluator's start states: a buffer
    row drawn uniformly from the env's own start-state stream (one draw), restored by the backend's `restore(row)`
    (the emulator state and the stored observation; no no-ops, no FIRE), then `fresh_future()` where the restored
    state would otherwise replay its one stored future (MinAtar). The episode starts at the row's counters: the score
    offset is kept out of the rewards and the frame budget starts there. Returns the row."""
    row = int(rng.integers(len(rows)))
    restore(row)
    if fresh_future is not None:
        fresh_future()
    episode.episode_return = 0.0
    episode.start_game_score = float(rows.game_scores[row])
    episode.agent_step = int(rows.agent_steps[row])
    episode.frame = episode.start_frame = int(rows.frames[row])
    return row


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


def load_buffer_for(memento_buffer, env_info: dict):
    """None, or the Memento buffer (a path or a loaded MementoBuffer) checked against the env's game."""
    if memento_buffer is None:
        return None
    if isinstance(memento_buffer, MementoBuffer):
        check_same_game(env_info, memento_buffer.metadata, "memento buffer")
        return memento_buffer
    return MementoBuffer.load(memento_buffer, expect_env_info=env_info)


# ----------------------------------------------------------------------------------------------------------------
# Files that travel between stages, and their checks
# ----------------------------------------------------------------------------------------------------------------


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


def one_line(e: BaseException) -> str:
    """An exception as the one line this project's errors quote."""
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}"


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

    def start_rows(self) -> StartRows:
        """Copies of the counters a Memento reset starts an episode at (memento_reset)."""
        return StartRows(lives=self.lives.copy(), game_scores=self.game_scores.copy(),
                         agent_steps=self.agent_steps.copy(), frames=self.frames.copy())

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
        obs_shape = _EMPTY_OBSERVATIONS_SHAPE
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
            raise BufferError(f"{path}: field 'metadata' is not JSON-serialisable ({one_line(e)})") from None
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
            raise BufferError(f"{p}: not a readable .npz file ({one_line(e)}); expected a Memento buffer") from None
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
                    raise BufferError(f"{p}: field '{name}' is unreadable ({one_line(e)})") from None
                except Exception as e:  # noqa: BLE001 - zip member truncated / crc error
                    raise BufferError(f"{p}: field '{name}' is unreadable ({one_line(e)})") from None
        _check_arrays(arrays, p)
        meta = _parse_metadata(arrays["metadata"], p)
        _check_observations(arrays["observations"], meta, p)
        if meta["format_version"] != FORMAT_VERSION:
            raise BufferError(f"{p}: field 'metadata.format_version' is {meta['format_version']!r}, "
                              f"expected {FORMAT_VERSION}")
        if meta["ale_py_version"] is not None:  # an Atari buffer
            import ale_py

            if meta["ale_py_version"] != ale_py.__version__:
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


def metadata_observation_shape(meta: dict) -> tuple[int, ...] | None:
    """The observation shape a buffer's metadata defines: MinAtar's preprocessing.obs_shape, Atari's frame stack
    of screen_size x screen_size frames (None: neither, e.g. an old or foreign file; the game check at use decides)."""
    p = meta.get("preprocessing") or {}
    if "obs_shape" in p:
        return tuple(int(x) for x in p["obs_shape"])
    if "frame_stack" in p and "screen_size" in p:
        return (int(p["frame_stack"]), int(p["screen_size"]), int(p["screen_size"]))
    return None


def _check_observations(observations: np.ndarray, meta: dict, where: str) -> None:
    env_id = meta.get("env_id")
    expected = metadata_observation_shape(meta) if is_atari_id(env_id) or is_minatar_id(env_id) else None
    if expected is None:
        return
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


__all__ = [
    "ATARI_SUFFIX", "BufferError", "BufferIncompatibleError", "ClonableVectorEnv", "EnvError", "Episode",
    "FORMAT_VERSION", "FRAME_CAP_COUNTS", "IncompatibleError", "MementoBuffer", "RestoreFidelityError", "StartRows",
    "WorkerError", "atomic_write", "check_same_game", "check_states", "is_atari_id", "is_minatar_id",
    "load_buffer_for", "memento_reset", "metadata_observation_shape", "one_line", "sha256_file",
]
