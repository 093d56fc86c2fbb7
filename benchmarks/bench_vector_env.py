"""Agent steps/s of atari_env's vector env (with and without a Memento buffer) side by side with ale-py's C++
AtariVectorEnv (same 84x84 gray stack-4 deepmind settings, no restore) and gymnasium's AsyncVectorEnv over
gymnasium's AtariPreprocessing + FrameStackObservation. Random actions; every env is built and warmed before any
timing, then the timed runs are interleaved over `rounds` so background load hits all of them alike.

    python benchmarks/bench_vector_env.py --num-envs 50 --steps 300 --rounds 2
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from games import game_backends as gb  # noqa: E402
from games.atari_env import rom_name  # noqa: E402
import memento_env as me  # noqa: E402


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    num_envs: int = 50
    steps: int = 300  # timed vector steps per env per round (agent steps = steps * num_envs)
    rounds: int = 2
    warmup_steps: int = 20
    seed: int = 0
    buffer_states: int = 64  # states in the Memento buffer of run (b)
    skip_gymnasium: bool = False
    num_workers: int | None = None  # atari_env workers (default: min(num_envs, cpu count))


def make_buffer(env_id: str, num_states: int, seed: int) -> me.MementoBuffer:
    """States cloned mid-game from a few random-play games."""
    envs = gb.make_vector_env(env_id, 8, seed, clip_rewards=False, num_workers=0)
    envs.reset()
    rng = np.random.default_rng(seed)
    states = []
    while len(states) < num_states:
        for _ in range(10):
            envs.step(rng.integers(envs.single_action_space.n, size=8))
        states += envs.clone_states(list(range(8)))
    buf = me.MementoBuffer.from_states(states[:num_states], [s["game_score"] for s in states[:num_states]],
                                       envs.env_info, {"source": "bench_vector_env random play"})
    envs.close()
    return buf


def make_ale_vector(env_id: str, n: int, seed: int):
    from ale_py.vector_env import AtariVectorEnv as AleVectorEnv
    from gymnasium.vector import AutoresetMode

    env = AleVectorEnv(rom_name(env_id), n, img_height=84, img_width=84, grayscale=True, stack_num=4,
                       frameskip=4, maxpool=True, noop_max=30, episodic_life=True, reward_clipping=True,
                       use_fire_reset=True, repeat_action_probability=0.0, max_num_frames_per_episode=108_000,
                       autoreset_mode=AutoresetMode.SAME_STEP)
    env.reset(seed=seed)
    return env


def _gym_atari(env_id: str):
    import ale_py  # noqa: F401 - registers the ALE ids

    gym.register_envs(ale_py)
    env = gym.make(env_id)
    env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True,
                                          terminal_on_life_loss=True)
    return gym.wrappers.FrameStackObservation(env, 4)


def make_gym_async(env_id: str, n: int, seed: int):
    from functools import partial

    env = gym.vector.AsyncVectorEnv([partial(_gym_atari, env_id) for _ in range(n)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    env.reset(seed=seed)
    return env


def timed(env, n_actions: int, num_envs: int, steps: int, rng) -> float:
    actions = rng.integers(n_actions, size=(steps, num_envs))
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps * num_envs / (time.perf_counter() - t)


def main(args: Args) -> None:
    n = args.num_envs
    print(f"{args.env_id}, {n} envs, {args.steps} steps x {args.rounds} rounds, {os.cpu_count()} CPUs")
    buf = make_buffer(args.env_id, args.buffer_states, args.seed)
    builders = {
        "(a) memento_env, no buffer": lambda: gb.make_vector_env(args.env_id, n, args.seed,
                                                                 num_workers=args.num_workers),
        "(b) memento_env, Memento buffer": lambda: gb.make_vector_env(args.env_id, n, args.seed, memento_buffer=buf,
                                                                      num_workers=args.num_workers),
        "(c) ale_py AtariVectorEnv (C++)": lambda: make_ale_vector(args.env_id, n, args.seed),
    }
    if not args.skip_gymnasium:
        builders["(d) gymnasium AsyncVectorEnv"] = lambda: make_gym_async(args.env_id, n, args.seed)
    envs = {}
    try:
        rng = np.random.default_rng(args.seed)
        for name, build in builders.items():
            t = time.perf_counter()
            env = envs[name] = build()
            if name.startswith("(a)") or name.startswith("(b)"):
                env.reset()
            timed(env, env.single_action_space.n, n, args.warmup_steps, rng)
            print(f"  built {name} in {time.perf_counter() - t:.1f} s")
        results: dict[str, list[float]] = {name: [] for name in envs}
        for _ in range(args.rounds):
            for name, env in envs.items():
                results[name].append(timed(env, env.single_action_space.n, n, args.steps, rng))
    finally:
        for env in envs.values():
            env.close()
    sps = {name: statistics.median(v) for name, v in results.items()}
    print(f"{'vector env':36s} {'agent steps/s':>14s}   rounds")
    for name, v in sps.items():
        print(f"{name:36s} {v:14.0f}   {' '.join(f'{x:.0f}' for x in results[name])}")
    ale = sps["(c) ale_py AtariVectorEnv (C++)"]
    for key in ("(a) memento_env, no buffer", "(b) memento_env, Memento buffer"):
        line = f"{key[:3]} / (c) = {sps[key] / ale:.2f}x (target >= 0.8x)"
        if "(d) gymnasium AsyncVectorEnv" in sps:
            line += f"   {key[:3]} / (d) = {sps[key] / sps['(d) gymnasium AsyncVectorEnv']:.2f}x (target >= 2x)"
        print(line)


if __name__ == "__main__":
    main(tyro.cli(Args))
