"""games/game_backends.py — the one seam between the code and the games: which backend an env id names, and the
functions that ask it (make_vector_env, env_info_for, observation_shape, check_restore_fidelity).

    Atari `<Game>NoFrameskip-v4`  atari_env.py    ale-py, the deepmind stack, emulators in worker processes
    `MinAtar/<Game>-v1`           minatar_env.py  the five MinAtar games, in-process
    other gymnasium ids           gym_env.py      1-D observations (CartPole-v1), no clone/restore

What every backend shares (the Memento reset, the episode counters, the buffer file, the backend contract
ClonableVectorEnv) lives one layer below, in memento_env.py, which imports no backend. A new backend is one file
that meets that contract and one branch here. No torch here or below: Atari's worker processes start without it.
"""

from __future__ import annotations

from pathlib import Path

from memento_env import ATARI_SUFFIX, EnvError, is_atari_id, is_minatar_id


def backend_of(env_id: str):
    """The module of a clonable game's backend, imported on first use (an Atari id loads ale-py)."""
    if is_minatar_id(env_id):
        from games import minatar_env

        return minatar_env
    from games import atari_env  # any other id: atari_spec refuses it with the one-line error of a bad Atari id

    return atari_env


def env_info_for(env_id: str, preprocessing: dict | None = None) -> tuple[dict, dict]:
    """The env_info memento_env would build now for `env_id` with a checkpoint's `preprocessing` settings (the
    game-defining fields only), and the make_vector_env keyword arguments that reproduce them."""
    return backend_of(env_id).env_info_for(env_id, preprocessing)


def observation_shape(env_id: str) -> tuple[int, ...]:
    """One observation of a clonable game: Atari's frame stack or MinAtar's channel grid."""
    return backend_of(env_id).observation_shape(env_id)


def check_restore_fidelity(env_id: str, states: list[dict], num_steps: int = 200, seed: int = 0,
                           max_states: int = 8, frame_skip: int = 4) -> None:
    """Restore a sample of `states` into two emulators with different histories, play the same random actions
    in both for `num_steps` agent steps and compare what they show at every step (frame_skip: Atari's).
    Raises RestoreFidelityError naming the game on the first divergence."""
    if is_minatar_id(env_id):
        return backend_of(env_id).check_restore_fidelity(env_id, states, num_steps, seed, max_states)
    return backend_of(env_id).check_restore_fidelity(env_id, states, num_steps, seed, max_states, frame_skip)


def make_vector_env(env_id: str, num_envs: int, seed: int, *, memento_buffer: str | Path | None = None,
                    episodic_life: bool = True, clip_rewards: bool = True, max_episode_frames: int = 108_000,
                    noop_max: int = 30, frame_skip: int = 4, num_workers: int | None = None,
                    sticky_action_prob: float = 0.1, difficulty_ramping: bool = True,
                    fire_after_life_loss: bool = False, repeat_action_probability: float = 0.0):
    """Atari `*NoFrameskip-v4` -> deepmind-stack atari_env.MementoAtariVectorEnv; `MinAtar/<Game>-v1` ->
    minatar_env.MinAtarVectorEnv (sticky_action_prob, difficulty_ramping: MinAtar's settings; episodic_life,
    noop_max, frame_skip, num_workers: Atari's); 1-D-obs gymnasium ids -> gym_env.GymVectorEnv.

    SAME_STEP autoreset. infos["episode"] = {"r", "score", "l", "frames", "episode_frames"} and infos["_episode"]
    appear only on steps where some env's game ended (game over or frame cap), never on a mere life loss. In a
    Memento episode "r" is the return since the restored start state, "score" = the start state's game score +
    "r", "l" / "frames" continue the stored game's counters, and "episode_frames" counts the frames since the start
    state (the frame cap counts those). `memento_buffer` may also be an already loaded MementoBuffer.
    num_workers: None = min(num_envs, cpu count); 0 = run in-process. fire_after_life_loss (Atari, full games): the
    NOOP + FIRE that training's EpisodicLife soft reset injects after a lost life, also without episodic_life.
    repeat_action_probability (Atari): sticky actions per emulator frame (v4: 0; Machado et al. 2018: 0.25).
    """
    if is_minatar_id(env_id):
        from games.minatar_env import MinAtarVectorEnv

        return MinAtarVectorEnv(env_id, num_envs, seed, memento_buffer=memento_buffer, clip_rewards=clip_rewards,
                                max_episode_frames=max_episode_frames, sticky_action_prob=sticky_action_prob,
                                difficulty_ramping=difficulty_ramping)
    if is_atari_id(env_id):
        from games.atari_env import MementoAtariVectorEnv

        return MementoAtariVectorEnv(env_id, num_envs, seed, memento_buffer=memento_buffer,
                                     episodic_life=episodic_life, clip_rewards=clip_rewards,
                                     max_episode_frames=max_episode_frames, noop_max=noop_max,
                                     frame_skip=frame_skip, num_workers=num_workers,
                                     fire_after_life_loss=fire_after_life_loss,
                                     repeat_action_probability=repeat_action_probability)
    if memento_buffer is not None:
        raise EnvError(f"env id {env_id!r}: a Memento buffer needs an Atari '<Game>{ATARI_SUFFIX}' or a "
                       f"'MinAtar/<Game>-v1' id")
    from games.gym_env import GymVectorEnv

    # CartPole has no reward to clip (all +1); clip_rewards is honoured anyway for symmetry
    return GymVectorEnv(env_id, num_envs, seed, clip_rewards=clip_rewards)
