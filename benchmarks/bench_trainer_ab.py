"""Whole trainer runs of two commits, alternating A B A B on an idle machine: is B as fast as A (issue 33)?

    python benchmarks/bench_trainer_ab.py --commits 8c0d82d HEAD --pairs 2              # both backends
    python benchmarks/bench_trainer_ab.py --commits 1b0202d 41f6f16 --backends minatar --pairs 3

Each commit is checked out once into a git worktree under --work-dir (the code measured is the commit, not the
work tree). A measurement is one whole `ppo_pnn_memento.py` process, timed from start to exit (imports, env
construction and the first checkpoint included): what a user waits for. The runs alternate A B A B ..., so a
drift of the machine falls on both sides. Wall time only means something on an idle machine: before each run
the script waits (up to --max-wait-s) for the 1-minute load average to fall below --max-load, records it, and
marks a pair measured above it. Atari runs also report the trainer's own last SPS (its log line), which leaves
out the start-up.

Backends (fixed configs, one torch thread for MinAtar as in the issue, the default threads for Atari):
- minatar: MinAtar/Breakout-v1, 204,800 agent steps, 16 envs x 128 steps, 4 minibatches, 4 epochs, lr 2.5e-4;
- atari: BreakoutNoFrameskip-v4, the thesis config (Table 4.1 defaults), 10,000 agent steps;
- minatar_default: the minatar config without --torch-threads 1, i.e. each commit's default threads;
- minatar_startup: 256 agent steps of MinAtar/Seaquest-v1 (4 envs x 16 steps, 1 epoch): a tiny stage, as the
  tests and every pipeline stage start one, whose cost is the process's imports and set-up (issue 43.12).
Each run also reports its CPU-seconds (user + system of the process and its children).
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
TRAINER_ARGS = {
    "minatar": ["--env-id", "MinAtar/Breakout-v1", "--total-timesteps", "204800", "--num-envs", "16",
                "--num-steps", "128", "--num-minibatches", "4", "--update-epochs", "4", "--learning-rate", "2.5e-4",
                "--torch-threads", "1"],
    "atari": ["--env-id", "BreakoutNoFrameskip-v4", "--total-timesteps", "10000"],
}
# the MinAtar config with each commit's own default threads (issue 40 changed the default to one thread)
TRAINER_ARGS["minatar_default"] = TRAINER_ARGS["minatar"][:-2]
TRAINER_ARGS["minatar_startup"] = ["--env-id", "MinAtar/Seaquest-v1", "--total-timesteps", "256", "--num-envs", "4",
                                   "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "1",
                                   "--score-window-episodes", "4", "--save-every-updates", "1", "--torch-threads", "1"]
SPS_LINE = re.compile(r"SPS (\d+)")


@dataclass
class Args:
    commits: list[str] = field(default_factory=lambda: ["8c0d82d", "HEAD"])
    """the two commits, A (before) and B (after)"""
    backends: list[str] = field(default_factory=lambda: ["minatar", "atari"])
    """which trainer configs to time (minatar, atari)"""
    pairs: int = 2
    """A B pairs per backend (at least two for a claim)"""
    max_load: float = 1.0
    """the 1-minute load average below which the machine counts as idle"""
    max_wait_s: float = 300.0
    """how long to wait for the load to fall before measuring anyway (the pair is then marked)"""
    work_dir: str = ""
    """where the worktrees go (default: a temporary folder, removed at the end)"""


def checkout(commit: str, work_dir: Path) -> Path:
    sha = subprocess.run(["git", "rev-parse", "--short", commit], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.strip()
    tree = work_dir / sha
    if not tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", "--force", str(tree), sha], cwd=REPO,
                       capture_output=True, check=True)
    return tree


def wait_for_idle(args: Args) -> float:
    start = time.time()
    while os.getloadavg()[0] >= args.max_load and time.time() - start < args.max_wait_s:
        time.sleep(5)
    return os.getloadavg()[0]


def child_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_trainer(tree: Path, backend: str) -> tuple[float, float, int | None]:
    """One whole trainer process in a fresh folder: its wall seconds, its CPU-seconds and its last logged SPS."""
    env = {**os.environ, "WANDB_MODE": "disabled", "PYTHONPATH": str(tree)}
    if backend in ("minatar", "minatar_startup"):
        env["OMP_NUM_THREADS"] = "1"
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, str(tree / "ppo_pnn_memento.py"), *TRAINER_ARGS[backend], "--wandb-mode",
                   "disabled"]
        start, cpu = time.perf_counter(), child_cpu_s()
        done = subprocess.run(command, cwd=out, env=env, capture_output=True, text=True)
        seconds, cpu = time.perf_counter() - start, child_cpu_s() - cpu
    if done.returncode != 0:
        raise SystemExit(f"error: the trainer of {tree} failed ({backend}):\n{done.stderr[-2000:]}")
    sps = SPS_LINE.findall(done.stdout + done.stderr)
    return seconds, cpu, int(sps[-1]) if sps else None


def main(args: Args) -> None:
    if len(args.commits) != 2:
        raise SystemExit(f"error: --commits takes two commits (before, after), got {len(args.commits)}")
    unknown = set(args.backends) - set(TRAINER_ARGS)
    if unknown:
        raise SystemExit(f"error: --backends: unknown {sorted(unknown)}; expected some of {sorted(TRAINER_ARGS)}")
    work_dir = Path(args.work_dir or tempfile.mkdtemp(prefix="bench_ab_"))
    trees = [checkout(c, work_dir) for c in args.commits]
    print(f"machine: {os.cpu_count()} cores; A = {args.commits[0]} ({trees[0].name}), "
          f"B = {args.commits[1]} ({trees[1].name}); order A B per pair, {args.pairs} pairs", flush=True)
    summary = []
    try:
        for backend in args.backends:
            rows = []
            for pair in range(args.pairs):
                got = []
                for name, tree in zip("AB", trees):
                    load = wait_for_idle(args)
                    seconds, cpu, sps = run_trainer(tree, backend)
                    got.append((seconds, sps, load, cpu))
                    print(f"{backend} pair {pair + 1} {name}: {seconds:6.1f} s, {cpu:6.1f} CPU-s, trainer SPS {sps}, "
                          f"load before {load:.2f}{'  (NOT idle)' if load >= args.max_load else ''}", flush=True)
                rows.append(got)
            ratios = np.array([b[0] / a[0] for a, b in rows])
            sps_ratios = [b[1] / a[1] for a, b in rows if a[1] and b[1]]
            cpu_ratios = np.array([b[3] / a[3] for a, b in rows])
            summary.append((backend, rows, ratios, sps_ratios, cpu_ratios))
    finally:
        if not args.work_dir:
            for tree in trees:
                subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
    print(f"\n{'backend':15s} {'A s (median)':>12s} {'B s (median)':>12s} {'B/A wall':>9s} {'min-max':>12s} "
          f"{'B/A CPU-s':>9s} {'min-max':>12s} {'B/A SPS':>8s}  max load")
    for backend, rows, ratios, sps_ratios, cpu_ratios in summary:
        a_s, b_s = np.median([r[0][0] for r in rows]), np.median([r[1][0] for r in rows])
        sps = f"{np.median(sps_ratios):8.3f}" if sps_ratios else f"{'-':>8s}"
        load = max(x[2] for r in rows for x in r)
        print(f"{backend:15s} {a_s:12.1f} {b_s:12.1f} {np.median(ratios):9.3f} "
              f"{ratios.min():5.3f}-{ratios.max():5.3f} {np.median(cpu_ratios):9.3f} "
              f"{cpu_ratios.min():5.3f}-{cpu_ratios.max():5.3f} {sps}  {load:.2f}")


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
