"""games/minatar_env.py — the MinAtar backend (Young & Tian 2019): `MinAtar/<Game>-v1` ids (minimal action set; `-v0`
all 6 actions), stepped in-process.

A 10x10 game steps ~10^5 times a second, so worker processes and pipes would cost more than the game. A game's state
is cloned as JSON (no pickle), its RandomState included, so a restored state replays exactly (the fidelity check);
every episode still gets a fresh future from its env's own stream (`_fresh_future`). One frame = one agent step (no
frame skip); an episode is a whole game (no lives). What the vector env shares with the Atari backend (the Memento
reset, the episode counters and frame budget, the buffer, the state check) lives in memento_env.
"""

from __future__ import annotations

import base64
import json
import re
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from memento_env import (FRAME_CAP_COUNTS, EnvError, Episode, RestoreFidelityError, check_states, is_minatar_id,
                         load_buffer_for, memento_reset, one_line)

# MinAtar games: gymnasium id name -> module name, observation channels (FACTS.md; minatar 1.0.15)
MINATAR_GAMES = {"Asterix": ("asterix", 4), "Breakout": ("breakout", 4), "Freeway": ("freeway", 7),
                 "Seaquest": ("seaquest", 10), "SpaceInvaders": ("space_invaders", 6)}
MINATAR_GRID = 10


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


def _minatar_environment():
    """minatar's Environment without its rendering imports: matplotlib and seaborn (with pandas and scipy) cost 2.3 of
    the 2.5 CPU-s of importing it, and only its display methods use them (FACTS.md), which nothing here calls."""
    import logging
    import sys

    blocked = [name for name in ("matplotlib", "seaborn") if name not in sys.modules]
    root, level = logging.getLogger(), logging.getLogger().level
    try:
        for name in blocked:
            sys.modules[name] = None  # an import of it fails at once; minatar catches that and skips rendering
        root.setLevel(max(level, logging.ERROR))  # its "Cannot import matplotlib and/or seaborn" warning
        from minatar.environment import Environment
    finally:
        for name in blocked:
            if sys.modules.get(name, 0) is None:
                del sys.modules[name]
        root.setLevel(level)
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
        raise EnvError(f"MinAtar state: not a state of this backend ({one_line(e)})") from None
    expected = set(vars(env.env)) - ({"random"} if state.get("shared_random") else set())
    if set(fields) != expected:
        missing = sorted(expected ^ set(fields))
        raise EnvError(f"MinAtar state: field '{missing[0]}' does not belong to game {env.env_name!r}")
    for k, v in fields.items():
        setattr(env.env, k, v)
    env.random, env.last_action = rng, last_action
    if state.get("shared_random"):
        env.env.random = rng



def env_info_for(env_id: str, preprocessing: dict | None = None) -> tuple[dict, dict]:
    """The env_info this backend builds now for `env_id` with a checkpoint's `preprocessing` settings, and the
    make_vector_env keyword arguments that reproduce them (game_backends.env_info_for)."""
    p = preprocessing or {}
    kwargs = {"sticky_action_prob": float(p.get("sticky_action_prob", 0.1)),
              "difficulty_ramping": bool(p.get("difficulty_ramping", True))}
    return minatar_env_info(minatar_spec(env_id), **kwargs), kwargs


def observation_shape(env_id: str) -> tuple[int, int, int]:
    return minatar_spec(env_id).obs_shape


class MinAtarVectorEnv(VectorEnv):
    """N MinAtar games stepped in this process, with the same contract as atari_env.MementoAtariVectorEnv
    (memento_env.ClonableVectorEnv): SAME_STEP autoreset, episode stats {"r", "score", "l", "frames",
    "episode_frames"}, clone/restore, Memento resets."""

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
        self._start_rows = self.memento_buffer.start_rows() if self.memento_buffer is not None else None
        self._actions = np.asarray(self.spec_minatar.actions, np.int64)
        self._obs = np.zeros((self.num_envs, *shape), np.uint8)
        self.episodes = [Episode() for _ in range(self.num_envs)]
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
        if self.memento_buffer is None:
            self._fresh_future(i)
            self.games[i].reset()
            self.episodes[i].new_game()
            self._write_obs(i)
            return
        buf = self.memento_buffer

        def restore(k: int) -> None:  # the stored observation: the game's state() is the same grid
            minatar_restore(self.games[i], buf.ale_states[k])
            self._obs[i] = buf.observations[k]

        memento_reset(self.episodes[i], self._start_rows, self._memento_rngs[i], restore,
                      fresh_future=lambda: self._fresh_future(i))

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
        stats = {"r": np.zeros(n), "score": np.zeros(n), "l": np.zeros(n, np.int64),
                 "frames": np.zeros(n, np.int64), "episode_frames": np.zeros(n, np.int64)}
        for i, (game, ep) in enumerate(zip(self.games, self.episodes)):
            reward, terminal = game.act(int(self._actions[int(actions[i])]))
            self._write_obs(i)
            raw[i] = reward
            ep.episode_return += reward
            ep.agent_step += 1
            ep.frame += 1
            terminated[i] = terminal
            truncated[i] = (not terminal) and ep.frame_budget_spent(self.max_episode_frames)
            if terminal or truncated[i]:
                ended[i] = True
                ep.write_stats(stats, i)
                self._real_reset(i)
        self._stepped = True
        infos: dict = {}
        if ended.any():
            infos["episode"], infos["_episode"] = stats, ended
        return self._obs.copy(), (np.sign(raw) if self.clip_rewards else raw), terminated, truncated, infos

    def clone_states(self, indices: list[int]) -> list[dict]:
        """Full state of envs `indices` now, in the Atari backend's format ("ale_state" holds MinAtar's JSON)."""
        out = []
        for i in (int(i) for i in indices):
            out.append({
                "ale_state": minatar_clone(self.games[i]), "observation": self._obs[i].copy(), "lives": 0,
                **self.episodes[i].state_fields(),
                "rng_state": {"memento": self._memento_rngs[i].bit_generator.state,
                              "game": self._game_rngs[i].bit_generator.state}})
        return out

    def restore_states(self, indices: list[int], states: list[dict]) -> np.ndarray:
        indices = check_states(indices, states, self.single_observation_space.shape)
        for i, s in zip(indices, states):
            minatar_restore(self.games[i], s["ale_state"])
            self._obs[i] = s["observation"]
            self.episodes[i].restore(s)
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


def check_restore_fidelity(env_id: str, states: list[dict], num_steps: int = 200, seed: int = 0,
                           max_states: int = 8) -> None:
    """MinAtar's restore-fidelity check (game_backends.check_restore_fidelity): two games with different histories
    (and RNG streams) restore each state, show its stored observation, and replay the same random actions
    identically (sticky-action draws included)."""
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
