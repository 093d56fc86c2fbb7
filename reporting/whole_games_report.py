"""reporting/whole_games_report.py — report.py's whole-game part: whole_games.json (pipeline.py) read and checked
field by field, each agent's mean and IQM with CIs that resample seeds and game indices together, the paired
differences and P(X > Y) of Memento-PNN against its controls, and whole_games.md, headline.json and whole_games.png
from them. Also the number and name formats report.py shares.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from memento_env import atomic_write
from reporting import stats


class WholeGamesError(ValueError):
    pass


# whole_games.json (written by pipeline.py): the agents, in table order, and what each is (one legend line); each
# plays its final checkpoint (latest.pt), base_checkpoint the start checkpoint
WHOLE_GAME_AGENTS = {
    "base_checkpoint": "the base checkpoint chosen by the selection games, where the others start (1 column)",
    "base_final": "the base column trained on for the context budget on the normal game",
    "memento": "the single column trained on for the context budget on the Memento env",
    "memento_score": "the score selector over the base checkpoint's column and the Memento agent's column",
    "pnn_normal": "a new PNN column (laterals to the base) trained on the normal game for the same budget",
    "memento_pnn_score": "Memento-PNN, column k+1 once the game score reaches context k's boundary (score selector)",
    "memento_pnn_learned": "Memento-PNN, the column picked by the learned probe on the columns' features",
    "fresh_memento_score": "the score selector over the base checkpoint's column and a fresh network (no laterals) "
                           "trained on the same Memento env for the same budget: what the laterals buy",
    "fresh_memento_wide_score": "the same with the fresh network widened to Memento-PNN's trainable weights (its "
                                "last hidden layer): what width alone buys",
    "random_column_pnn_score": "Memento-PNN over an untrained column: the base's column until the switch, then a new "
                               "column trained reading the base column at its initialisation: the gap to "
                               "memento_pnn_score is what the base's learned features transfer",
}
IMPROVEMENT_PAIRS = (("memento_pnn_score", "base_final"), ("memento_pnn_score", "memento_score"),
                     ("memento_pnn_score", "pnn_normal"), ("memento_pnn_score", "fresh_memento_score"),
                     ("memento_pnn_score", "fresh_memento_wide_score"), ("memento_pnn_score", "random_column_pnn_score"))


def game_name(env_id: str) -> str:
    if env_id.startswith("MinAtar/"):
        return f"{env_id.split('/')[1].rsplit('-', 1)[0]} (MinAtar)"
    return env_id.replace("NoFrameskip-v4", "")


def fmt(x: float | None) -> str:
    if x is None or math.isnan(x):
        return "—"
    digits = 1 if abs(x) >= 10 else 2  # the thesis's one decimal; small (MinAtar) scores need two
    return f"{x:,.{digits}f}".replace(",", " ")


def plural(n: int, word: str, plural_word: str | None = None) -> str:
    return f"{n} {word if n == 1 else plural_word or word + 's'}"


def write_atomic(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def read_whole_games(path: Path) -> dict:
    """whole_games.json (pipeline.py), checked field by field: one-line errors naming the file and the field."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise WholeGamesError(f"{path}: not readable JSON ({' '.join(str(e).split())})")

    def bad(where: str, expected: str):
        raise WholeGamesError(f"{path}: field '{where}' {expected}")

    if not isinstance(data, dict):
        bad("(top level)", "is not an object, expected {env_id, agents, ...}")
    if not isinstance(data.get("env_id"), str):
        bad("env_id", f"is {data.get('env_id')!r}, expected a game id string")
    agents = data.get("agents")
    if not isinstance(agents, dict) or not agents:
        bad("agents", "is missing or empty, expected {agent: {seeds: {seed: [score per game]}}}")
    for name, agent in agents.items():
        if name not in WHOLE_GAME_AGENTS:
            bad(f"agents.{name}", f"is not a known agent, expected one of {', '.join(WHOLE_GAME_AGENTS)}")
        seeds = agent.get("seeds") if isinstance(agent, dict) else None
        if not isinstance(seeds, dict) or not seeds:
            bad(f"agents.{name}.seeds", "is missing or empty, expected {seed: [score per game, ...]}")
        for seed, scores in seeds.items():
            if not re.fullmatch(r"-?\d+", str(seed)):
                bad(f"agents.{name}.seeds.{seed}", "has a key that is not an integer seed")
            if (not isinstance(scores, list) or not scores
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                               for x in scores)):
                bad(f"agents.{name}.seeds.{seed}", "is not a non-empty list of finite scores")
        shares = agent.get("column_shares")
        if shares is not None:
            if not isinstance(shares, dict) or not all(
                    isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v) for v in shares.values()):
                bad(f"agents.{name}.column_shares", "is not {seed: [share of each column, ...]}")
            if len({len(v) for v in shares.values()}) > 1:
                bad(f"agents.{name}.column_shares", "lists different numbers of columns for different seeds")
    return data


def whole_game_headline(data: dict, resamples: int, seed: int) -> dict:
    """Per agent: n seeds and games, mean and IQM of the per-game scores with their 95% stratified bootstrap CIs,
    std over seed means (ddof 1), column shares; the probabilities of improvement of IMPROVEMENT_PAIRS."""
    runs = {name: [np.asarray(v, float) for _, v in sorted(a["seeds"].items(), key=lambda kv: int(kv[0]))]
            for name, a in data["agents"].items()}
    agents = {}
    for name in WHOLE_GAME_AGENTS:
        if name not in data["agents"]:
            continue
        a, r = data["agents"][name], runs[name]
        seed_means = {s: float(np.mean(v)) for s, v in sorted(a["seeds"].items(), key=lambda kv: int(kv[0]))}
        entry = {"n_seeds": len(r), "n_games": int(sum(x.size for x in r))}
        for stat_name, statistic in (("mean", stats.mean), ("iqm", stats.iqm)):
            # every seed played the same games (one whole-game seed, games keyed by index): resampled together
            e = stats.estimate([r], statistic, resamples, seed, shared_games=len({x.size for x in r}) == 1)
            entry[stat_name] = {"value": e.value, "ci95": [e.ci_low, e.ci_high]}
        entry["std_over_seed_means"] = stats.std_ddof1(list(seed_means.values()))
        entry["seed_means"] = seed_means
        shares = a.get("column_shares")
        if shares:
            matrix = np.array(list(shares.values()), float)
            entry["column_shares"] = {"mean": matrix.mean(0).tolist(), "n_seeds": len(matrix)}
        else:
            entry["column_shares"] = None
        entry["checkpoints"] = a.get("checkpoints")
        agents[name] = entry
    expected = data.get("games_per_seed")
    notes = [f"agents.{name}.seeds.{s}: {len(v)} games, the file's games_per_seed is {expected}"
             for name, a in data["agents"].items() for s, v in a["seeds"].items()
             if isinstance(expected, int) and len(v) != expected]
    improvements = {}
    for x, y in IMPROVEMENT_PAIRS:
        if x in runs and y in runs:
            shared = len({v.size for v in [*runs[x], *runs[y]]}) == 1  # the same games for both agents
            e = stats.probability_of_improvement(runs[x], runs[y], resamples, seed, shared_games=shared)
            improvements[f"{x}_over_{y}"] = {"x": x, "y": y, "value": e.value, "ci95": [e.ci_low, e.ci_high],
                                             "n_seeds_x": len(runs[x]), "n_games_x": agents[x]["n_games"],
                                             "n_seeds_y": len(runs[y]), "n_games_y": agents[y]["n_games"]}
        else:
            improvements[f"{x}_over_{y}"] = None
    differences = {}
    for x, y in IMPROVEMENT_PAIRS:  # game by game, on the seeds both agents have (they play the same games)
        seeds = sorted(set(data["agents"].get(x, {}).get("seeds", {})) & set(data["agents"].get(y, {}).get("seeds", {})),
                       key=int)
        xs = [np.asarray(data["agents"][x]["seeds"][k], float) for k in seeds]
        ys = [np.asarray(data["agents"][y]["seeds"][k], float) for k in seeds]
        if not seeds or len({v.size for v in xs + ys}) != 1:
            differences[f"{x}_minus_{y}"] = None
            continue
        d = stats.paired_difference(xs, ys, stats.mean, resamples, seed)
        differences[f"{x}_minus_{y}"] = {"x": x, "y": y, "value": d.value, "ci95": [d.ci_low, d.ci_high],
                                         "n_seeds": len(seeds), "n_games": d.n_games}
    return {key: data.get(key) for key in ("env_id", "eval_seed", "buffer_seeds", "select_seed", "probe_game_seeds",
                                           "games_per_seed", "base_checkpoint", "commit", "dirty")} | {"agents": agents, "probability_of_improvement": improvements,
                                                        "paired_differences": differences, "notes": notes}


def fmt_ci(entry: dict) -> str:
    low, high = entry["ci95"]
    return f"{fmt(entry['value'])} [{fmt(low)}, {fmt(high)}]"


def seeds_sentence(items: list[tuple[str, Path, dict]]) -> str:
    """What the table's CIs rest on, from its own n: games only (one seed), or seeds from one base checkpoint."""
    most = max(a["n_seeds"] for _, _, h in items for a in h["agents"].values())
    if most == 1:
        return ("One training seed per agent: the CIs resample its games only; training, base and buffer variance "
                "are in none of them (replicates.py reports bases as replicates).")
    return (f"Up to {most} training seeds from one base checkpoint: base training and buffer variance are in none of "
            f"these CIs (replicates.py reports bases as replicates).")


def whole_games_md(items: list[tuple[str, Path, dict]], resamples: int, seed: int) -> str:
    present = {name for _, _, h in items for name in h["agents"]}  # the legend names the agents the files have
    legend = "; ".join(f"**{name}**: {what}" for name, what in WHOLE_GAME_AGENTS.items() if name in present)
    md = ["# Whole games from the real start\n", f"Agents: {legend}.\n",
          f"Per-game scores of every agent and seed; every seed and agent plays the same games (one whole-game "
          f"seed, game j from the same start and stream), so the 95% CIs resample seeds and game indices together "
          f"(one set of game indices for all seeds and, in P(X > Y), both agents; percentiles), {resamples:,} "
          f"resamples, bootstrap seed {seed}. {seeds_sentence(items)} IQM = the interquartile (25% trimmed) mean of "
          f"the games. P(X > Y) = the probability that a random game of X scores more than a random game of Y "
          f"(ties count 1/2), per game, not rliable's per run.\n"]
    for label, path, h in items:
        commit = h.get("commit")
        state = "" if h.get("dirty") is None else (" (dirty tree)" if h["dirty"] else " (clean tree)")
        md.append(f"## {label}: {game_name(h['env_id'])}\n")
        base = f", base checkpoint {h['base_checkpoint']}" if h.get("base_checkpoint") else ""
        md.append(f"{path}: evaluator seed {h.get('eval_seed')}, {h.get('games_per_seed')} games per agent and seed, "
                  f"buffer seeds {h.get('buffer_seeds')}{base}, commit {commit[:12] if commit else '?'}{state}.\n")
        md.append("| agent | seeds (n) | games (n) | mean [95% CI] | IQM [95% CI] | std over seed means (n) | "
                  "seed means | column shares (mean over seeds, n) |")
        md.append("|---|---|---|---|---|---|---|---|")
        for name, a in h["agents"].items():
            std = a["std_over_seed_means"]
            shares = a["column_shares"]
            share_text = ("—" if not shares else ", ".join(f"c{i + 1} {x:.2f}" for i, x in enumerate(shares["mean"]))
                          + f" (n={shares['n_seeds']})")
            if shares and max(shares["mean"][1:], default=0.0) < 0.01:  # the selector never switched
                share_text += ": never hands over, plays as column 1 (the base checkpoint)"
            md.append(f"| {name} | {a['n_seeds']} | {a['n_games']} | {fmt_ci(a['mean'])} | {fmt_ci(a['iqm'])} | "
                      f"{fmt(std) if std is not None else '—'} (n={a['n_seeds']}) | "
                      f"{', '.join(fmt(m) for m in a['seed_means'].values())} | {share_text} |")
        md.append("\n| probability of improvement | P(X > Y) [95% CI] | games (n) X / Y | seeds (n) X / Y |")
        md.append("|---|---|---|---|")
        for key, p in h["probability_of_improvement"].items():
            x, y = key.split("_over_")
            if p is None:  # an agent the file does not have (an earlier pipeline, or a subset of --controls)
                continue
            md.append(f"| {x} over {y} | {p['value']:.3f} [{p['ci95'][0]:.3f}, {p['ci95'][1]:.3f}] | "
                      f"{p['n_games_x']} / {p['n_games_y']} | {p['n_seeds_x']} / {p['n_seeds_y']} |")
        md += ["", *(f"- note: {n}" for n in h["notes"])] + ([""] if h["notes"] else [])
    return "\n".join(md)


def draw_means_and_ecdfs(left, right, rows: list[tuple], unit: str) -> None:
    """rows: (name, tick label, [mean, low, high], the unit means, every game score), the first drawn on top. Left:
    each mean with its 95% CI, red ticks at its units' means (seeds or bases); right: the ECDF of its game scores
    (a handful of integer scores stays readable, unlike a box)."""
    import matplotlib.pyplot as plt

    colours, dashes = plt.get_cmap("tab10"), ("-", "--", "-.", ":")
    for i, (name, _, mean, units, scores) in enumerate(rows):
        y = len(rows) - 1 - i
        left.errorbar(mean[0], y, xerr=[[mean[0] - mean[1]], [mean[2] - mean[0]]], fmt="o", color="black", capsize=4)
        left.plot(units, [y] * len(units), "|", color="tab:red", ms=12)
        ordered = np.sort(np.asarray(scores, float))
        ours = name == "memento_pnn_score"  # the agent under test stands out among up to ten curves
        right.step(ordered, np.arange(1, ordered.size + 1) / ordered.size, where="post", label=name,
                   color=colours(i % 10), ls=dashes[i % len(dashes)], lw=2.2 if ours else 1.1, alpha=1 if ours else 0.8)
    left.set_yticks(range(len(rows)), [r[1] for r in rows][::-1])
    left.set_xlabel(f"mean game score (95% CI; red ticks: {unit} means)")
    left.grid(alpha=0.3, axis="x")
    right.set_xlabel("game score")
    right.set_ylabel("fraction of games <= score")
    right.set_title(f"ECDF of the games ({unit}s pooled)", fontsize=10)
    right.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)  # beside, not over, them


def plot_whole_games(path: Path, items: list[tuple[str, dict, dict]]) -> None:
    """Per source a row of two panels (draw_means_and_ecdfs): each agent's mean game score with its 95% CI, the
    table's numbers, and the ECDF of its game scores."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height = 1.6 + 0.45 * max(len(h["agents"]) for _, _, h in items)
    fig, axes = plt.subplots(len(items), 2, figsize=(15, height * len(items)), squeeze=False)
    for (left, right), (label, data, h) in zip(axes, items):
        rows = []
        for n, a in h["agents"].items():
            m = a["mean"]
            scores = np.concatenate([np.asarray(v, float) for v in data["agents"][n]["seeds"].values()])
            rows.append((n, f"{n} ({a['n_games']} games, {plural(a['n_seeds'], 'seed')})",
                         [m["value"], *m["ci95"]], list(a["seed_means"].values()), scores))
        draw_means_and_ecdfs(left, right, rows, "seed")
        left.set_title(f"{label}: {game_name(h['env_id'])}, whole games", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_whole_games(out: Path, items: list[tuple[str, Path, dict]], resamples: int, seed: int) -> list[str]:
    """whole_games.md, headline.json and whole_games.png of the (label, file, data) whole-game inputs (atomic)."""
    heads = [(label, path, data, whole_game_headline(data, resamples, seed)) for label, path, data in items]
    write_atomic(out / "whole_games.md", whole_games_md([(lb, p, h) for lb, p, _, h in heads], resamples, seed))
    headline = {"bootstrap": {"resamples": resamples, "seed": seed, "confidence": stats.CONFIDENCE,
                              "scheme": "percentile bootstrap over seeds and game indices together (every seed "
                                        "plays the same games: shared_games)"},
                "legend": WHOLE_GAME_AGENTS,
                "sources": [{"label": lb, "file": str(p)} | h for lb, p, _, h in heads]}
    write_atomic(out / "headline.json", json.dumps(headline, indent=2) + "\n")
    plot_whole_games(out / "whole_games.png", [(lb, d, h) for lb, _, d, h in heads])
    return ["whole_games.md", "headline.json", "whole_games.png"]
