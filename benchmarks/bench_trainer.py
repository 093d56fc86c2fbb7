"""Trainer speed with the thesis config: SPS of columns 1, 2, 3 beside the bound made of rates measured here.

    python benchmarks/bench_trainer.py                      # thesis config: 50 envs x 100 steps, 10 x 500, 15 epochs
    python benchmarks/bench_trainer.py --rounds 5           # more rounds, tighter medians
    python benchmarks/bench_trainer.py --update-epochs 10   # the config of the README's figures (see below)

The epochs come from the trainer's Args: 15 since the trainer took the thesis's own run config (num_sgd_iter 15).
The README's trainer figures before that change were measured with 10 epochs (RLlib's tuned Atari example).

bound = 1 / (1/env_steps_per_s + update_epochs/fwd_bwd_samples_per_s + 1/inference_samples_per_s), where
env_steps_per_s is the vector env with random actions, fwd_bwd_samples_per_s one column-1 PPO minibatch step
(forward, backward, Adam) and inference_samples_per_s a column-1 rollout forward over all envs. Targets:
SPS(column 1) >= 0.95 x bound, SPS(column 2) >= 0.6 x SPS(column 1), SPS(column 3) >= 0.55 x SPS(column 1).
A second table gives columns 2 and 3 their own bound in the same way (their SGD step on cached frozen
activations, their rollout forward through all columns): bound_c2 / bound_c1 and bound_c3 / bound_c1 are the
ratios a trainer with no overhead at all would reach, i.e. what the model's own cost allows.

A shared machine's speed drifts by tens of percent over minutes, so the figures are taken in rounds, and within a
round in a mirrored order that cancels a linear drift: the three rates, one training update of each column in the
order 1, 2, 3, 3, 2, 1 (each a fresh one-update run: column 1 from scratch, columns 2 and 3 from the warm-up runs'
checkpoints), the three rates again. A column's time is the mean of its two updates, the bound's the mean of its
two measurements' seconds per step (the rates shown are harmonic means), and every ratio is taken within a round.
The table shows each round; the verdict uses the medians over rounds. A warm-up round (not counted) comes first:
in a warm process a run's first update is as fast as its later ones, which it is not in a cold one.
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
from games.game_backends import make_vector_env
from memento_env import MementoBuffer  # noqa: E402
from pnn import PNN  # noqa: E402
from ppo_pnn_memento import Args as TrainArgs  # noqa: E402
from ppo_pnn_memento import keep_freed_memory, train  # noqa: E402


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """game to benchmark"""
    # the thesis config: the trainer's defaults
    num_envs: int = TrainArgs.num_envs
    """parallel envs"""
    num_steps: int = TrainArgs.num_steps
    """rollout fragment length"""
    num_minibatches: int = TrainArgs.num_minibatches
    """minibatches per epoch"""
    update_epochs: int = TrainArgs.update_epochs
    """SGD epochs"""
    rounds: int = 3
    """measured rounds, each: the three rates, one update per column in the order 1, 2, 3, 3, 2, 1, the rates again"""
    env_steps: int = 10_000
    """agent steps for the raw env rate, per round"""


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


def measure_model_rates(args: Args, num_actions: int, num_columns: int = 1) -> tuple[float, float]:
    """(fwd_bwd, inference) samples/s of the last column of a `num_columns`-column PNN: one PPO minibatch step on
    the frozen columns' cached activations (as the trainer's SGD), and one rollout forward over all envs."""
    model = PNN((4, 84, 84), num_actions, num_columns)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=TrainArgs.learning_rate, eps=1e-5,
                                 fused=True)  # as the trainer's
    minibatch = args.num_envs * args.num_steps // args.num_minibatches
    # frames stored channels-last, as the trainer keeps its batch
    obs = torch.randint(0, 256, (minibatch, 4, 84, 84), dtype=torch.uint8).contiguous(memory_format=torch.channels_last)
    actions = torch.randint(0, num_actions, (minibatch,))
    with torch.no_grad():
        laterals = model.lateral_inputs(obs)  # None for column 1

    def fwd_bwd():
        logits, value = model(obs, laterals=laterals)
        loss = -torch.log_softmax(logits, -1).gather(1, actions[:, None]).mean() + value.pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    fwd_bwd()
    start, reps = time.perf_counter(), 20  # ~2 s for column 1: long enough to average the machine's short swings
    for _ in range(reps):
        fwd_bwd()
    fwd_bwd_rate = reps * minibatch / (time.perf_counter() - start)

    rollout_obs = obs[: args.num_envs]
    with torch.no_grad():
        model.forward_with_laterals(rollout_obs)
        start, reps = time.perf_counter(), 100
        for _ in range(reps):
            logits, _, _ = model.forward_with_laterals(rollout_obs)  # all columns, as in the trainer's rollout
            torch.multinomial(torch.softmax(logits, -1), 1)  # the trainer's sampling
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


def update_seconds(run_dir: Path) -> dict:
    """Seconds of the run's last update: whole, rollout and SGD (from metrics.jsonl)."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    last = [r for r in records if "perf/update_seconds" in r][-1]
    return {part: float(last[f"perf/{part}_seconds"]) for part in ("update", "rollout", "sgd")}


def run_columns(common: dict, parents: dict, tag: str, order=(1, 2, 3)) -> tuple[dict, dict]:
    """One one-update run per entry of `order`, column c > 1 from column c-1's checkpoint in `parents` (empty: the
    runs just made); returns ({column: [seconds of each of its runs]}, {column: run dir})."""
    seconds, dirs = {}, {}
    for k, column in enumerate(order):
        # the random-play buffer was not made from the parent checkpoint: the trainer refuses it unless allowed
        extra = {} if column == 1 else {"init_checkpoint": f"{(parents or dirs)[column - 1]}/latest.pt",
                                        "memento_buffer": "buffer.npz", "allow_foreign_buffer": True}
        summary = train(TrainArgs(**common, exp_name=f"bench_{tag}_{k}_c{column}", **extra))
        dirs[column] = Path(summary["run_dir"])
        seconds.setdefault(column, []).append(update_seconds(dirs[column]))
    return seconds, dirs


def mean_parts(runs: list[dict]) -> dict:
    return {part: float(np.mean([r[part] for r in runs])) for part in runs[0]}


def bound_seconds_per_step(args: Args, num_actions: int) -> tuple[dict, dict]:
    """Per column c: the seconds per agent step of its bound, 1/env + epochs/fwd_bwd_c + 1/inference_c, and the
    rates (column 1's are the issue's bound; columns 2 and 3 show what their SPS could be with no trainer
    overhead: their own model cost)."""
    rates = {"env": measure_env_rate(args)}
    seconds = {}
    for column in (1, 2, 3):
        fwd_bwd, inference = measure_model_rates(args, num_actions, column)
        suffix = "" if column == 1 else f"_c{column}"
        rates[f"fwd_bwd{suffix}"], rates[f"inference{suffix}"] = fwd_bwd, inference
        seconds[column] = 1 / rates["env"] + args.update_epochs / fwd_bwd + 1 / inference
    return seconds, rates


def main(args: Args) -> None:
    keep_freed_memory()  # the trainer's allocator setting, so that the bound's rates are measured like it runs
    print(f"machine: {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads")
    envs = make_vector_env(args.env_id, 1, seed=0)
    num_actions = envs.single_action_space.n
    envs.close()
    batch = args.num_envs * args.num_steps
    common = dict(env_id=args.env_id, num_envs=args.num_envs, num_steps=args.num_steps,
                  num_minibatches=args.num_minibatches, update_epochs=args.update_epochs, total_timesteps=batch,
                  wandb_mode="disabled", save_every_updates=10**9)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            make_buffer(args, Path(tmp) / "buffer.npz")
            _, parents = run_columns(common, {}, "warmup")  # warm process; checkpoints for columns 2, 3
            for r in range(1, args.rounds + 1):
                before, rates_before = bound_seconds_per_step(args, num_actions)
                runs, _ = run_columns(common, parents, f"round{r}", order=(1, 2, 3, 3, 2, 1))
                after, rates_after = bound_seconds_per_step(args, num_actions)
                seconds = {c: mean_parts(runs[c]) for c in (1, 2, 3)}
                # rates as harmonic means (mean seconds per sample): the bound then follows from the printed rates
                rows.append({"round": r, **{k: 2 / (1 / rates_before[k] + 1 / rates_after[k]) for k in rates_before},
                             "seconds": seconds,
                             "column_bounds": {c: 2 / (before[c] + after[c]) for c in (1, 2, 3)},  # [1]: the bound
                             "sps": {c: batch / s["update"] for c, s in seconds.items()}})
                print(f"round {r}/{args.rounds} done", flush=True)
        finally:
            os.chdir(cwd)

    print()
    print(f"{args.env_id}, {args.num_envs} envs x {args.num_steps} steps, {args.num_minibatches} minibatches, "
          f"{args.update_epochs} epochs; minibatch {batch // args.num_minibatches}, rollout batch {args.num_envs}")
    print("(rates: harmonic mean of the measurements before and after the round's runs; SPS: from the mean time of a "
          "column's two runs)")
    print("round  env_steps/s  fwd_bwd/s  inference/s   bound | SPS c1   c2   c3 | c1/bound c2/c1 c3/c1")
    for row in rows:
        sps, bound = row["sps"], row["column_bounds"][1]
        print(f"{row['round']:5d}  {row['env']:11,.0f}  {row['fwd_bwd']:9,.0f}  {row['inference']:11,.0f}  "
              f"{bound:6.1f} | {sps[1]:5.1f} {sps[2]:5.1f} {sps[3]:5.1f} | {sps[1] / bound:8.2f} "
              f"{sps[2] / sps[1]:5.2f} {sps[3] / sps[1]:5.2f}")
    print()
    print("each column's own bound (its SGD step and rollout forward measured like column 1's; env rate as above):")
    print("round  fwd_bwd/s c2    c3  inference/s c2    c3 | bound c1    c2    c3 | SPS/bound c1   c2   c3 | "
          "bound c2/c1 c3/c1")
    for row in rows:
        b, sps = row["column_bounds"], row["sps"]
        print(f"{row['round']:5d}  {row['fwd_bwd_c2']:12,.0f} {row['fwd_bwd_c3']:5,.0f}  {row['inference_c2']:14,.0f} "
              f"{row['inference_c3']:5,.0f} | {b[1]:8.1f} {b[2]:5.1f} {b[3]:5.1f} | {sps[1] / b[1]:12.2f} "
              f"{sps[2] / b[2]:4.2f} {sps[3] / b[3]:4.2f} | {b[2] / b[1]:11.3f} {b[3] / b[1]:5.3f}")
    last = rows[-1]["seconds"]
    for c, s in last.items():
        print(f"  round {rows[-1]['round']}, column {c} (mean of 2): {s['update']:5.1f} s per update = rollout "
              f"{s['rollout']:5.1f} s + SGD {s['sgd']:5.1f} s + other {s['update'] - s['rollout'] - s['sgd']:4.1f} s")

    def median(values) -> float:
        return float(np.median(list(values)))
    c1_bound = median(row["sps"][1] / row["column_bounds"][1] for row in rows)
    c2_c1 = median(row["sps"][2] / row["sps"][1] for row in rows)
    c3_c1 = median(row["sps"][3] / row["sps"][1] for row in rows)
    print()
    print("with no trainer overhead at all (each column at its own bound) the ratios would be "
          f"c2/c1 {median(r['column_bounds'][2] / r['column_bounds'][1] for r in rows):.3f} and "
          f"c3/c1 {median(r['column_bounds'][3] / r['column_bounds'][1] for r in rows):.3f} (medians)")
    print(f"median bound {median(row['column_bounds'][1] for row in rows):.1f} agent steps/s; median SPS: "
          + ", ".join(f"column {c} {median(row['sps'][c] for row in rows):.1f}" for c in (1, 2, 3)))
    # three decimals and the verdict from the unrounded median: 0.548 must not read as a met 0.55
    for name, value, target in (("SPS column 1 / bound       ", c1_bound, 0.95),
                                ("SPS column 2 / SPS column 1", c2_c1, 0.60),
                                ("SPS column 3 / SPS column 1", c3_c1, 0.55)):
        print(f"{name}  {value:.3f}   (target >= {target:.2f}: {'met' if value >= target else 'missed'})")


if __name__ == "__main__":
    main(tyro.cli(Args))
