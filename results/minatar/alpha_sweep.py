"""The adapters' alpha init (Sec. 3.1: alpha in {1, 0.1, 0.01}) chosen on the Memento env's training curve, never on
test games: one Memento-PNN column per value from one base checkpoint and its buffer, the same seed and budget.

    python results/minatar/alpha_sweep.py --checkpoint runs/base_s1/runs/c1_base_s1/best.pt \
        --buffer runs/base_s1/buffers/c1_buffer.npz --out results/minatar/breakout/alpha_sweep --timesteps 300000

Writes <out>/alpha_sweep.json and .md: per alpha init, the mean game score of the training episodes (on the Memento
env, so scores include their start states' offset) in the last --final-steps agent steps, the adapters' alphas at
the end, and a compact curve per run (replicates.compact_curve); the choice = the highest final mean.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from replicates import compact_curve  # noqa: E402


@dataclass
class Args:
    checkpoint: str
    """the base checkpoint Memento-PNN starts from"""
    buffer: str
    """its stage-2 Memento buffer"""
    out: str
    """where the runs and the summary go"""
    alphas: list[float] = field(default_factory=lambda: [1.0, 0.1, 0.01])
    """alpha inits to compare (Sec. 3.1)"""
    timesteps: int = 300_000
    """agent steps per run"""
    final_steps: int = 100_000
    """the training curve's last stretch whose mean game score chooses"""
    seed: int = 1
    """the seed of every run (only alpha differs)"""
    at_once: int = 2
    """runs at the same time"""
    train_args: str = ("--num-envs 16 --num-steps 128 --num-minibatches 4 --update-epochs 4 --learning-rate 2.5e-4 "
                       "--wandb-mode disabled --save-every-updates 20 --torch-threads 1")
    """the trainer flags of every run (the experiment's)"""


def run_one(args: Args, alpha: float) -> dict:
    name = f"alpha_{alpha:g}"
    out = Path(args.out)
    cmd = [sys.executable, str(ROOT / "ppo_pnn_memento.py"), "--init-checkpoint", os.path.abspath(args.checkpoint),
           "--memento-buffer", os.path.abspath(args.buffer), "--seed", str(args.seed), "--run-name", name,
           "--total-timesteps", str(args.timesteps), "--alpha-init", str(alpha), *args.train_args.split()]
    start = time.time()
    with open(out / f"{name}.log", "w") as log:
        subprocess.run(cmd, cwd=out, stdout=log, stderr=subprocess.STDOUT, check=True)
    records = [json.loads(line) for line in (out / "runs" / name / "metrics.jsonl").read_text().splitlines()]
    games = [(r["global_step"], r["charts/game_score"]) for r in records if "charts/game_score" in r]
    last = [s for step, s in games if step > args.timesteps - args.final_steps]
    curve = compact_curve(out / "runs" / name / "metrics.jsonl")
    alphas = {k: v[-1] for k, v in curve.items() if k.startswith("pnn/alpha/")}
    return {"alpha_init": alpha, "final_mean_game_score": float(np.mean(last)), "final_games": len(last),
            "final_alphas": alphas, "wall_s": round(time.time() - start, 1), "command": " ".join(cmd), "curve": curve}


def main(args: Args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(args.at_once) as pool:
        runs = list(pool.map(lambda a: run_one(args, a), args.alphas))
    best = max(runs, key=lambda r: r["final_mean_game_score"])
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    summary = {"checkpoint": args.checkpoint, "buffer": args.buffer, "timesteps": args.timesteps,
               "final_steps": args.final_steps, "seed": args.seed, "commit": commit, "chosen_alpha_init":
               best["alpha_init"], "rule": f"highest mean game score of the training episodes on the Memento env in "
                                          f"the last {args.final_steps:,} of {args.timesteps:,} agent steps",
               "runs": runs}
    (out / "alpha_sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    md = [f"# alpha init on the Memento env's training curve\n", f"{summary['rule']}; seed {args.seed}; "
          f"checkpoint {args.checkpoint}, buffer {args.buffer}; commit {commit[:12]}.\n",
          "| alpha init | final mean game score (games) | alphas at the end (per layer) | wall s |", "|---|---|---|---|"]
    for r in runs:
        alphas = ", ".join(f"{k.split('/')[2]} {v:.3f}" for k, v in r["final_alphas"].items())
        md.append(f"| {r['alpha_init']:g} | {r['final_mean_game_score']:.2f} ({r['final_games']}) | {alphas} | "
                  f"{r['wall_s']} |")
    md.append(f"\nChosen: alpha init {best['alpha_init']:g}.")
    (out / "alpha_sweep.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main(tyro.cli(Args))
