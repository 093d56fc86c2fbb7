"""Do the defaults keep their speed on a shared machine? (issue 40) Each workload runs with its default flags and
with one torch thread (the yardstick) beside a background load that this script starts and stops itself: N busy
processes (`while True: pass`), N in --loads. Prints, per workload, load and setting, the wall time, the CPU-seconds
of the workload's process tree (getrusage of its children, the load excluded) and the agent steps/s, then the two
bounds of the issue: CPU-seconds <= 1.3x the same run idle, wall <= 1.5x the one-thread run under the same load.

    python benchmarks/bench_under_load.py                                   # all workloads, loads 0 1 2 4
    python benchmarks/bench_under_load.py --workloads minatar_trainer --loads 0 2 4 --out /tmp/bench.json

Workloads: minatar_trainer (MinAtar Breakout, 16 envs x 128 steps, 4 minibatches, 4 epochs, 20,480 agent steps),
atari_trainer (Breakout at the thesis config, Table 4.1: 50 envs x 100 steps, 10 minibatches, 15 epochs, one update
of 5,000 agent steps), evaluator (100 MinAtar Breakout episodes of the minatar_trainer's checkpoint), quickstart
(README.md's Command 1 with 4x smaller budgets). Nothing else should run on the machine.
"""
import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
MINATAR = ["--env-id", "MinAtar/Breakout-v1", "--num-envs", "16", "--num-steps", "128", "--num-minibatches", "4",
           "--update-epochs", "4", "--learning-rate", "2.5e-4", "--score-window-episodes", "20"]


def workload(name: str, work: Path, one_thread: bool) -> tuple[list[str], int | None]:
    """The command of a workload (cwd = work) and the agent steps it plays (None: not one number)."""
    threads = ["--torch-threads", "1"] if one_thread else []
    if name == "minatar_trainer":
        return [PY, str(ROOT / "ppo_pnn_memento.py"), *MINATAR, "--total-timesteps", "20480", "--wandb-mode",
                "disabled", "--run-name", f"m{time.time_ns()}", *threads], 20480
    if name == "atari_trainer":
        return [PY, str(ROOT / "ppo_pnn_memento.py"), "--env-id", "BreakoutNoFrameskip-v4", "--total-timesteps",
                "5000", "--wandb-mode", "disabled", "--run-name", f"a{time.time_ns()}", *threads], 5000
    if name == "evaluator":
        return [PY, str(ROOT / "evaluate_memento_buffer.py"), "--checkpoint", str(work / "runs/ref/latest.pt"),
                "--num-episodes", "100", "--seed", "7", "--output", str(work / f"e{time.time_ns()}.npz"),
                "--progress-interval-s", "1000", *threads], None
    if name == "quickstart":
        train = " ".join([*MINATAR[2:], *threads])
        return [PY, str(ROOT / "pipeline.py"), "--env-id", "MinAtar/Breakout-v1", "--contexts", "2", "--baselines",
                "--base-timesteps", "25000", "--context-timesteps", "12500", "--eval-episodes", "25",
                "--select-episodes", "5", "--whole-games", "12", "--out", str(work / f"q{time.time_ns()}"),
                "--probe-args=--episodes-per-context 8", f"--train-args={train}",
                *([f"--eval-args=--torch-threads 1"] if one_thread else [])], None
    raise SystemExit(f"error: --workloads {name}: expected minatar_trainer, atari_trainer, evaluator or quickstart")


def run(cmd: list[str], cwd: Path) -> tuple[float, float, int]:
    """Wall seconds, CPU-seconds of the process tree (user + system of every waited-for descendant), exit code."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}  # the defaults
    env["WANDB_MODE"] = "disabled"
    t0 = time.perf_counter()
    result = subprocess.run(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        print(result.stderr[-2000:], file=sys.stderr)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), result.returncode


def start_load(n: int) -> list[subprocess.Popen]:
    # each busy process in a session of its own, as another user's job would be: with the kernel's autogroup
    # scheduling (sched_autogroup_enabled=1) the CPU is shared between sessions first, and the pipeline's stages run
    # in sessions of their own, so a load in this script's session would compete with them as one job (issue 40)
    return [subprocess.Popen([PY, "-c", "while True: pass"], start_new_session=True) for _ in range(n)]


def stop_load(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workloads", nargs="+", default=["minatar_trainer", "atari_trainer", "evaluator", "quickstart"])
    ap.add_argument("--loads", nargs="+", type=int, default=[0, 1, 2, 4])
    ap.add_argument("--out", default=None, help="also write the rows as JSON here")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_load_"))
    rows = []
    try:
        if "evaluator" in a.workloads:  # a small MinAtar checkpoint for the evaluator to play
            subprocess.run([PY, str(ROOT / "ppo_pnn_memento.py"), *MINATAR, "--total-timesteps", "4096",
                            "--wandb-mode", "disabled", "--run-name", "ref", "--torch-threads", "1"],
                           cwd=work, check=True, stdout=subprocess.DEVNULL)
        print(f"{'workload':16s} {'load':>4s} {'setting':>10s} {'wall s':>8s} {'CPU s':>8s} {'steps/s':>8s}", flush=True)
        for name in a.workloads:
            for load in a.loads:
                for one_thread in (False, True):
                    cmd, steps = workload(name, work, one_thread)
                    procs = start_load(load)
                    try:
                        time.sleep(0.5 if load else 0)  # the busy processes are spinning before the run starts
                        wall, cpu, code = run(cmd, work)
                    finally:
                        stop_load(procs)
                    row = {"workload": name, "load": load, "setting": "1 thread" if one_thread else "default",
                           "wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "exit": code,
                           "agent_steps_per_s": round(steps / wall) if steps else None}
                    rows.append(row)
                    sps = f"{row['agent_steps_per_s']:,}" if steps else "—"
                    print(f"{name:16s} {load:4d} {row['setting']:>10s} {wall:8.1f} {cpu:8.1f} {sps:>8s}"
                          + ("" if code == 0 else f"  (exit {code})"), flush=True)
        print("\nbounds (default flags): CPU-seconds <= 1.3x idle default; wall <= 1.5x one thread, same load")
        for r in rows:
            if r["setting"] != "default" or r["load"] == 0:
                continue
            idle = next((x for x in rows if x["workload"] == r["workload"] and x["load"] == 0
                         and x["setting"] == "default"), None)
            yard = next(x for x in rows if x["workload"] == r["workload"] and x["load"] == r["load"]
                        and x["setting"] == "1 thread")
            cpu_ratio = r["cpu_s"] / idle["cpu_s"] if idle else float("nan")
            wall_ratio = r["wall_s"] / yard["wall_s"]
            ok = cpu_ratio <= 1.3 and wall_ratio <= 1.5
            print(f"  {r['workload']:16s} load {r['load']}: CPU {cpu_ratio:.2f}x idle, wall {wall_ratio:.2f}x one "
                  f"thread -> {'within' if ok else 'OUTSIDE'}")
        if a.out:
            Path(a.out).write_text(json.dumps({"rows": rows, "cpus": os.cpu_count(),
                                               "date": time.strftime("%Y-%m-%d %H:%M")}, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
