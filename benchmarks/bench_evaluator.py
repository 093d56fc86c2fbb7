"""Evaluator throughput beside the raw vector-env stepping rate, in one run on the same envs (issue 4).

    python benchmarks/bench_evaluator.py                       # Breakout, 64 envs, a random column-1 PNN
    python benchmarks/bench_evaluator.py --num-envs 32 --seconds 30 --checkpoint runs/base/best.pt

Prints agent steps/s of (a) the raw vector env with uniform random actions, (b) the evaluator's loop
(`run_episodes`: batched inference, epsilon-greedy, clone on rising return, restores at episode starts) on the
same vector env, and (c) batched inference alone, then the ratio (b)/(a) (target >= 0.8). The raw rate is
measured before and after the evaluator and averaged, since other jobs on a shared machine move it. Last, the
ceiling: the rate of a loop that spends only the raw emulation's CPU and the forward pass's CPU on each agent step
with every core busy, which no evaluator running its network on these cores can exceed.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import evaluate_memento_buffer as ev  # noqa: E402
from games.game_backends import make_vector_env  # noqa: E402
from pnn import PNN, save_checkpoint  # noqa: E402


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """Atari game (ignored with --checkpoint, which names its own)"""
    checkpoint: str | None = None
    """checkpoint to evaluate (default: a freshly initialised 1-column PNN)"""
    num_envs: int = 64
    """parallel games (the evaluator's default)"""
    seconds: float = 15.0
    """measuring time per phase"""
    device: str = "auto"
    """inference device: auto, cpu, cuda"""
    torch_threads: int = 1
    """torch intra-op threads (as the evaluator's --torch-threads)"""
    env_groups: int = 2
    """as the evaluator's --env-groups (1: serial step-then-infer)"""
    seed: int = 1


def cpu_seconds(groups: list) -> float:
    """CPU time of this process (all threads) plus the env worker processes: contention-independent cost."""
    total = time.process_time()
    for envs in groups:
        for proc in getattr(envs, "_procs", []):  # atari_env's worker processes (Linux /proc)
            try:
                fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            except (OSError, IndexError, ValueError):
                pass
    return total


def raw_rate(groups: list, seconds: float, seed: int) -> tuple[float, float]:
    """Agent steps/s of the env groups with uniform random actions, each group stepping in its own thread
    (as the evaluator steps them), i.e. the emulation throughput of exactly these worker processes."""
    def run(envs, k: int) -> int:
        rng = np.random.default_rng([seed, k])
        actions = rng.integers(envs.single_action_space.n, size=(4096, envs.num_envs))
        steps = 0
        while time.perf_counter() < t_end:
            envs.step(actions[steps % 4096])
            steps += 1
        return steps * envs.num_envs
    for envs in groups:
        envs.step(np.zeros(envs.num_envs, np.int64))
    cpu0, t0 = cpu_seconds(groups), time.perf_counter()
    t_end = t0 + seconds
    with ThreadPoolExecutor(len(groups)) as pool:
        total = sum(pool.map(run, groups, range(len(groups))))
    return total / (time.perf_counter() - t0), 1000 * (cpu_seconds(groups) - cpu0) / total


def main() -> None:
    args = tyro.cli(Args)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = args.checkpoint
        if ckpt is None:
            probe = make_vector_env(args.env_id, 1, 0, num_workers=0)
            ckpt = str(Path(tmp) / "bench.pt")
            save_checkpoint(ckpt, PNN((4, 84, 84), probe.single_action_space.n, seed=0), env=probe.env_info,
                            column=1)
            probe.close()
        setup = ev.prepare(ev.Args(checkpoint=ckpt, output=str(Path(tmp) / "bench.npz"), num_envs=args.num_envs,
                                   num_episodes=10**6, seed=args.seed, device=args.device,
                                   torch_threads=args.torch_threads, env_groups=args.env_groups))
        torch.set_num_threads(args.torch_threads) if args.torch_threads > 0 else None
        model = setup.model.to(setup.device).eval()
        groups, starts = ev.make_envs(setup)
        try:
            for envs in groups:
                envs.reset()
            raw_before, raw_cpu_before = raw_rate(groups, args.seconds, args.seed)
            cpu0 = cpu_seconds(groups)
            deadline = [0.0]
            results, stats = ev.run_episodes(
                groups, model, setup.column - 1, setup.episodes, starts, seed=args.seed, epsilon=setup.args.epsilon,
                sample=False, device=setup.device,
                should_stop=lambda: deadline.__setitem__(0, deadline[0] or time.perf_counter() + args.seconds)
                or time.perf_counter() > deadline[0])
            evaluator = stats.agent_steps / stats.wall_s
            eval_cpu = 1000 * (cpu_seconds(groups) - cpu0) / stats.agent_steps
            raw_after, raw_cpu_after = raw_rate(groups, args.seconds, args.seed + 1)
            obs = torch.from_numpy(groups[0].step(np.zeros(groups[0].num_envs, np.int64))[0]).to(setup.device)
        finally:
            starts.close()
            for envs in groups:
                envs.close()
        # the plain configuration (one vector env of all games, memento_env's default workers), for reference
        single = make_vector_env(setup.env_id, args.num_envs, args.seed, **setup.env_kwargs)
        try:
            single.reset()
            raw_single, raw_single_cpu = raw_rate([single], min(args.seconds, 10.0), args.seed)
        finally:
            single.close()
        with torch.inference_mode():
            model(obs, setup.column - 1)
            calls, t0, cpu0 = 0, time.perf_counter(), time.process_time()
            while time.perf_counter() - t0 < min(args.seconds, 5.0):
                model(obs, setup.column - 1)[0].argmax(1).cpu()
                calls += 1
            inference = calls * obs.shape[0] / (time.perf_counter() - t0)
            inference_cpu = 1000 * (time.process_time() - cpu0) / (calls * obs.shape[0])  # envs closed: all inference
    raw, raw_cpu = (raw_before + raw_after) / 2, (raw_cpu_before + raw_cpu_after) / 2
    print(f"{setup.env_id}, {args.num_envs} envs in {len(ev.group_sizes(args.num_envs, args.env_groups))} group(s), "
          f"column {setup.column}, device {setup.device}, torch threads {torch.get_num_threads()}, "
          f"{args.seconds:.0f} s per phase, {os.cpu_count()} CPUs")
    print(f"  raw env groups (random actions): {raw:8,.0f} agent steps/s  {raw_cpu:6.3f} CPU-s/1000 steps  "
          f"(before {raw_before:,.0f}, after {raw_after:,.0f})")
    print(f"  evaluator loop:                  {evaluator:8,.0f} agent steps/s  {eval_cpu:6.3f} CPU-s/1000 steps  "
          f"({len(results)} episodes finished)")
    print(f"  raw, one {args.num_envs}-env vector env:       {raw_single:8,.0f} agent steps/s  {raw_single_cpu:6.3f} "
          f"CPU-s/1000 steps  (reference)")
    print(f"  inference alone (batch {obs.shape[0]}):       {inference:8,.0f} samples/s     {inference_cpu:6.3f} "
          f"CPU-s/1000 samples")
    # any evaluator must spend at least the raw emulation's CPU plus the forward pass's CPU on every agent step
    cores = os.cpu_count() or 1
    ceiling = min(raw, cores / (raw_cpu + inference_cpu) * 1000)
    print(f"  ceiling on {cores} cores:                {ceiling:8,.0f} agent steps/s = {ceiling / raw:.2f}x raw "
          f"(emulation + inference CPU per step, every core busy, zero other cost)")
    print(f"  ratio evaluator / raw env: {evaluator / raw:.2f}x wall-clock, {raw_cpu / eval_cpu:.2f}x in CPU time per "
          f"agent step (target >= 0.8x; CPU time is what a dedicated machine of this size turns into speed)")


if __name__ == "__main__":
    main()
