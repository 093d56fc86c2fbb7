"""The MinAtar base-agent pilots (one seed per game, the experiment's config): which games plateau within a CPU
budget. Reads runs/<Game>_c1_base_s1/metrics.jsonl, writes <name>.md / .json / .png beside this file (pilots.*).

    python results/minatar/pilot_curves.py --runs-dir runs
    python results/minatar/pilot_curves.py --runs-dir runs --games Asterix Freeway --name plateau_lines
"""

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402

HERE = Path(__file__).resolve().parent
GAMES = ("SpaceInvaders", "Breakout", "Asterix", "Seaquest", "Freeway")


@dataclass
class Args:
    runs_dir: str = "runs"
    """folder holding <Game>_c1_base_s1 run folders"""
    games: tuple[str, ...] = GAMES
    """the games to read, in this order (a game without its run folder is left out)"""
    name: str = "pilots"
    """the outputs' file name: <name>.md / .json / .png beside this file"""


def main(args: Args) -> None:
    rows, fig = [], plt.figure(figsize=(2 * len(args.games), 3.2))
    for i, game in enumerate(args.games):
        path = Path(args.runs_dir) / f"{game}_c1_base_s1" / "metrics.jsonl"
        if not path.exists():
            continue
        records = [json.loads(line) for line in path.read_text().splitlines()]
        updates = [r for r in records if "charts/smoothed_game_score" in r]
        best = max(updates, key=lambda r: r["charts/smoothed_game_score"])
        plateau = next((r["plateau/plateau_step"] for r in records if "plateau/plateau_step" in r), None)
        rows.append({"game": game, "agent_steps": updates[-1]["global_step"],
                     "best_smoothed_score": round(best["charts/smoothed_game_score"], 2),
                     "best_step": best["global_step"], "plateau_step": plateau,
                     "final_smoothed_score": round(updates[-1]["charts/smoothed_game_score"], 2)})
        ax = fig.add_subplot(1, len(args.games), i + 1)
        ax.plot([r["global_step"] / 1e6 for r in updates], [r["charts/smoothed_game_score"] for r in updates], lw=1)
        if plateau:
            ax.axvline(plateau / 1e6, color="red", ls="--", lw=0.8)
        ax.set_title(game, fontsize=9)
        ax.set_xlabel("agent steps (M)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.axes[0].set_ylabel("game score (100-ep mean)", fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / f"{args.name}.png", dpi=110)
    (HERE / f"{args.name}.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = ["| game | agent steps run | best smoothed score (step) | plateau detected at | final smoothed score |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['game']} | {r['agent_steps']:,} | {r['best_smoothed_score']} ({r['best_step']:,}) | "
                     f"{'-' if r['plateau_step'] is None else format(r['plateau_step'], ',')} | "
                     f"{r['final_smoothed_score']} |")
    (HERE / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Args))
