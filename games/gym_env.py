"""games/gym_env.py — the fallback for gymnasium ids with 1-D observations (CartPole-v1): plain envs stepped in-process,
with the step/info contract of the game backends but no clone/restore (so no Memento buffer). For tests and quick
checks of the trainer; make_vector_env (game_backends.py) picks it for any id that is neither Atari nor MinAtar.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from memento_env import ATARI_SUFFIX, EnvError, one_line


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
                           f"'<Game>{ATARI_SUFFIX}' id ({one_line(e)})") from None
        space = self.envs[0].observation_space
        if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
            raise EnvError(f"env id {env_id!r}: expected a 1-D Box observation space or an Atari "
                           f"'<Game>{ATARI_SUFFIX}' id, got {space}")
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
