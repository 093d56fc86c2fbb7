"""protocol/select_checkpoint.py — which checkpoint of a training run goes on (stage 1's "the checkpoint at the
peak", Sec. 3.3.1), chosen by an independent evaluation instead of the maximum of a noisy training curve.

    python -m protocol.select_checkpoint --run runs/c1_base_s1 --episodes 100 --seed 100 --output selections/c1_base_s1.json

The candidates are the run's best.pt (the earliest maximum of its moving-average training score), its latest.pt
and every checkpoint the trainer kept in candidates/ (one per plateau window), one per global step. Each is
played for --episodes full games with epsilon-greedy actions (the evaluator's, each game its own random stream
from (--seed, game)), and the candidate with the highest mean game score is chosen (ties: the earlier step). The
output JSON holds every candidate's scores, mean, IQM and 95% bootstrap CI (stats.py), and the choice. The
chosen candidate's mean is the maximum over candidates, so it is optimistic (the winner's curse): report the
chosen checkpoint's score from games of another seed (the pipeline's whole-game stage does).
"""

from __future__ import annotations

import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

if not __package__:  # run by path (as pipeline.py's stage commands do): import the project from its root
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import tyro

from cli.sections import check_numbers
import evaluate_memento_buffer as evaluator
from memento_env import atomic_write, sha256_file
from pnn import load_checkpoint
from reporting import stats


@dataclass
class Args:
    run: str
    """a training run folder (runs/<run>) with best.pt, latest.pt and candidates/*.pt"""
    output: str
    """where to write the selection (.json)"""
    episodes: int = 100
    """full games per candidate"""
    seed: int = 100
    """seed of the games (keep it disjoint from the stage-2 and the whole-game seeds)"""
    epsilon: float = 0.001
    """epsilon-greedy, as stage 2 (Sec. 3.3.1: < 0.002)"""
    num_envs: int = 16
    """games played in parallel"""
    torch_threads: int = 1
    """torch intra-op threads for inference"""


def candidates(run: Path) -> list[Path]:
    """best.pt, latest.pt and candidates/*.pt of a run, one per global step (the earliest file name wins)."""
    paths = [run / "best.pt", run / "latest.pt", *sorted((run / "candidates").glob("*.pt"))]
    by_step: dict[int, Path] = {}
    for path in paths:
        if path.is_file():
            by_step.setdefault(int(load_checkpoint(path).get("global_step") or 0), path)
    if not by_step:
        raise evaluator.EvaluatorError(f"--run {run}: no best.pt, latest.pt or candidates/*.pt, expected a "
                                       f"training run folder")
    return [by_step[s] for s in sorted(by_step)]


def select(args: Args) -> dict:
    run = Path(args.run)
    found = candidates(run)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:  # the evaluator wants an output path; nothing is written there
        for i, path in enumerate(found):
            setup = evaluator.prepare(evaluator.Args(
                checkpoint=str(path), output=str(Path(tmp) / "unused.npz"), num_episodes=args.episodes,
                epsilon=args.epsilon, seed=args.seed, num_envs=args.num_envs, env_groups=1,
                torch_threads=args.torch_threads))
            results, loop = evaluator.evaluate(setup, progress=False)
            if loop.interrupted:
                raise KeyboardInterrupt
            scores = [r.score for r in results]
            est, iqm = stats.estimate([[scores]], stats.mean), stats.estimate([[scores]], stats.iqm)
            rows.append({"path": str(path), "sha256": sha256_file(path),
                         "global_step": int(load_checkpoint(path).get("global_step") or 0), "n_games": len(scores),
                         "mean": est.value, "ci95": [est.ci_low, est.ci_high], "iqm": iqm.value,
                         "iqm_ci95": [iqm.ci_low, iqm.ci_high], "scores": scores})
            print(f"[{i + 1}/{len(found)}] {path}: step {rows[-1]['global_step']:,}, mean {est.value:.2f} "
                  f"[{est.ci_low:.2f}, {est.ci_high:.2f}] over {len(scores)} games", flush=True)
    chosen = max(rows, key=lambda r: (r["mean"], -r["global_step"]))
    selection = {"run": str(run), "seed": args.seed, "episodes": args.episodes, "epsilon": args.epsilon,
                 "rule": f"highest mean game score over {args.episodes} independent epsilon-greedy games "
                         f"(ties: the earlier step)", "candidates": rows, "chosen": chosen["path"],
                 "chosen_mean": chosen["mean"], "chosen_ci95": chosen["ci95"]}
    atomic_write(args.output, lambda f: f.write((json.dumps(selection, indent=1) + "\n").encode()))
    print(f"chosen: {chosen['path']} (step {chosen['global_step']:,}, mean {chosen['mean']:.2f} over "
          f"{chosen['n_games']} games; optimistic as the max of {len(rows)}) -> {args.output}", flush=True)
    return selection


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    check_numbers(args, {"episodes": (1, None, True), "seed": (0, None, True), "epsilon": (0, 1, True),
                         "num_envs": (1, None, True), "torch_threads": (0, None, True)})
    try:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        select(args)
    except KeyboardInterrupt:
        print("interrupted: nothing written", file=sys.stderr)
        return 130
    except ValueError as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
