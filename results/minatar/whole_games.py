"""Whole games from the real start (issue 15.3): base final, the single-column Memento agent and Memento-PNN with
the `score` and the `learned` column selector, same seeds and episodes, from a finished pipeline folder.

    python results/minatar/whole_games.py --pipeline /tmp/exp/si_pipeline --episodes 200

Runs evaluate_memento_buffer.py (and column_selector.py for each Memento-PNN seed) as subprocesses, printing each
command, and writes whole_games_<game>.md / .json beside this file.
"""

import json
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


@dataclass
class Args:
    pipeline: str
    """a finished pipeline.py folder with --contexts 2 --baselines"""
    episodes: int = 200
    """whole games per agent and seed"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """the compared agents' seeds"""
    eval_seed: int = 1
    """the evaluator's seed: the same start states and exploration noise for every agent"""


def run(cmd: list[str], cwd: Path) -> None:
    print(f"$ (cd {cwd} && {shlex.join(cmd)})", flush=True)
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL)


def main(args: Args) -> None:
    folder = Path(args.pipeline).resolve()
    out = folder / "whole_games"
    out.mkdir(exist_ok=True)
    py = sys.executable
    common = ["--num-episodes", str(args.episodes), "--seed", str(args.eval_seed), "--torch-threads", "1",
              "--num-envs", "16"]
    agents = {"base at checkpoint": [], "base final": [], "Memento": [], "Memento-PNN (score)": [],
              "Memento-PNN (learned)": []}
    shares = {"Memento-PNN (score)": [], "Memento-PNN (learned)": []}
    accuracy = []
    pipeline = json.loads((folder / "pipeline.json").read_text())
    base = pipeline["selections"]["c1"]["chosen"]
    jobs = [("base at checkpoint", f"runs/{base}/best.pt", [], "base")]
    for s in args.seeds:
        pnn = f"runs/c2_memento_pnn_s{s}/latest.pt"
        selector = f"whole_games/selector_s{s}.pt"
        if not (folder / selector).exists():
            run([py, str(ROOT / "column_selector.py"), "--checkpoint", pnn, "--output", selector, "--num-envs", "16"],
                folder)
        accuracy.append(float(torch.load(folder / selector, weights_only=True)["provenance"]
                              ["held_out_balanced_accuracy"]))
        jobs += [("base final", f"runs/c2_base_final_s{s}/latest.pt", [], f"base_final_s{s}"),
                 ("Memento", f"runs/c2_memento_s{s}/latest.pt", [], f"memento_s{s}"),
                 ("Memento-PNN (score)", pnn, ["--policy", "score"], f"pnn_score_s{s}"),
                 ("Memento-PNN (learned)", pnn, ["--policy", "learned", "--selector", selector], f"pnn_learned_s{s}")]
    for agent, ckpt, extra, name in jobs:
        output = f"whole_games/{name}.npz"
        summary_path = folder / f"whole_games/{name}.summary.json"
        if not summary_path.exists():
            run([py, str(ROOT / "evaluate_memento_buffer.py"), "--checkpoint", ckpt, *common, *extra,
                 "--output", output], folder)
        summary = json.loads(summary_path.read_text())
        agents[agent].append(summary["score"]["mean"])
        if agent in shares:
            shares[agent].append(summary["column_share"]["of_all_steps"][1])
    game = pipeline["args"]["env_id"].replace("/", "_")
    rows = {a: {"mean": float(np.mean(v)), "std": float(np.std(v)), "per_seed": v} for a, v in agents.items() if v}
    result = {"pipeline": str(folder), "episodes": args.episodes, "eval_seed": args.eval_seed, "seeds": args.seeds,
              "agents": rows, "column_2_share": {a: float(np.mean(v)) for a, v in shares.items()},
              "selector_held_out_accuracy": accuracy}
    (HERE / f"whole_games_{game}.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"| agent ({args.episodes} whole games per seed, evaluator seed {args.eval_seed}) | mean game score "
             f"± std over seeds | per seed | column 2's share of steps |", "|---|---|---|---|"]
    for a, r in rows.items():
        share = f"{np.mean(shares[a]):.2f}" if a in shares else "-"
        lines.append(f"| {a} | {r['mean']:.1f} ± {r['std']:.1f} | {', '.join(f'{x:.1f}' for x in r['per_seed'])} | "
                     f"{share} |")
    (HERE / f"whole_games_{game}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"learned selector held-out balanced accuracy per seed: {', '.join(f'{x:.3f}' for x in accuracy)}")


if __name__ == "__main__":
    main(tyro.cli(Args))
