"""plateau_rule.py — the plateau rule's false-plateau rate on the committed MinAtar bases, before (the adjacent
rule) and after (the patience rule), issue 39 item 6.

    python results/minatar/plateau_rule/plateau_rule.py

writes plateau_rule.md and plateau_rule.json beside it, and each base's replayed checks beside its records
(results/minatar/<game>/replicates/base_s<seed>/plateau_checks.json).

Before: a base's plateau is false when the rule fired (pipeline.json's plateau_steps) and base final, trained on
from the chosen checkpoint, beats the checkpoint on the same 200 whole games (whole_games.json, paired) with a 95%
CI above 0 (stats.paired_difference); "over the bar" also asks the CI's low end to exceed 5% of the checkpoint's mean.

After: the per-game training scores are not committed, only each base's 50-point training curve (the moving
average of the last --score-window-episodes games, logged at 50 updates). Both rules are replayed on windows
rebuilt from it: a window's mean is the mean of the curve points logged inside it. The Welch bound needs a
per-game sd and a game count per window, which the curve lacks; two stated settings:
  - means: sd 0, the bound is the improvement itself (the limit of many games a window, the rule at its most
    permissive: it fires earliest);
  - checkpoint sd: per-game sd = CV x the window's mean and W / L games a window, CV and L (agent steps per game)
    from the checkpoint's 1000 buffer games (buffers/c1_buffer.summary.json; Seaquest base 1, left out, has none and
    borrows base 3's, the nearest score).
"""

from __future__ import annotations

import glob
import json
import shlex
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from reporting import stats  # noqa: E402
from training.plateau import Window, first_plateau, window_checks  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = ROOT / "results" / "minatar"
GAMES = ("breakout", "seaquest")
PATIENCE_WINDOWS = 2  # the trainer's default --plateau-patience-windows
# the trainer's defaults of the flags the replay needs, with their types
TRAINER_FLAGS = {"--plateau-window-steps": (int, 10_000_000), "--plateau-min-improvement": (float, 0.05),
                 "--score-window-episodes": (int, 100), "--plateau-min-games": (int, None)}
BORROWED_CHECKPOINT = {("seaquest", 1): 3}  # a base without a checkpoint -> the base whose checkpoint games it uses


def flag_value(train_args: str, name: str):
    """A trainer flag's value in a pipeline's --train-args, else the trainer's default."""
    words, (kind, default) = shlex.split(train_args), TRAINER_FLAGS[name]
    return kind(words[words.index(name) + 1]) if name in words else default


def curve_windows(steps: list[int], smoothed: list[float], last_step: int, window_steps: int, games: int,
                  cv: float | None) -> list[Window]:
    """The windows (end - W, end] ending at each multiple of W up to last_step, each the mean of the curve points
    logged in it, with `games` games and per-game sd cv x mean (cv None: sd 0, the means only)."""
    steps, smoothed = np.asarray(steps), np.asarray(smoothed, float)
    windows = []
    for end in range(window_steps, last_step + 1, window_steps):
        inside = smoothed[(steps > end - window_steps) & (steps <= end)]
        mean = float(inside.mean()) if len(inside) else None
        variance = None if mean is None else (0.0 if cv is None else (cv * mean) ** 2)
        windows.append(Window(end, games if len(inside) else 0, mean, variance))
    return windows


def replay(windows: list[Window], min_games: int, min_improvement: float) -> dict:
    checks = window_checks(windows, min_games, min_improvement)
    return {"plateau_step": {"adjacent": first_plateau(checks, "adjacent"),
                             "patience": first_plateau(checks, "patience", PATIENCE_WINDOWS)},
            "checks": [asdict(c) for c in checks]}


def base_record(game: str, base_dir: Path) -> dict:
    seed = int(base_dir.name.removeprefix("base_s"))
    pipeline = json.loads((base_dir / "pipeline.json").read_text())
    c1, args = pipeline["selections"]["c1"], pipeline["args"]
    window = flag_value(args["train_args"], "--plateau-window-steps")
    min_improvement = flag_value(args["train_args"], "--plateau-min-improvement")
    min_games = flag_value(args["train_args"], "--plateau-min-games") or flag_value(args["train_args"],
                                                                                      "--score-window-episodes")
    curve = json.loads((RESULTS / game / "replicates" / "curves" / base_dir.name /
                        f"c1_base_s{seed}.json").read_text())
    steps, smoothed = curve["global_step"], curve["charts/smoothed_game_score"]
    sd_from = BORROWED_CHECKPOINT.get((game, seed), seed)
    games_summary = json.loads((base_dir.parent / f"base_s{sd_from}" / "buffers" /
                                "c1_buffer.summary.json").read_text())
    game_steps, cv = games_summary["agent_steps"]["mean"], games_summary["score"]["std"] / games_summary["score"][
        "mean"]
    games = int(window // game_steps)
    fired = c1["plateau_steps"][f"c1_base_s{seed}"]
    record = {"game": game, "seed": seed, "window_steps": window, "min_games": min_games,
              "min_improvement": min_improvement, "budget_steps": args["base_timesteps"], "last_curve_step": steps[-1],
              "plateau_step": fired, "plateau_boundary": None if fired is None else fired // window * window,
              "checkpoint_steps": c1.get("checkpoint_agent_steps"),
              "sd_setting": {"checkpoint_of_base": sd_from, "agent_steps_per_game": game_steps,
                             "games_per_window": games, "cv": cv},
              "replays": {}, "base_final_gain": None}
    for setting, setting_cv in (("means", None), ("checkpoint_sd", cv)):
        windows = curve_windows(steps, smoothed, steps[-1], window, games, setting_cv)
        record["replays"][setting] = {"windows": [asdict(w) for w in windows],
                                      **replay(windows, min_games, min_improvement)}
    whole = base_dir / "whole_games.json"
    if whole.exists():
        agents = json.loads(whole.read_text())["agents"]
        final = np.asarray(agents["base_final"]["seeds"][str(seed)], float)
        checkpoint = np.asarray(agents["base_checkpoint"]["seeds"][str(seed)], float)
        gain = stats.paired_difference(final[None], checkpoint[None])
        record["base_final_gain"] = {"checkpoint_mean": float(checkpoint.mean()), "final_mean": float(final.mean()),
                                     "gain": gain.value, "ci95": [gain.ci_low, gain.ci_high], "games": len(final),
                                     "false_plateau": bool(fired is not None and gain.ci_low > 0),
                                     "false_over_the_bar": bool(fired is not None and gain.ci_low >
                                                                min_improvement * abs(checkpoint.mean()))}
    return record


def base_checks_file(record: dict) -> dict:
    """The replay's checks for one base, as committed beside its records."""
    return {"what": "the plateau rule's checks REPLAYED from the 50-point training curve "
                    "(replicates/curves/base_s<seed>/c1_base_s<seed>.json), not the trainer's own checks (its per-game "
                    "scores are not committed): a window's mean is the mean of the curve points logged in it; "
                    "see results/minatar/plateau_rule/plateau_rule.md",
            "command": "python results/minatar/plateau_rule/plateau_rule.py",
            **{k: record[k] for k in ("game", "seed", "window_steps", "min_games", "min_improvement",
                                      "plateau_step", "sd_setting")},
            "replays": record["replays"]}


def fmt_step(step: int | None, last: int) -> str:
    return f"none by {last / 1e6:.2f}M" if step is None else f"{step / 1e6:.2f}M"


def markdown(records: list[dict]) -> str:
    fired = [r for r in records if r["plateau_step"] is not None]
    false = [r for r in fired if r["base_final_gain"]["false_plateau"]]
    over = [r for r in fired if r["base_final_gain"]["false_over_the_bar"]]

    def names(rs):
        return ", ".join(f"{r['game'].capitalize()} base {r['seed']}" for r in rs) or "none"

    lines = ["# The plateau rule's false plateaus, before and after (issue 39 item 6)", "",
             "`python results/minatar/plateau_rule/plateau_rule.py` (method: its docstring; the rule: plateau.py, "
             "docs/protocol.md).", "",
             "## Before: the adjacent rule as the bases ran it", "",
             "| base | plateau at | checkpoint | checkpoint mean | base final - checkpoint [95% CI], 200 paired games |"
             " false (CI > 0) | false over the 5% bar |", "|---|---|---|---|---|---|---|"]
    for r in records:
        g = r["base_final_gain"]
        cells = ["—", "—", "—", "—"] if g is None else [
            f"{g['checkpoint_mean']:.2f}", f"{g['gain']:+.2f} [{g['ci95'][0]:+.2f}, {g['ci95'][1]:+.2f}] "
                                           f"({g['gain'] / g['checkpoint_mean']:+.1%})",
            "yes" if g["false_plateau"] else "no", "yes" if g["false_over_the_bar"] else "no"]
        ckpt = "—" if r["checkpoint_steps"] is None else f"{r['checkpoint_steps'] / 1e6:.2f}M"
        lines.append(f"| {r['game'].capitalize()} base {r['seed']} | "
                     f"{fmt_step(r['plateau_step'], r['budget_steps'])} | {ckpt} | " + " | ".join(cells) + " |")
    lines += ["", f"False plateaus (CI above 0): **{len(false)} of {len(fired)}** bases that plateaued "
                  f"({names(false)}); over the 5% bar: **{len(over)} of {len(fired)}** ({names(over)}).", "",
              "## After: both rules replayed on the 50-point curves", "",
              "The run stopped where the adjacent rule fired, so the curve ends there: a rule that does not fire "
              "by then would have trained on (where it would have stopped is unknown). 'replay' is where the "
              "replayed adjacent rule fires; it matches the real step when the rebuilt windows are faithful.", "",
              "| base | real plateau | false before | setting | adjacent (replay) | patience (replay) |",
              "|---|---|---|---|---|---|"]
    for r in records:
        for setting, replayed in r["replays"].items():
            p, g = replayed["plateau_step"], r["base_final_gain"]
            false = "—" if g is None else ("over the bar" if g["false_over_the_bar"] else
                                           "CI > 0" if g["false_plateau"] else "no")
            lines.append(f"| {r['game'].capitalize()} base {r['seed']} | "
                         f"{fmt_step(r['plateau_boundary'], r['budget_steps'])} | {false} | {setting} | "
                         f"{fmt_step(p['adjacent'], r['last_curve_step'])} | "
                         f"{fmt_step(p['patience'], r['last_curve_step'])} |")
    for setting in ("means", "checkpoint_sd"):
        adj = [r for r in fired if r["replays"][setting]["plateau_step"]["adjacent"] is not None]
        real = [r for r in adj if r["replays"][setting]["plateau_step"]["adjacent"] == r["plateau_boundary"]]
        pat = [r for r in fired if r["replays"][setting]["plateau_step"]["patience"] is not None]
        pat_false = [r for r in pat if r["base_final_gain"]["false_plateau"]]
        pat_over = [r for r in pat if r["base_final_gain"]["false_over_the_bar"]]
        held = [r for r in fired if r not in pat and not r["base_final_gain"]["false_plateau"]]
        lines += ["", f"**{setting}**: the replayed adjacent rule fires at the real step on {len(real)} of the "
                      f"{len(fired)} bases that plateaued. The patience rule fires by the step the base stopped at "
                      f"on {len(pat)} ({names(pat)}); false among them: **{len(pat_false)} of {len(fired)}** "
                      f"({names(pat_false)}), over the bar **{len(pat_over)} of {len(fired)}** "
                      f"({names(pat_over)}). True plateaus it has not declared by then (training on): "
                      f"{names(held)}."]
    lines += ["", "## What the replay can and cannot say", "",
              "- A rebuilt window's mean is 1-2 points of a 100-game moving average (Seaquest: 50 points over "
              "2.5-8M steps, windows of 250k) or about 8 (Breakout), so it carries the noise of some 100-800 games, "
              "not of every game the trainer's window held: the replay is noisier than the rule was.",
              "- The per-game sd and games per window are not in the curve: 'means' drops the sampling margin (the "
              "rule at its most permissive), 'checkpoint_sd' takes both from the checkpoint's 1000 near-greedy "
              "buffer games (their score and length differ from the training policy's: Seaquest base 3's "
              "checkpoint scores 97 in them, about 60 in training).",
              "- A replay that fires no earlier than the real plateau and on the same bases is the check that the "
              "rebuilt windows are faithful enough; where it is not (see the table) the 'after' is an estimate.",
              "- Gains counted as false here are base final's over the CHOSEN checkpoint (chosen among the "
              "candidates by 100 independent games, often before the plateau step), after 1-4M more steps."]
    return "\n".join(lines) + "\n"


def main() -> None:
    records = [base_record(game, Path(d)) for game in GAMES
               for d in sorted(glob.glob(str(RESULTS / game / "replicates" / "base_s*")))]
    for r in records:
        path = RESULTS / r["game"] / "replicates" / f"base_s{r['seed']}" / "plateau_checks.json"
        path.write_text(json.dumps(base_checks_file(r), indent=1) + "\n")
    summary = [{k: v for k, v in r.items() if k != "replays"} |
               {"replayed_plateau_step": {s: x["plateau_step"] for s, x in r["replays"].items()}} for r in records]
    (HERE / "plateau_rule.json").write_text(json.dumps(summary, indent=1) + "\n")
    (HERE / "plateau_rule.md").write_text(markdown(records))
    print((HERE / "plateau_rule.md").read_text())


if __name__ == "__main__":
    main()
