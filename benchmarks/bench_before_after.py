"""Two checkouts of this repository timed in one run, interleaved: did a refactor change the speed (issue 23)?

    python benchmarks/bench_before_after.py --trees /path/to/main /path/to/branch --rounds 2

Each measurement is a fresh process that imports the code of one tree and prints its CPU seconds (user + system
of that process: on a machine shared with other jobs a process waits for a core for a varying part of each
measurement, which the CPU time leaves out). Per round the trees run in the mirrored order A B B A, so a linear
drift of the machine cancels; the table gives each measure's median over rounds of B's seconds / A's.

Measures (the code a refactor of the envs and the trainer touches):
- atari_step / atari_memento_step: CPU seconds per agent step of the Atari vector env in-process (num_workers 0,
  so the emulators' time is this process's), 8 envs, random actions, without and with a Memento buffer (every
  episode a Memento reset; its states are cloned from the same env first, not timed);
- minatar_step / minatar_memento_step: the same for the MinAtar vector env, 16 envs;
- train_update: CPU seconds per update of ppo_pnn_memento.train on MinAtar Breakout with the README experiment's
  config (16 envs x 128 steps, 4 minibatches, 4 epochs), 2 updates, one torch thread, wandb off.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

MEASURES = ("atari_step", "atari_memento_step", "minatar_step", "minatar_memento_step", "train_update")


@dataclass
class Args:
    trees: list[str] = field(default_factory=list)
    """the two checkouts, A (before) and B (after)"""
    rounds: int = 2
    """rounds of A B B A"""
    steps: int = 300
    """agent steps per env measure"""
    child: str = ""
    """internal: run one measurement with the code of --trees[0] and print its CPU seconds per unit as JSON"""


def env_seconds(env_id: str, num_envs: int, steps: int, memento: bool) -> float:
    import memento_env as me

    try:  # make_vector_env: in games/game_backends.py since issue 42, game_backends.py since issue 31, else memento_env
        from games import game_backends as gb
    except ImportError:
        try:
            import game_backends as gb
        except ImportError:
            gb = me
    kwargs = {"num_workers": 0} if me.is_atari_id(env_id) else {}
    buffer = None
    if memento:  # a buffer of states this env reaches under random play (its building is not timed)
        env = gb.make_vector_env(env_id, num_envs, seed=7, max_episode_frames=2000, **kwargs)
        env.reset(seed=7)
        rng, states = np.random.default_rng(7), []
        for t in range(60):
            env.step(rng.integers(env.single_action_space.n, size=num_envs))
            if t % 20 == 19:
                states += env.clone_states(list(range(num_envs)))
        buffer = me.MementoBuffer.from_states(states, np.zeros(len(states)), env.env_info, {"bench": True})
        env.close()
    # a short frame budget so that resets (Memento resets with a buffer) happen within the measurement
    env = gb.make_vector_env(env_id, num_envs, seed=1, memento_buffer=buffer, max_episode_frames=400, **kwargs)
    env.reset(seed=1)
    actions = np.random.default_rng(1).integers(env.single_action_space.n, size=(steps, num_envs))
    start = time.process_time()
    for a in actions:
        env.step(a)
    seconds = time.process_time() - start
    env.close()
    return seconds / (steps * num_envs)


def train_seconds() -> float:
    from ppo_pnn_memento import Args as TrainArgs
    from ppo_pnn_memento import train

    updates = 2
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        args = TrainArgs(env_id="MinAtar/Breakout-v1", num_envs=16, num_steps=128, num_minibatches=4,
                         update_epochs=4, learning_rate=2.5e-4, total_timesteps=updates * 16 * 128,
                         wandb_mode="disabled", torch_threads=1, save_every_updates=100, run_name="bench")
        start = time.process_time()
        train(args)
        return (time.process_time() - start) / updates


def child(measure: str, steps: int) -> float:
    if measure.startswith("atari"):
        return env_seconds("BreakoutNoFrameskip-v4", 8, steps, "memento" in measure)
    if measure.startswith("minatar"):
        return env_seconds("MinAtar/Breakout-v1", 16, 10 * steps, "memento" in measure)
    return train_seconds()


def run_child(tree: str, measure: str, steps: int) -> float:
    out = subprocess.run([sys.executable, __file__, "--child", measure, "--trees", tree, "--steps", str(steps)],
                         cwd=tree, capture_output=True, text=True, check=True).stdout
    return float(json.loads(out.strip().splitlines()[-1]))


def measure_rounds(a: str, b: str, m: str, args: Args) -> tuple[dict, list[float], list[str]]:
    """One measure's rounds, each in the order A B B A; returns its mean seconds per round, B/A and lines."""
    seconds, ratios, lines = {"A": [], "B": []}, [], []
    for r in range(args.rounds):
        got = {"A": [], "B": []}
        for name, tree in (("A", a), ("B", b), ("B", b), ("A", a)):
            got[name].append(run_child(tree, m, args.steps))
        for name in "AB":
            seconds[name].append(float(np.mean(got[name])))
        ratios.append(float(np.mean(got["B"]) / np.mean(got["A"])))
        lines.append(f"round {r + 1} {m}: A {[f'{x:.3g}' for x in got['A']]} B {[f'{x:.3g}' for x in got['B']]} "
                     f"-> B/A {ratios[-1]:.3f}")
        print(lines[-1], flush=True)
    return seconds, ratios, lines


def main(args: Args) -> None:
    if args.child:
        sys.path.insert(0, os.path.abspath(args.trees[0]))  # the code of this tree, not of the script's checkout
        print(json.dumps(child(args.child, args.steps)), flush=True)
        return
    if len(args.trees) != 2:
        raise SystemExit(f"error: --trees takes two checkouts (before, after), got {len(args.trees)}")
    a, b = args.trees
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; A = {a}, B = {b}; "
          f"order A B B A per round and measure, the measures side by side", flush=True)
    # each measure's A B B A sequence runs beside the others': CPU seconds do not depend on how many processes
    # share the cores (a busy machine gives this script a few percent of a core, so one after another would take
    # hours), and within a measure the mirrored order still cancels a drift
    with ThreadPoolExecutor(len(MEASURES)) as pool:
        results = dict(zip(MEASURES, pool.map(lambda m: measure_rounds(a, b, m, args), MEASURES)))
    print(f"\n{'measure':22s} {'A s/unit':>10s} {'B s/unit':>10s} {'B/A (median)':>13s}  per round")
    for m, (seconds, ratios, _) in results.items():
        print(f"{m:22s} {np.median(seconds['A']):10.3g} {np.median(seconds['B']):10.3g} "
              f"{np.median(ratios):13.3f}  {[round(x, 3) for x in ratios]}")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
