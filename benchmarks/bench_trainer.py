"""Trainer speed with the thesis config: SPS of columns 1, 2, 3 beside the bound made of rates measured here.

    python benchmarks/bench_trainer.py                      # thesis config: 50 envs x 100 steps, 10 x 500, 10 epochs

bound = 1 / (1/env_steps_per_s + update_epochs/fwd_bwd_samples_per_s + 1/inference_samples_per_s), where
env_steps_per_s is the vector env with random actions, fwd_bwd_samples_per_s one column-1 PPO minibatch step
(forward, backward, Adam) and inference_samples_per_s a column-1 rollout forward over all envs. Targets:
SPS(column 1) >= 0.95 x bound, SPS(column 2) >= 0.6 x SPS(column 1), SPS(column 3) >= 0.55 x SPS(column 1).
"""

from __future__ import annotations

import json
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
from memento_env import MementoBuffer, make_vector_env  # noqa: E402
from pnn import PNN  # noqa: E402
from ppo_pnn_memento import Args as TrainArgs  # noqa: E402
from ppo_pnn_memento import keep_freed_memory, train  # noqa: E402


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """game to benchmark"""
    num_envs: int = 50
    """parallel envs (thesis: 50)"""
    num_steps: int = 100
    """rollout fragment length (thesis: 100)"""
    num_minibatches: int = 10
    """minibatches per epoch (thesis: 10 of 500)"""
    update_epochs: int = 10
    """SGD epochs (thesis: 10)"""
    updates: int = 3
    """training updates per column; SPS is taken over updates 2.. (the first warms up)"""
    env_steps: int = 20_000
    """agent steps for the raw env rate"""


def measure_env_rate(args: Args) -> float:
    envs = make_vector_env(args.env_id, args.num_envs, seed=0)
    try:
        envs.reset(seed=0)
        rng = np.random.default_rng(0)
        n = envs.single_action_space.n
        for _ in range(20):
            envs.step(rng.integers(0, n, args.num_envs))
        iterations = max(1, args.env_steps // args.num_envs)
        start = time.perf_counter()
        for _ in range(iterations):
            envs.step(rng.integers(0, n, args.num_envs))
        return iterations * args.num_envs / (time.perf_counter() - start)
    finally:
        envs.close()


def measure_model_rates(args: Args, num_actions: int) -> tuple[float, float]:
    model = PNN((4, 84, 84), num_actions, 1)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=5e-5)
    minibatch = args.num_envs * args.num_steps // args.num_minibatches
    # frames stored channels-last, as the trainer keeps its batch
    obs = torch.randint(0, 256, (minibatch, 4, 84, 84), dtype=torch.uint8).contiguous(memory_format=torch.channels_last)
    actions = torch.randint(0, num_actions, (minibatch,))

    def fwd_bwd():
        logits, value = model(obs)
        loss = -torch.log_softmax(logits, -1).gather(1, actions[:, None]).mean() + value.pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    fwd_bwd()
    start, reps = time.perf_counter(), 8
    for _ in range(reps):
        fwd_bwd()
    fwd_bwd_rate = reps * minibatch / (time.perf_counter() - start)

    rollout_obs = obs[: args.num_envs]
    with torch.no_grad():
        model(rollout_obs)
        start, reps = time.perf_counter(), 40
        for _ in range(reps):
            logits, _ = model(rollout_obs)
            torch.distributions.Categorical(logits=logits).sample()
    inference_rate = reps * args.num_envs / (time.perf_counter() - start)
    return fwd_bwd_rate, inference_rate


def make_buffer(args: Args, path: Path) -> None:
    """A Memento buffer of states from random play (the model cost, not the states, matters here)."""
    envs = make_vector_env(args.env_id, 8, seed=1)
    try:
        envs.reset(seed=1)
        rng = np.random.default_rng(1)
        for _ in range(60):
            envs.step(rng.integers(0, envs.single_action_space.n, 8))
        states = envs.clone_states(list(range(8)))
        MementoBuffer.from_states(states, [s["episode_return"] for s in states], envs.env_info,
                                  {"source": "bench_trainer random play"}).save(path)
    finally:
        envs.close()


def steady_sps(run_dir: Path, batch_size: int) -> float:
    """Agent steps per second over updates 2.. (update 1 includes warm-up), from metrics.jsonl."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    durations = [r["perf/update_seconds"] for r in records if "perf/update_seconds" in r]
    return batch_size / float(np.mean(durations[1:] or durations))


def main(args: Args) -> None:
    keep_freed_memory()  # the trainer's allocator setting, so that the bound's rates are measured like it runs
    print(f"machine: {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads")
    env_rate = measure_env_rate(args)
    envs = make_vector_env(args.env_id, 1, seed=0)
    num_actions = envs.single_action_space.n
    envs.close()
    fwd_bwd_rate, inference_rate = measure_model_rates(args, num_actions)
    bound = 1 / (1 / env_rate + args.update_epochs / fwd_bwd_rate + 1 / inference_rate)
    print(f"env_steps_per_s        {env_rate:9.0f}   ({args.num_envs} envs, random actions)")
    print(f"fwd_bwd_samples_per_s  {fwd_bwd_rate:9.0f}   (column 1, minibatch "
          f"{args.num_envs * args.num_steps // args.num_minibatches})")
    print(f"inference_samples_per_s{inference_rate:9.0f}   (column 1, batch {args.num_envs})")
    print(f"bound                  {bound:9.1f}   agent steps/s for column 1")

    batch = args.num_envs * args.num_steps
    common = dict(env_id=args.env_id, num_envs=args.num_envs, num_steps=args.num_steps,
                  num_minibatches=args.num_minibatches, update_epochs=args.update_epochs,
                  total_timesteps=args.updates * batch, wandb_mode="disabled", save_every_updates=10**9)
    sps = {}
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            make_buffer(args, Path(tmp) / "buffer.npz")
            s1 = train(TrainArgs(**common, exp_name="bench_c1"))
            sps[1] = steady_sps(Path(s1["run_dir"]), batch)
            s2 = train(TrainArgs(**common, exp_name="bench_c2", init_checkpoint=f"{s1['run_dir']}/latest.pt",
                                 memento_buffer="buffer.npz"))
            sps[2] = steady_sps(Path(s2["run_dir"]), batch)
            s3 = train(TrainArgs(**common, exp_name="bench_c3", init_checkpoint=f"{s2['run_dir']}/latest.pt",
                                 memento_buffer="buffer.npz"))
            sps[3] = steady_sps(Path(s3["run_dir"]), batch)
        finally:
            os.chdir(cwd)
    print()
    print(f"SPS column 1  {sps[1]:7.1f}   = {sps[1] / bound:.2f} x bound          (target >= 0.95)")
    print(f"SPS column 2  {sps[2]:7.1f}   = {sps[2] / sps[1]:.2f} x SPS column 1   (target >= 0.60)")
    print(f"SPS column 3  {sps[3]:7.1f}   = {sps[3] / sps[1]:.2f} x SPS column 1   (target >= 0.55)")


if __name__ == "__main__":
    main(tyro.cli(Args))
