"""MinAtar speed: the vector env against the raw game, and the trainer's SPS against its bound (issue 13.5).

    python benchmarks/bench_minatar.py                                   # SpaceInvaders, the experiment's config
    python benchmarks/bench_minatar.py --env-id MinAtar/Breakout-v1 --rounds 3

1. Env: agent steps/s of minatar_env's MinAtarVectorEnv (random actions, in-process) with and without Memento
   resets, against raw `minatar.Environment.act` + `state()` stepped in one process per core (the most this CPU
   can step the game).
2. Trainer: one-update runs of column 1 and column 2 (from column 1's checkpoint and a buffer of random-play
   states), in the order 1, 2, 2, 1 per round, against bound = 1 / (1/env + epochs/fwd_bwd + 1/inference) made of
   rates measured in the same round (as bench_trainer.py does for Atari), and the share of an update that the env
   steps take (batch / env rate over the update's seconds).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from games.game_backends import make_vector_env
from games.minatar_env import minatar_spec  # noqa: E402
from memento_env import MementoBuffer  # noqa: E402
from pnn import PNN  # noqa: E402
from ppo_pnn_memento import Args as TrainArgs  # noqa: E402
from ppo_pnn_memento import train  # noqa: E402


@dataclass
class Args:
    env_id: str = "MinAtar/SpaceInvaders-v1"
    """MinAtar game to benchmark"""
    # the README experiment's MinAtar config
    num_envs: int = 16
    """parallel envs"""
    num_steps: int = 128
    """rollout fragment length"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 4
    """SGD epochs"""
    torch_threads: int = 1
    """torch threads of the trainer runs and the model rates"""
    rounds: int = 2
    """measured rounds (each: rates, updates of columns 1, 2, 2, 1, rates again)"""
    seconds: float = 3.0
    """seconds per env-rate measurement"""


def raw_rate_worker(game: str, seconds: float, seed: int, out) -> None:
    from minatar.environment import Environment

    env = Environment(game)
    env.seed(seed)
    actions = env.minimal_action_set()
    rng = np.random.default_rng(seed)
    draws = rng.integers(len(actions), size=1 << 16)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(1000):
            _, terminal = env.act(actions[draws[steps & 0xFFFF]])
            env.state()  # the observation, as any agent needs it
            steps += 1
            if terminal:
                env.reset()
    out.put(steps / (time.perf_counter() - start))


def raw_rate(game: str, seconds: float) -> tuple[float, float]:
    """(one process, all cores) raw agent steps/s of minatar.Environment, one process per core."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=raw_rate_worker, args=(game, seconds, s, out)) for s in range(os.cpu_count() or 1)]
    for p in procs:
        p.start()
    rates = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return float(np.mean(rates)), float(np.sum(rates))


def vector_rate(env_id: str, num_envs: int, seconds: float, buffer: Path | None = None) -> float:
    envs = make_vector_env(env_id, num_envs, 0, memento_buffer=buffer)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    n = envs.single_action_space.n
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            envs.step(rng.integers(0, n, num_envs))
        steps += 100 * num_envs
    rate = steps / (time.perf_counter() - start)
    envs.close()
    return rate


def model_rates(args: Args, obs_shape, num_actions: int, columns: int) -> tuple[float, float]:
    """(fwd_bwd, inference) samples/s of the last column: a PPO minibatch step on cached laterals, a rollout pass."""
    model = PNN(obs_shape, num_actions, columns)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=2.5e-4, eps=1e-5, fused=True)
    minibatch = args.num_envs * args.num_steps // args.num_minibatches
    obs = torch.randint(0, 2, (minibatch, *obs_shape), dtype=torch.uint8).contiguous(memory_format=torch.channels_last)
    actions = torch.randint(0, num_actions, (minibatch,))
    with torch.no_grad():
        laterals = model.lateral_inputs(obs)

    def step():
        logits, value = model(obs, laterals=laterals)
        loss = -torch.log_softmax(logits, -1).gather(1, actions[:, None]).mean() + value.pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step()
    start, reps = time.perf_counter(), 100
    for _ in range(reps):
        step()
    fwd_bwd = reps * minibatch / (time.perf_counter() - start)
    rollout = obs[: args.num_envs]
    with torch.no_grad():
        start, reps = time.perf_counter(), 300
        for _ in range(reps):
            logits, _, _ = model.forward_with_laterals(rollout)
            torch.multinomial(torch.softmax(logits, -1), 1)
    return fwd_bwd, reps * args.num_envs / (time.perf_counter() - start)


def last_update(run_dir: Path) -> dict:
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "perf/update_seconds" in r][-1]
    return {part: float(last[f"perf/{part}_seconds"]) for part in ("update", "rollout", "sgd")}


def main(args: Args) -> None:
    torch.set_num_threads(args.torch_threads)
    spec = minatar_spec(args.env_id)
    print(f"machine: {os.cpu_count()} cores, torch {torch.__version__}, {args.torch_threads} torch thread(s); "
          f"{args.env_id}, {args.num_envs} envs x {args.num_steps} steps, {args.num_minibatches} minibatches, "
          f"{args.update_epochs} epochs")
    batch = args.num_envs * args.num_steps
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            envs = make_vector_env(args.env_id, 8, 1)
            envs.reset(seed=1)
            for _ in range(40):
                envs.step(np.random.default_rng(1).integers(0, envs.single_action_space.n, 8))
            states = envs.clone_states(list(range(8)))
            MementoBuffer.from_states(states, [0.0] * 8, envs.env_info, {"source": "bench_minatar"}).save("buf.npz")
            envs.close()

            one_core, all_cores = raw_rate(spec.game, args.seconds)
            plain = vector_rate(args.env_id, args.num_envs, args.seconds)
            memento = vector_rate(args.env_id, args.num_envs, args.seconds, Path("buf.npz"))
            print(f"\nenv, agent steps/s: raw minatar.Environment {one_core:,.0f} per process ({all_cores:,.0f} on "
                  f"{os.cpu_count()} processes); MinAtarVectorEnv {plain:,.0f} ({plain / one_core:.2f}x one raw "
                  f"process), with Memento resets {memento:,.0f} ({memento / one_core:.2f}x)")

            common = dict(env_id=args.env_id, num_envs=args.num_envs, num_steps=args.num_steps,
                          num_minibatches=args.num_minibatches, update_epochs=args.update_epochs,
                          total_timesteps=batch, wandb_mode="disabled", torch_threads=args.torch_threads,
                          learning_rate=2.5e-4)
            parent = Path(train(TrainArgs(**common, run_name="warmup_c1"))["run_dir"]) / "latest.pt"
            train(TrainArgs(**common, run_name="warmup_c2", init_checkpoint=str(parent), memento_buffer="buf.npz",
                            allow_foreign_buffer=True))
            rows = []
            for r in range(1, args.rounds + 1):
                rates = [model_rates(args, spec.obs_shape, spec.num_actions, c) for c in (1, 2)]
                env_rate = vector_rate(args.env_id, args.num_envs, args.seconds / 2)
                seconds = {1: [], 2: []}
                for k, column in enumerate((1, 2, 2, 1)):
                    extra = {} if column == 1 else {"init_checkpoint": str(parent), "memento_buffer": "buf.npz",
                                                    "allow_foreign_buffer": True}
                    run = train(TrainArgs(**common, run_name=f"r{r}_{k}_c{column}", **extra))
                    seconds[column].append(last_update(Path(run["run_dir"])))
                rates_after = [model_rates(args, spec.obs_shape, spec.num_actions, c) for c in (1, 2)]
                env_rate = 2 / (1 / env_rate + 1 / vector_rate(args.env_id, args.num_envs, args.seconds / 2))
                for column in (1, 2):
                    fb = 2 / (1 / rates[column - 1][0] + 1 / rates_after[column - 1][0])
                    inf = 2 / (1 / rates[column - 1][1] + 1 / rates_after[column - 1][1])
                    bound = 1 / (1 / env_rate + args.update_epochs / fb + 1 / inf)
                    update = {p: float(np.mean([s[p] for s in seconds[column]])) for p in seconds[column][0]}
                    rows.append({"round": r, "column": column, "env": env_rate, "fwd_bwd": fb, "inference": inf,
                                 "bound": bound, "sps": batch / update["update"], **update,
                                 "env_share": batch / env_rate / update["update"]})
        finally:
            os.chdir(cwd)
    print("\nround column  env/s   fwd_bwd/s  inference/s   bound    SPS  SPS/bound | update s = rollout + SGD | "
          "env share of update")
    for row in rows:
        print(f"{row['round']:5d} {row['column']:6d} {row['env']:7,.0f} {row['fwd_bwd']:10,.0f} {row['inference']:11,.0f}"
              f" {row['bound']:7,.0f} {row['sps']:6,.0f} {row['sps'] / row['bound']:9.2f} | {row['update']:8.3f} = "
              f"{row['rollout']:.3f} + {row['sgd']:.3f} | {row['env_share']:.2f}")
    for column in (1, 2):
        mine = [r for r in rows if r["column"] == column]
        print(f"column {column}: median SPS {np.median([r['sps'] for r in mine]):,.0f}, SPS/bound "
              f"{np.median([r['sps'] / r['bound'] for r in mine]):.2f}, env share of an update "
              f"{np.median([r['env_share'] for r in mine]):.2f} (target < 0.20)")


if __name__ == "__main__":
    main(tyro.cli(Args))
