"""One short check for a GPU machine (issue 16): the trainer's speed on one GPU with the thesis config, and the
evaluator's with --device cuda beside its raw env rate. About 5 minutes; prints figures, changes nothing.

    python benchmarks/gpu_check.py                  # Breakout, 3 updates per column, evaluator 10 s per phase
    python benchmarks/gpu_check.py --updates 2 --evaluator-seconds 5   # quicker

Trainer: one run of 3 updates per column (1, then 2 and 3 on a random-play Memento buffer), each with the
trainer's defaults (50 envs x 100 steps, 10 minibatches of 500, 15 epochs; Table 4.1), on cuda:0. The first update
of each run warms up (CUDA context, cuDNN autotuning) and is left out: SPS, rollout and SGD seconds are the mean of
the others, read from metrics.jsonl (perf/rollout_seconds: env stepping and inference, perf/sgd_seconds: the
update). Evaluator: benchmarks/bench_evaluator.py --device cuda (its evaluator loop against the raw env rate on the
same envs, and the ceiling of this machine's cores).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from bench_trainer import Args as BenchArgs  # noqa: E402
from bench_trainer import make_buffer  # noqa: E402
from ppo_pnn_memento import Args as TrainArgs  # noqa: E402
from ppo_pnn_memento import train  # noqa: E402


@dataclass
class Args:
    env_id: str = "BreakoutNoFrameskip-v4"
    """Atari game"""
    updates: int = 3
    """updates per column's run (the first is a warm-up, not counted); at least 2"""
    evaluator_seconds: float = 10.0
    """bench_evaluator.py's --seconds (measuring time per phase)"""
    evaluator_envs: int = 64
    """bench_evaluator.py's --num-envs (the evaluator's default)"""


def update_records(run_dir: Path) -> list[dict]:
    return [r for r in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())
            if "perf/update_seconds" in r]


def trainer_figures(args: Args) -> None:
    defaults = TrainArgs()
    batch = defaults.num_envs * defaults.num_steps
    print(f"trainer: {args.env_id}, thesis config ({defaults.num_envs} envs x {defaults.num_steps} steps, "
          f"{defaults.num_minibatches} minibatches, {defaults.update_epochs} epochs), {args.updates} updates per "
          f"column, the first not counted", flush=True)
    print(f"{'column':>6} | {'SPS':>7} | {'update s':>8} | {'rollout s':>9} | {'SGD s':>6} | {'rollout share':>13}")
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            make_buffer(BenchArgs(env_id=args.env_id), Path("buffer.npz"))
            parent = None
            for column in (1, 2, 3):
                # columns 2 and 3 on a random-play buffer: the model's cost, not the states, matters here
                stage = {} if parent is None else {"init_checkpoint": str(parent), "memento_buffer": "buffer.npz",
                                                   "allow_foreign_buffer": True}
                summary = train(TrainArgs(env_id=args.env_id, total_timesteps=args.updates * batch,
                                          wandb_mode="disabled", run_name=f"gpu_check_c{column}", **stage))
                run_dir = Path(summary["run_dir"])
                warm = update_records(run_dir)[1:]
                update, rollout, sgd = (float(np.mean([r[f"perf/{k}_seconds"] for r in warm]))
                                        for k in ("update", "rollout", "sgd"))
                print(f"{column:>6} | {batch / update:7.1f} | {update:8.2f} | {rollout:9.2f} | {sgd:6.2f} | "
                      f"{rollout / update:13.2f}", flush=True)
                parent = run_dir / "latest.pt"
        finally:
            os.chdir(cwd)


def main(args: Args) -> None:
    if args.updates < 2:
        raise SystemExit(f"error: --updates {args.updates}: expected >= 2 (the first update is a warm-up)")
    if not torch.cuda.is_available():
        raise SystemExit("error: no CUDA device here (torch.cuda.is_available() is False; torch "
                         f"{torch.__version__}): benchmarks/gpu_check.py measures a GPU, run it on a GPU machine")
    print(f"machine: {torch.cuda.get_device_name(0)}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
          f"CUDA {torch.version.cuda}", flush=True)
    start = time.time()
    trainer_figures(args)
    print(f"(trainer part: {time.time() - start:.0f} s)\n", flush=True)
    command = [sys.executable, str(HERE / "bench_evaluator.py"), "--env-id", args.env_id, "--device", "cuda",
               "--num-envs", str(args.evaluator_envs), "--seconds", str(args.evaluator_seconds)]
    print("evaluator: " + " ".join(command[1:]), flush=True)
    subprocess.run(command, check=True)
    print(f"\ngpu_check done in {time.time() - start:.0f} s")


if __name__ == "__main__":
    main(tyro.cli(Args))
