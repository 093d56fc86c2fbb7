"""Thread settings of one commit's MinAtar trainer, alternated on an idle machine (issue 40): what the default of one
torch thread with OMP_WAIT_POLICY=PASSIVE costs against two threads, passive or spinning.

    python benchmarks/bench_thread_settings.py --commit 806c102 --rounds 2

Each measurement is one whole trainer process (MinAtar Breakout, 204,800 agent steps, 16 envs x 128 steps, 4
minibatches, 4 epochs: bench_trainer_ab.py's minatar config) from a git worktree of --commit, timed from start to
exit; the settings alternate within each round, each run after the 1-minute load average fell below --max-load.
Settings: default (the commit's own threads and wait policy), two_passive (--torch-threads 2, PASSIVE), two_active
(--torch-threads 2, OMP_WAIT_POLICY=ACTIVE: threads that spin while they wait, for a machine with nothing else on it).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_trainer_ab import TRAINER_ARGS, checkout

SETTINGS = {"default": ([], None), "two_passive": (["--torch-threads", "2"], "PASSIVE"),
            "two_active": (["--torch-threads", "2"], "ACTIVE")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commit", default="HEAD")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--max-load", type=float, default=1.0)
    ap.add_argument("--work-dir", default="")
    a = ap.parse_args()
    work = Path(a.work_dir or tempfile.mkdtemp(prefix="bench_threads_"))
    work.mkdir(parents=True, exist_ok=True)
    tree = checkout(a.commit, work)
    args = [a for a in TRAINER_ARGS["minatar_default"]]
    times: dict[str, list[float]] = {s: [] for s in a.settings}
    print(f"machine: {os.cpu_count()} cores; {a.commit} ({tree.name}); {a.rounds} round(s) of {', '.join(a.settings)}",
          flush=True)
    for r in range(a.rounds):
        for name in a.settings:
            flags, policy = SETTINGS[name]
            start = time.time()
            while os.getloadavg()[0] >= a.max_load and time.time() - start < 300:
                time.sleep(5)
            load = os.getloadavg()[0]
            env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                                     "OMP_WAIT_POLICY")}
            env.update({"WANDB_MODE": "disabled", "PYTHONPATH": str(tree)}, **({"OMP_WAIT_POLICY": policy}
                                                                              if policy else {}))
            with tempfile.TemporaryDirectory() as cwd:
                t0 = time.perf_counter()
                out = subprocess.run([sys.executable, str(tree / "ppo_pnn_memento.py"), *args, *flags,
                                      "--wandb-mode", "disabled", "--run-name", "bench"], cwd=cwd, env=env,
                                     capture_output=True, text=True)
                wall = time.perf_counter() - t0
            sps = re.findall(r"SPS (\d+)", out.stdout + out.stderr)
            times[name].append(wall)
            print(f"round {r + 1} {name:12s} {wall:6.1f} s, trainer SPS {sps[-1] if sps else '?'}, load before "
                  f"{load:.2f}" + ("" if out.returncode == 0 else f", exit {out.returncode}"), flush=True)
    base = sorted(times[a.settings[0]])[len(times[a.settings[0]]) // 2]
    for name, ts in times.items():
        median = sorted(ts)[len(ts) // 2]
        print(f"{name:12s} median {median:6.1f} s ({', '.join(f'{t:.1f}' for t in ts)}); "
              f"{median / base:.3f}x {a.settings[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
