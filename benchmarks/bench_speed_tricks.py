"""What each speed-only trick of the trainer buys: one PPO minibatch step with the trick and without it.

    python benchmarks/bench_speed_tricks.py                   # Atari network (Table 4.2), thesis minibatch 500
    python benchmarks/bench_speed_tricks.py --rounds 7 --steps 10

The tricks (issue 23): the three paths of pnn.PNNBlock.layer that avoid a generic padded conv (a full-kernel
layer as a matrix product; a symmetric pad done by the conv; an asymmetric pad moved into the kernel on CPU),
ppo_pnn_memento.take_rows (one index_select instead of advanced indexing) and keep_freed_memory (glibc's mallopt).
Each variant turns one trick off and times the same step: the minibatch gather (take_rows), forward, backward and
Adam, of column 1 and of column 2 (on column 1's cached activations, as the trainer's SGD) and a column-1 rollout
forward over the envs. Variants alternate within a round (A, B, ..., B, A: a linear drift cancels) and the table
gives the median over rounds of each variant's seconds relative to all tricks on; a control variant (every
trick on, measured as another variant) shows the noise floor. keep_freed_memory is
process-wide and cannot be undone, so it is timed in fresh processes, alternately with and without it.

The seconds are the process's CPU seconds (user + system: page faults included), not wall time: on a shared
machine a process waits for a core for a varying part of each measurement, which the CPU time leaves out. With
--torch-threads 1 (the default here) they are the work itself; more threads add their spin-waiting to both sides.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import pnn  # noqa: E402
from pnn import PNN  # noqa: E402
import ppo_pnn_memento  # noqa: E402

REAL_LAYER = pnn.PNNBlock.layer


@dataclass
class Args:
    num_envs: int = 50
    """rollout batch (the trainer's --num-envs)"""
    batch_size: int = 5000
    """rows the minibatch is drawn from (--num-envs x --num-steps)"""
    minibatch_size: int = 500
    """rows of one SGD step (batch / --num-minibatches)"""
    steps: int = 6
    """SGD steps per measurement"""
    rounds: int = 5
    """measured rounds; the table shows medians over them"""
    minatar: bool = False
    """the MinAtar network (10x10 input) instead of the Atari one"""
    torch_threads: int = 1
    """torch intra-op threads (1: CPU seconds are the work itself, without other threads' spin-waiting)"""
    only: str = ""
    """internal: run one keep_freed_memory measurement in this process (on/off) and print its seconds"""


def layer_without(trick: str):
    """PNNBlock.layer with one of its paths replaced by the generic F.pad + conv2d."""
    def layer(self, weight, bias, x):
        if weight.dim() == 2:
            return F.linear(x, weight, bias)
        left, right, top, bottom = self.pad
        full = (x.shape[-2] + top + bottom, x.shape[-1] + left + right) == tuple(weight.shape[-2:])
        symmetric = left == right == top == bottom
        if (trick == "matmul" and full) or (trick == "symmetric" and symmetric and not full and any(self.pad)) \
                or (trick == "asymmetric" and not symmetric and not full):
            return F.conv2d(F.pad(x, self.pad) if any(self.pad) else x, weight, bias, self.W.stride)
        return REAL_LAYER(self, weight, bias, x)
    return layer


def plain_take_rows(batch, rows):
    return batch[rows]


class Step:
    """One SGD step of the trainer (ppo_loss, backward, fused Adam) on a fixed batch, for column `columns`."""

    def __init__(self, args: Args, columns: int):
        shape = (4, 10, 10) if args.minatar else (4, 84, 84)
        self.model = PNN(shape, 6, columns, seed=0)
        g = torch.Generator().manual_seed(0)
        high = 2 if args.minatar else 256
        obs = torch.randint(0, high, (args.batch_size, *shape), dtype=torch.uint8, generator=g
                            ).contiguous(memory_format=torch.channels_last)
        with torch.no_grad():
            laterals = self.model.lateral_inputs(obs)
            logits, values = self.model(obs[: args.minibatch_size])
        n = args.batch_size
        old_logits = torch.randn(n, 6, generator=g)
        actions = torch.randint(0, 6, (n,), generator=g)
        self.batch = ppo_pnn_memento.RolloutBatch(
            obs=obs, laterals=laterals, actions=actions,
            logprobs=torch.log_softmax(old_logits, -1).gather(1, actions[:, None]).squeeze(1), old_logits=old_logits,
            advantages=torch.randn(n, generator=g), returns=torch.randn(n, generator=g),
            values=torch.randn(n, generator=g))
        self.optimizer = torch.optim.Adam(self.model.trainable_parameters(), lr=5e-5, eps=1e-5, fused=True)
        self.train_args = ppo_pnn_memento.Args()
        self.args = args
        self.rollout_obs = obs[: args.num_envs].clone().contiguous(memory_format=torch.channels_last)

    def sgd_seconds(self) -> float:
        start = time.process_time()
        for _ in range(self.args.steps):
            rows = torch.randperm(self.args.batch_size)[: self.args.minibatch_size]
            loss, _ = ppo_pnn_memento.ppo_loss(self.model, self.batch, rows, 0.5, self.train_args)
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
        return (time.process_time() - start) / self.args.steps

    def rollout_seconds(self) -> float:
        start, reps = time.process_time(), 10 * self.args.steps
        with torch.no_grad():
            for _ in range(reps):
                self.model.forward_with_laterals(self.rollout_obs)
        return (time.process_time() - start) / reps


def with_variant(variant: str, measure):
    if variant.startswith("no_") and variant[3:] in ("matmul", "symmetric", "asymmetric"):
        pnn.PNNBlock.layer = layer_without(variant[3:])
    elif variant == "no_take_rows":
        ppo_pnn_memento.take_rows = plain_take_rows
    try:
        return measure()
    finally:
        pnn.PNNBlock.layer = REAL_LAYER
        ppo_pnn_memento.take_rows = REAL_TAKE_ROWS


REAL_TAKE_ROWS = ppo_pnn_memento.take_rows


def mallopt_seconds(args: Args, on: bool) -> float:
    """Seconds of a column-1 SGD step in a fresh process with (on) or without keep_freed_memory."""
    flags = ["--only", "on" if on else "off", "--steps", str(args.steps), "--minibatch-size", str(args.minibatch_size),
             "--batch-size", str(args.batch_size), "--num-envs", str(args.num_envs),
             "--torch-threads", str(args.torch_threads)]
    flags += ["--minatar"] if args.minatar else []
    out = subprocess.run([sys.executable, __file__, *flags], capture_output=True, text=True, check=True).stdout
    return float(out.split()[-1])


def main(args: Args) -> None:
    torch.set_num_threads(args.torch_threads)
    if args.only:
        if args.only == "on":
            ppo_pnn_memento.keep_freed_memory()
        step = Step(args, 1)
        step.sgd_seconds()  # warm-up
        print(step.sgd_seconds())
        return
    ppo_pnn_memento.keep_freed_memory()  # as the trainer runs
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load average {load:.1f}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; {'MinAtar' if args.minatar else 'Atari'} network, minibatch "
          f"{args.minibatch_size} of {args.batch_size}, rollout batch {args.num_envs}", flush=True)
    # control: every trick on again, the noise floor of the ratios (as is no_take_rows for rollout_c1, which
    # gathers no minibatch)
    variants = ["all_on", "no_matmul", "no_symmetric", "no_asymmetric", "no_take_rows", "control"]
    steps = {c: Step(args, c) for c in (1, 2)}
    measures = {"sgd_c1": steps[1].sgd_seconds, "sgd_c2": steps[2].sgd_seconds,
                "rollout_c1": steps[1].rollout_seconds}
    for m in measures.values():
        m()  # warm-up
    ratios: dict[str, dict[str, list[float]]] = {v: {m: [] for m in measures} for v in variants[1:]}
    absolute: dict[str, list[float]] = {m: [] for m in measures}
    mallopt: list[float] = []
    for r in range(args.rounds):
        order = variants + variants[::-1]
        seconds = {v: {m: [] for m in measures} for v in variants}
        for v in order:
            for name, m in measures.items():
                seconds[v][name].append(with_variant(v, m))
        for name in measures:
            base = float(np.mean(seconds["all_on"][name]))
            absolute[name].append(base)
            for v in variants[1:]:
                ratios[v][name].append(float(np.mean(seconds[v][name])) / base)
        on_off = [mallopt_seconds(args, on) for on in (True, False, False, True)]
        mallopt.append((on_off[1] + on_off[2]) / (on_off[0] + on_off[3]))
        print(f"round {r + 1}/{args.rounds} done", flush=True)

    print(f"\nCPU seconds with every trick on (median of {args.rounds} rounds): "
          + ", ".join(f"{m} {np.median(v):.3f}" for m, v in absolute.items()))
    print("CPU time without the trick / with it (median over rounds; > 1: the trick buys time), per round in []")
    print(f"{'variant':15s} " + " ".join(f"{m:>11s}" for m in measures))
    for v in variants[1:]:
        print(f"{v:15s} " + " ".join(f"{np.median(ratios[v][m]):11.3f}" for m in measures))
        print(" " * 16 + json.dumps({m: [round(x, 3) for x in ratios[v][m]] for m in measures}))
    print(f"{'no_mallopt':15s} {np.median(mallopt):11.3f} (sgd_c1, fresh processes) {[round(x, 3) for x in mallopt]}")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main(tyro.cli(Args))
