"""Did a refactor change behaviour? The same small pipeline (K = 3 MinAtar Breakout with --baselines, 2 base seeds,
3 whole games per agent, 256-step budgets) run with two commits in git worktrees, and what they wrote compared: every
checkpoint's tensors (model, Adam, beta, train_state, RNG, env states), every buffer's arrays and per-episode table,
every whole-game score list and column share, every metrics record (timings aside). Left out: the wandb group (the
output folder's name), wandb's random run id, and so the checkpoint files' sha256. One line per file, then a count.

    python benchmarks/compare_protocol.py --commits 891c47b HEAD --work-dir /tmp/cmp
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

p = argparse.ArgumentParser()
p.add_argument("--commits", nargs=2, required=True)
p.add_argument("--work-dir", default="/tmp/cmp")
p.add_argument("--repo", default=str(Path(__file__).resolve().parents[1]))
p.add_argument("--compare-only", action="store_true", help="compare the two folders already there")
a = p.parse_args()
work = Path(a.work_dir); work.mkdir(parents=True, exist_ok=True)
PY = sys.executable
TRAIN = ("--num-envs 4 --num-steps 16 --num-minibatches 2 --update-epochs 1 --score-window-episodes 4 "
         "--save-every-updates 1 --wandb-mode disabled --torch-threads 1")
outs = []
for c in a.commits:
    tree = work / c
    if not tree.exists():
        subprocess.run(["git", "-C", a.repo, "worktree", "add", "--detach", str(tree), c], check=True,
                       capture_output=True)
    out = work / f"out_{c}"
    if a.compare_only:
        outs.append(out)
        continue
    if out.exists():
        subprocess.run(["rm", "-rf", str(out)], check=True)
    t0 = time.time()
    r = subprocess.run([PY, "pipeline.py", "--env-id", "MinAtar/Breakout-v1", "--contexts", "3", "--base-seeds", "1",
                        "2", "--seeds", "1", "--baselines", "--base-timesteps", "256", "--context-timesteps", "256",
                        "--eval-episodes", "4", "--select-episodes", "2", "--whole-games", "3", "--parallel", "1",
                        "--out", str(out), f"--train-args={TRAIN}", "--no-report",
                        "--probe-args=--episodes-per-context 4 --max-steps-per-episode 20 --epochs 50 --num-envs 2",
                        "--eval-args=--num-envs 2 --allow-large-epsilon --epsilon 0.5 --torch-threads 1"],
                       cwd=tree, capture_output=True, text=True,
                       env={**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"})
    print(f"{c}: exit {r.returncode} in {time.time() - t0:.0f} s", flush=True)
    if r.returncode != 0:
        print(r.stdout[-3000:], r.stderr[-3000:]); sys.exit(1)
    outs.append(out)

import numpy as np  # noqa: E402
import torch  # noqa: E402

def tensors_equal(x, y) -> bool:
    if isinstance(x, torch.Tensor):
        return isinstance(y, torch.Tensor) and x.shape == y.shape and torch.equal(x, y)
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(tensors_equal(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return isinstance(y, (list, tuple)) and len(x) == len(y) and all(map(tensors_equal, x, y))
    if isinstance(x, np.ndarray):
        return isinstance(y, np.ndarray) and np.array_equal(x, y)
    return x == y or (isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y))


DROPPED = ("created_at", "checkpoint", "buffer", "source_buffer", "wall_s", "commit", "code", "started_at", "sha256")


def strip_paths(d):  # paths, times and the files' sha256 differ between the two folders
    if isinstance(d, dict):
        return {k: strip_paths(v) for k, v in d.items() if k not in DROPPED}
    if isinstance(d, list):
        return [strip_paths(v) for v in d]
    return "<path>" if isinstance(d, str) and ("/tmp/" in d or "/work/" in d) else d


def same_file(fa: Path, fb: Path) -> bool:
    if fa.suffix == ".pt":
        x, y = (torch.load(f, map_location="cpu", weights_only=False) for f in (fa, fb))
        for ck in (x, y):  # wandb's run id is random
            if isinstance(ck.get("train_state"), dict):
                ck["train_state"].pop("wandb_id", None)
        keys = [k for k in x if k not in ("created_at", "lineage", "args", "provenance")]
        return tensors_equal({k: x[k] for k in keys}, {k: y.get(k) for k in keys})
    if fa.suffix == ".npz":
        x, y = np.load(fa, allow_pickle=False), np.load(fb, allow_pickle=False)
        episodes = [json.loads(str(z["metadata"][()])).get("provenance", {}).get("episodes") for z in (x, y)]
        return (set(x.files) == set(y.files) and all(np.array_equal(x[k], y[k]) for k in x.files if k != "metadata")
                and strip_paths(episodes[0]) == strip_paths(episodes[1]))
    if fa.name == "metrics.jsonl":
        def records(f):
            return [{k: v for k, v in json.loads(line).items()
                     if not any(t in k.lower() for t in ("sps", "time", "seconds", "eta"))}
                    for line in f.read_text().splitlines()]
        return records(fa) == records(fb)
    if fa.suffix == ".json":
        ja, jb = json.loads(fa.read_text()), json.loads(fb.read_text())
        if fa.name.startswith("whole_games"):  # the scores and column shares of A's agents (B may add agents)
            return ({n: (v["seeds"], v.get("column_shares")) for n, v in ja["agents"].items()}
                    == {n: (v["seeds"], v.get("column_shares")) for n, v in jb["agents"].items() if n in ja["agents"]})
        if fa.name == "args.json":  # the wandb group is the folder's name; B's new flags are listed, not compared
            ja.pop("wandb_group", None), jb.pop("wandb_group", None)
            NEW_FLAGS.update(f"{k}={jb[k]!r}" for k in set(jb) - set(ja))
            jb = {k: v for k, v in jb.items() if k in ja}
        return strip_paths(ja) == strip_paths(jb)
    return fa.read_bytes() == fb.read_bytes()


A, B = outs
NEW_FLAGS: set[str] = set()  # trainer flags that only B has (their values in B's runs)
skip = lambda f: not f.is_file() or f.name == "pipeline.json" or "logs" in f.parts or "wandb" in f.parts  # noqa: E731
compared = [f for f in sorted(A.rglob("*")) if not skip(f)]
bad = 0
for fa in compared:
    fb = B / fa.relative_to(A)
    ok = fb.is_file() and same_file(fa, fb)
    bad += not ok
    print(f"{'equal ' if ok else 'DIFFER'} {fa.relative_to(A)}" + ("" if fb.is_file() else " (missing in B)"))
extra = [f.relative_to(B) for f in B.rglob("*") if not skip(f) and not (A / f.relative_to(B)).exists()]
for e in extra:
    print(f"only in B: {e}")
if NEW_FLAGS:
    print(f"flags only in B's args.json (not compared): {', '.join(sorted(NEW_FLAGS))}")
print(f"\n{len(compared)} files compared, {bad} differ, {len(extra)} only in B")
