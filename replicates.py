"""replicates.py — the report of bases as replicates (pipeline.py --replicates): one row per base, paired statistics.

    python replicates.py runs/breakout_replicates                       # writes into the folder
    python replicates.py runs/breakout_replicates --out results/minatar/breakout
    python replicates.py runs/breakout_replicates --context 3           # K = 3: replicates_c3.md/.json/.png

A replicate is one base seed: its run to a plateau, its checkpoint (chosen by independent selection games), its
stage-2 buffer, and every compared agent trained once from them. Every agent of every replicate plays the same
whole games (one whole-game seed, game j from the same start and random stream), so the scores form one
(replicates x games) matrix per agent and the statistics resample replicates and game indices together, the same
indices for every agent (stats.py, shared_games). Reads <folder>/replicates_sweep.json and each replicate's
pipeline.json, whole_games.json (--context 3: whole_games_c3.json, and context 2's Memento-PNN as
memento_pnn_score_c2, the agent one column fewer) and run folders; writes into --out (--context 3: replicates_c3.*):
  replicates.md      the bases (plateau, checkpoint, budget), the agents, the paired differences and the verdict
  replicates.json    every number of the tables, with the commit(s) and seeds they come from
  replicates.png     per agent: mean with its 95% CI and each replicate's mean; the ECDF of the game scores
  curves/<replicate>/<run>.json   each run's training curve in 50 points: score, entropy, KL, the alphas
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from cli.sections import check_numbers
from protocol import preregistration
from protocol.pipeline_plan import whole_games_json
from reporting import stats
from reporting.whole_games_report import draw_means_and_ecdfs, plural

# the whole-game agents in table order, and the controls Memento-PNN (score selector) is compared with
# (an agent that a replicate folder lacks, e.g. the committed results' before it existed, is left out of its report)
AGENTS = ("base_checkpoint", "base_final", "memento", "memento_score", "pnn_normal", "fresh_memento_score",
          "fresh_memento_wide_score", "random_column_pnn_score", "memento_pnn_score", "memento_pnn_learned")
PAIRS = (("memento_pnn_score", "base_final"), ("memento_pnn_score", "memento_score"),
         ("memento_pnn_score", "pnn_normal"), ("memento_pnn_score", "fresh_memento_score"),
         ("memento_pnn_score", "fresh_memento_wide_score"), ("memento_pnn_score", "random_column_pnn_score"),
         ("memento_pnn_score", "base_checkpoint"), ("memento_score", "base_final"), ("memento", "base_final"))
WHAT_IT_TESTS = {"base_final": "more training on the normal game", "memento_score": "the Memento agent, same switch",
                 "pnn_normal": "a new column on the normal game", "fresh_memento_score": "what the laterals buy",
                 "fresh_memento_wide_score": "width: the same trainable capacity without laterals",
                 "random_column_pnn_score": "what the base's learned features transfer",
                 "base_checkpoint": "the checkpoint itself"}
ALPHA = 0.05  # without a pre-registration (or --alpha)


def previous_pnn(context: int) -> str:
    """Context k-1's Memento-PNN in context k's tables: the same chain one column fewer."""
    return f"memento_pnn_score_c{context - 1}"


def agents_of(context: int) -> tuple[str, ...]:
    return AGENTS if context == 2 else (*AGENTS, previous_pnn(context))


def pairs_of(context: int) -> tuple[tuple[str, str], ...]:
    return PAIRS if context == 2 else (*PAIRS, ("memento_pnn_score", previous_pnn(context)))


def output_stem(context: int) -> str:
    return "replicates" if context == 2 else f"replicates_c{context}"
CURVE_POINTS = 50


@dataclass
class Args:
    folder: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FOLDER")]
    """a replicate sweep's folder (pipeline.py --replicates --out FOLDER)"""
    out: Annotated[str | None, tyro.conf.arg(metavar="FOLDER",
                                             help_behavior_hint="(default: the sweep's FOLDER)")] = None
    """where to write the report"""
    bootstrap_resamples: int = stats.NUM_RESAMPLES
    """resamples of every bootstrap CI"""
    bootstrap_seed: int = stats.BOOTSTRAP_SEED
    """seed of the bootstrap"""
    context: int = 2
    """the context whose agents to compare (pipeline.py --contexts K >= this): 2 = Table 4.4, 3 = Table 4.5"""
    preregistration: Annotated[str | None, tyro.conf.arg(
        metavar="FILE", help_behavior_hint="(default: the one FOLDER/replicates_sweep.json records, if any)")] = None
    """the pre-registration (preregistration.py) to report against: its primary contrasts first, Holm over each
    family, every departure from it"""
    alpha: Annotated[float | None, tyro.conf.arg(
        metavar="FLOAT", help_behavior_hint="(default: the pre-registration's, else 0.05)")] = None
    """the level of the verdicts"""


class ReportError(ValueError):
    pass


def read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReportError(f"{path}: not found, expected {what}") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ReportError(f"{path}: not readable JSON ({' '.join(str(e).split())}), expected {what}") from None


# ----- reading the replicates ---------------------------------------------------------------------------------------
def read_replicates(folder: Path, context: int = 2) -> list[dict]:
    """Per replicate (base seed): its folder, status, plateau, checkpoint, budget and context's whole-game scores."""
    sweep = read_json(folder / "replicates_sweep.json", "the record of pipeline.py --replicates")
    if not isinstance(sweep.get("games"), dict) or not sweep["games"]:
        raise ReportError(f"{folder / 'replicates_sweep.json'}: field 'games' is missing or empty, expected one "
                          f"entry per base seed")
    replicates = []
    for seed, entry in sorted(sweep["games"].items(), key=lambda kv: int(kv[0])):
        sub = folder / entry["out"]
        # a replicate still running when the sweep record was written may have no record yet: its row, no data
        started = entry.get("status") == "done" or (sub / "pipeline.json").is_file()
        record = read_json(sub / "pipeline.json", "a pipeline record") if started else {}
        stages = record.get("stages", {})
        c1 = record.get("selections", {}).get("c1", {})
        base = stages.get(f"c1_base_s{seed}", {})
        done = [s for s in stages.values() if s.get("status") == "done"]
        r = {"seed": int(seed), "folder": entry["out"], "status": entry.get("status"),
             "plateau_step": (c1.get("plateau_steps") or {}).get(f"c1_base_s{seed}"),
             "checkpoint": c1.get("checkpoint"), "checkpoint_agent_steps": c1.get("checkpoint_agent_steps"),
             "selection": (c1.get("selected") or {}).get(f"c1_base_s{seed}"), "base_wall_s": base.get("wall_s"),
             "commits": sorted({str(s.get("code", {}).get("commit"))[:12] for s in done}),
             "budget": None, "scores": {}, "shares": {}, "args": record.get("args", {})}
        train = next((s for n, s in stages.items() if n.startswith(f"c{context}_") and s.get("argv")),
                     None)
        if train is not None and "--total-timesteps" in train["argv"]:
            r["budget"] = int(train["argv"][train["argv"].index("--total-timesteps") + 1])
        games = sub / whole_games_json(context)
        if r["status"] == "done" and games.is_file():
            data = read_json(games, "whole-game scores")
            r["whole_game_seed"], r["games_per_seed"] = data.get("eval_seed"), data.get("games_per_seed")
            for agent, a in data["agents"].items():
                r["scores"][agent] = np.asarray(a["seeds"][str(seed)], float)
                if (a.get("column_shares") or {}).get(str(seed)):  # agent steps per column, switching agents only
                    r["shares"][agent] = a["column_shares"][str(seed)]
            before = sub / whole_games_json(context - 1)
            if context >= 3 and before.is_file():
                earlier = read_json(before, "whole-game scores")
                if earlier.get("eval_seed") != data.get("eval_seed"):
                    raise ReportError(f"{before}: field 'eval_seed' is {earlier.get('eval_seed')}, expected "
                                      f"{data.get('eval_seed')} (the games of {games})")
                a = earlier["agents"]["memento_pnn_score"]
                r["scores"][previous_pnn(context)] = np.asarray(a["seeds"][str(seed)], float)
                if (a.get("column_shares") or {}).get(str(seed)):
                    r["shares"][previous_pnn(context)] = a["column_shares"][str(seed)]
                if "base_checkpoint" in earlier["agents"] and "base_checkpoint" not in r["scores"]:  # C, the same
                    r["scores"]["base_checkpoint"] = np.asarray(
                        earlier["agents"]["base_checkpoint"]["seeds"][str(seed)], float)
        replicates.append(r)
    return replicates


def score_matrices(replicates: list[dict], context: int = 2) -> tuple[dict[str, np.ndarray], list[int]]:
    """(replicates x games) per agent, over the replicates that played every agent's games (the same count)."""
    complete = [r for r in replicates if r["scores"]]
    if not complete:
        return {}, []
    agents = [a for a in agents_of(context) if all(a in r["scores"] for r in complete)]
    sizes = {r["scores"][a].size for r in complete for a in agents}
    if len(sizes) != 1:
        raise ReportError(f"whole games: replicates played {sorted(sizes)} games per agent, expected one count "
                          f"(the same whole-game seed and --whole-games in every replicate)")
    seeds = {r.get("whole_game_seed") for r in complete}
    if len(seeds) != 1:
        raise ReportError(f"whole games: the replicates used whole-game seeds {sorted(map(str, seeds))}, expected one "
                          f"(paired games)")
    return {a: np.stack([r["scores"][a] for r in complete]) for a in agents}, [r["seed"] for r in complete]


# ----- statistics ---------------------------------------------------------------------------------------------------
def agent_table(matrices: dict[str, np.ndarray], resamples: int, seed: int, replicates: list[dict]) -> dict:
    table = {}
    for agent, m in matrices.items():
        shares = [r["shares"][agent] for r in replicates if r["scores"] and agent in r["shares"]]
        means = m.mean(1)
        mean = stats.estimate([list(m)], stats.mean, resamples, seed, shared_games=True)
        iqm = stats.estimate([list(m)], stats.iqm, resamples, seed, shared_games=True)
        t = stats.t_interval(means)
        runs = stats.run_iqm(means, resamples, seed)  # rliable's IQM over runs: of the base means, CI over bases
        table[agent] = {"n_replicates": int(m.shape[0]), "games_per_replicate": int(m.shape[1]),
                        "distinct_scores": int(np.unique(m).size),
                        "mean": [mean.value, mean.ci_low, mean.ci_high], "iqm": [iqm.value, iqm.ci_low, iqm.ci_high],
                        "iqm_over_runs": [runs.value, runs.ci_low, runs.ci_high],
                        "t_interval": list(t) if t else None, "replicate_means": means.tolist(),
                        "column_shares": np.mean(shares, axis=0).tolist() if shares else None}
    return table


def contrasts(context: int, prereg: preregistration.Preregistration | None) -> list[tuple[tuple[str, str], str]]:
    """(X, Y) and its family for Holm: the pre-registered primary and secondary contrasts first, every other one
    exploratory; without a pre-registration all of them form one family ("all")."""
    if prereg is None:
        return [(p, "all") for p in pairs_of(context)]
    planned = [(p, "primary") for p in prereg.primary] + [(p, "secondary") for p in prereg.secondary]
    return planned + [(p, "exploratory") for p in pairs_of(context) if p not in {q for q, _ in planned}]


def verdict(n: int, p_holm: float, difference: float, alpha: float, family_size: int = 1) -> str:
    """Higher / lower only when the Holm-adjusted sign-flip p is below alpha; with so few bases that the test can
    never reach alpha (2^(1-n) >= alpha, or Holm's m 2^(1-n) >= alpha in a family of m) or with one base there is
    no verdict over bases, and it says so."""
    if n < 2:
        return f"no verdict over {n} base"
    if stats.sign_flip_min_p(n) >= alpha:
        return f"not testable with {n} bases"
    if family_size * stats.sign_flip_min_p(n) >= alpha:
        return f"not testable with {n} bases in a family of {family_size} (Holm)"
    return ("higher" if difference > 0 else "lower") if p_holm < alpha else "not distinguishable"


def pair_table(matrices: dict[str, np.ndarray], resamples: int, seed: int, context: int = 2,
               prereg: preregistration.Preregistration | None = None, alpha: float = ALPHA) -> dict:
    table = {}
    for (x, y), family in contrasts(context, prereg):
        if x not in matrices or y not in matrices:
            continue
        d = stats.paired_difference(matrices[x], matrices[y], stats.mean, resamples, seed)
        per_base = (matrices[x] - matrices[y]).mean(1)
        t = stats.t_interval(per_base)
        per_game = stats.probability_of_improvement(list(matrices[x]), list(matrices[y]), resamples, seed,
                                                    shared_games=True)
        per_run = stats.run_probability_of_improvement(matrices[x].mean(1), matrices[y].mean(1), resamples, seed)
        paired = stats.paired_probability_of_improvement(matrices[x].mean(1), matrices[y].mean(1), resamples, seed)
        flip = stats.sign_flip_test(per_base, seed)
        low = d.ci_low if t is None else max(d.ci_low, t[1])  # the intervals' rule needs both to agree
        high = d.ci_high if t is None else min(d.ci_high, t[2])
        intervals = ("— (1 base: no t-interval)" if t is None else
                     "higher" if d.ci_low > 0 and t[1] > 0 else "lower" if d.ci_high < 0 and t[2] < 0 else
                     "not distinguishable")
        table[f"{x}_minus_{y}"] = {"x": x, "y": y, "difference": [d.value, d.ci_low, d.ci_high],
                                   "t_interval": list(t) if t else None,
                                   "p_per_game": [per_game.value, per_game.ci_low, per_game.ci_high],
                                   "p_per_run": [per_run.value, per_run.ci_low, per_run.ci_high],
                                   "p_paired_over_bases": [paired.value, paired.ci_low, paired.ci_high],
                                   "sign_flip": dataclasses.asdict(flip), "family": family,
                                   "interval_verdict": intervals, "both_agree": [low, high]}
    for family in dict.fromkeys(p["family"] for p in table.values()):  # Holm within each family
        members = [p for p in table.values() if p["family"] == family]
        for p, adjusted in zip(members, stats.holm([p["sign_flip"]["p_two_sided"] for p in members])):
            p.update({"p_holm": float(adjusted), "family_size": len(members),
                      "verdict": verdict(p["sign_flip"]["n"], float(adjusted), p["sign_flip"]["mean"], alpha,
                                         len(members))})
    return table


# ----- curves -------------------------------------------------------------------------------------------------------
def compact_curve(metrics_path: Path, points: int = CURVE_POINTS) -> dict | None:
    """A run's metrics.jsonl in `points` evenly spaced updates: smoothed score, entropy, KL, beta, the alphas."""
    if not metrics_path.is_file():
        return None
    records = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    records = [r for r in records if "ppo/kl" in r]
    if not records:
        return None
    keep = sorted(set(np.linspace(0, len(records) - 1, min(points, len(records))).round().astype(int).tolist()))
    keys = ["charts/smoothed_game_score", "losses/entropy", "ppo/kl", "ppo/kl_coeff",
            *sorted({k for r in records for k in r if k.startswith("pnn/alpha/")})]
    curve = {"global_step": [records[i]["global_step"] for i in keep]}
    for k in keys:
        curve[k] = [records[i].get(k) for i in keep]
    return curve


def write_curves(folder: Path, out: Path, replicates: list[dict], previous: list[str]) -> list[str]:
    """Each run's compact curve; a replicate without its run folders (a committed results folder) keeps the curves
    an earlier report listed (`previous`), copied into `out` when they are elsewhere: a redraw loses nothing."""
    written = []
    for r in replicates:
        if not (folder / r["folder"] / "runs").is_dir():
            for c in (c for c in previous if c.startswith(f"curves/{r['folder']}/")):
                source = out / c if (out / c).is_file() else folder / c
                if source.is_file() and source != out / c:
                    (out / c).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(source, out / c)
                if (out / c).is_file():
                    written.append(c)
            continue
        for run in sorted((folder / r["folder"] / "runs").glob("*")):
            curve = compact_curve(run / "metrics.jsonl")
            if curve is None:
                continue
            path = out / "curves" / r["folder"] / f"{run.name}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(curve) + "\n")
            written.append(str(path.relative_to(out)))
    return written


# ----- tables and figure --------------------------------------------------------------------------------------------
def ci(v: list[float] | None, digits: int = 2) -> str:
    if v is None:
        return "—"
    return f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]"


def steps(x) -> str:
    return "—" if x is None else f"{int(x):,}"


def markdown(result: dict) -> str:
    reps, agents, pairs = result["replicates"], result["agents"], result["pairs"]
    kept = [r for r in reps if r["status"] == "done"]
    n = len(result["replicate_seeds"])
    context = result.get("context", 2)
    md = [f"# {result['env_id']}: bases as replicates, context {context} ({context} PNN columns)\n",
          f"{len(reps)} base seeds, {len(kept)} plateaued and completed, {n} in the statistics "
          f"({', '.join(map(str, result['replicate_seeds'])) or 'none'}). Commits: {', '.join(result['commits'])}.\n",
          "## The bases\n",
          "| base seed | status | plateau at (agent steps) | checkpoint | its agent steps | selection mean [95% CI] "
          "| compared agents' budget | budget / checkpoint steps |", "|---|---|---|---|---|---|---|---|"]
    for r in reps:
        sel = r["selection"]
        sel_text = f"{sel['mean']:.2f} [{sel['ci95'][0]:.2f}, {sel['ci95'][1]:.2f}]" if sel else "—"
        ratio = (f"{r['budget'] / r['checkpoint_agent_steps']:.2f}x" if r["budget"] and r["checkpoint_agent_steps"]
                 else "—")
        status = r["status"] if r["status"] != "left_out" else "left out: no plateau"
        md.append(f"| {r['seed']} | {status} | {steps(r['plateau_step'])} | {r['checkpoint'] or '—'} | "
                  f"{steps(r['checkpoint_agent_steps'])} | {sel_text} | {steps(r['budget'])} | {ratio} |")
    if context >= 3:
        md.append(f"\nThe budget is per context: each context's runs train it again, so an agent of context {context} "
                  f"has trained {context - 1}x it after the base checkpoint (Memento-PNN's column k and every control "
                  f"alike); memento_pnn_score_c{context - 1} is Memento-PNN with one column fewer, on the same games.")
    if not agents:
        md.append("\nNo replicate has whole games yet.")
        return "\n".join(md + departure_lines(result)) + "\n"
    games = next(iter(agents.values()))["games_per_replicate"]
    md += ["", "## Whole games from the real start\n",
           f"{plural(n, 'replicate')} x {games} games per agent, whole-game seed {result['whole_game_seed']} "
           f"(disjoint from the buffer, selection and probe seeds): every agent and replicate plays the same {games} "
           f"games, so an agent's numbers rest on {games} distinct games and {plural(n, 'base')}. Mean and IQM CIs: the bootstrap that draws "
           f"replicates and game indices together ({result['bootstrap']['resamples']:,} resamples, seed "
           f"{result['bootstrap']['seed']}); t-interval: Student's t over the {n} replicate means (what {n} bases "
           f"support).\n",
           "| agent | replicates | mean [95% CI] | IQM [95% CI] | IQM over runs [95% CI] | t-interval over replicate "
           "means | replicate means | agent steps per column |", "|---|---|---|---|---|---|---|---|"]
    for agent, a in agents.items():
        shares = a["column_shares"]
        share_text = "—" if not shares else ", ".join(f"c{i + 1} {x:.2f}" for i, x in enumerate(shares))
        if shares and max(shares[1:], default=0.0) < 0.01:
            share_text += " (never hands over: plays as column 1)"
        md.append(f"| {agent} | {a['n_replicates']} | {ci(a['mean'])} | {ci(a['iqm'])} | {ci(a['iqm_over_runs'])} | "
                  f"{ci(a['t_interval'])} | "
                  f"{', '.join(f'{m:.2f}' for m in a['replicate_means'])} | {share_text} |")
    md += ["", "IQM: of the pooled games; IQM over runs: rliable's aggregate IQM of the replicate means, its CI from "
           "resampling replicates.", ""]
    return "\n".join(md + pair_sections(result)) + "\n"


FAMILY_TITLES = {"all": "All contrasts, one family", "primary": "Primary contrasts (pre-registered)",
                 "secondary": "Secondary contrasts (pre-registered)",
                 "exploratory": "Exploratory contrasts (not pre-registered)"}


def pair_sections(result: dict) -> list[str]:
    """The paired differences, one table per Holm family (primary first), then the pre-registration's departures."""
    pairs, n, alpha = result["pairs"], len(result["replicate_seeds"]), result["alpha"]
    min_p = stats.sign_flip_min_p(n)
    md = ["## Paired differences\n",
          "X − Y game by game on the same replicates and games. P(X > Y) per game: the chance that a random game "
          "of X scores above a random game of Y (ties 1/2), its CI from the shared resample; per run: rliable's, "
          "over replicate means, its CI from resampling each agent's replicates; over bases: the fraction of bases "
          "where X's mean is above Y's (ties 1/2), its CI from resampling bases. Sign-flip p: the exact paired "
          "sign-flip test of the mean difference over the bases (two-sided); Holm p: Holm-adjusted within the "
          f"contrast's family. Verdict: higher / lower when the Holm p is below alpha {alpha:g}. Intervals: the "
          "earlier rule, higher / lower when the bootstrap CI and the t-interval both exclude 0.\n",
          f"With {plural(n, 'base')} the smallest two-sided sign-flip p is 2^(1-{n}) = {min_p:.4g}"
          + (f", not below alpha {alpha:g}: no contrast can be called higher or lower by the test (not testable)."
             if min_p >= alpha else f"; after Holm over a family of m contrasts the smallest is m x {min_p:.4g}.")]
    if result.get("preregistration") is None:
        md.append(f"No pre-registration: the {len(pairs)} contrasts form one family for Holm (read them as "
                  f"exploratory).")
    else:
        pre = result["preregistration"]
        md += ["", f"Pre-registration: `{pre['path']}` (sha256 {pre['sha256'][:12]}): {pre['test']}, "
                   f"{pre['correction']} within each family, alpha {pre['alpha']:g}; exclusion: {pre['exclusion']}. "
                   f"Expectation: {' '.join(pre['expectation'].split())}"]
    for family in dict.fromkeys(p["family"] for p in pairs.values()):
        members = [p for p in pairs.values() if p["family"] == family]
        md += ["", f"### {FAMILY_TITLES[family]}: Holm over {len(members)}\n",
               "| X − Y | what Y tests | difference [95% CI] | t-interval | P(X > Y) per game | P(X > Y) per run "
               "(rliable) | P(X > Y) over bases | sign-flip p | Holm p | verdict | intervals |",
               "|---|---|---|---|---|---|---|---|---|---|---|"]
        for p in members:
            what = WHAT_IT_TESTS.get(p["y"], "what the newest column adds" if p["y"].startswith("memento_pnn") else "")
            md.append(f"| {p['x']} − {p['y']} | {what} | {ci(p['difference'])} | {ci(p['t_interval'])} | "
                      f"{ci(p['p_per_game'], 3)} | {ci(p['p_per_run'], 3)} | {ci(p['p_paired_over_bases'], 3)} | "
                      f"{p['sign_flip']['p_two_sided']:.4f} | {p['p_holm']:.4f} | {p['verdict']} | "
                      f"{p['interval_verdict']} |")
    return md + departure_lines(result)


def departure_lines(result: dict) -> list[str]:
    if result.get("preregistration") is None:
        return []
    return ["", "## Departures from the pre-registration\n", *([f"- {d}" for d in result["departures"]] or ["None."])]


def plot(path: Path, result: dict, matrices: dict[str, np.ndarray]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = list(result["agents"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 0.5 * len(agents) + 2.5))
    draw_means_and_ecdfs(left, right, [(a, a, result["agents"][a]["mean"], result["agents"][a]["replicate_means"],
                                        matrices[a].ravel()) for a in agents], "replicate")
    left.set_title(f"{result['env_id']}, context {result.get('context', 2)}: {len(result['replicate_seeds'])} bases",
                   fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def find_preregistration(folder: Path, given: str | None) -> preregistration.Preregistration | None:
    """--preregistration, else the file replicates_sweep.json records (its path as recorded, or beside FOLDER)."""
    if given:
        return preregistration.load(given)
    recorded = read_json(folder / "replicates_sweep.json", "the record of pipeline.py --replicates").get(
        "preregistration")
    if not recorded:
        return None
    for path in (Path(recorded["path"]), folder / recorded["path"], folder / Path(recorded["path"]).name):
        if path.is_file():
            return preregistration.load(path)
    raise ReportError(f"{folder / 'replicates_sweep.json'}: field 'preregistration.path' is {recorded['path']}, not "
                      f"found (nor in {folder}): expected the pre-registration file, pass it with --preregistration")


def departures(folder: Path, prereg: preregistration.Preregistration, replicates: list[dict], seeds: list[int],
               matrices: dict, context: int, alpha: float) -> list[str]:
    """preregistration.departures over the sweep's records, and what only the report sees: a planned contrast or
    agent without whole games, a plateaued base outside the statistics, another alpha."""
    sweep = read_json(folder / "replicates_sweep.json", "the record of pipeline.py --replicates")
    records = {r["seed"]: read_json(folder / r["folder"] / "pipeline.json", "a pipeline record") for r in replicates
               if (folder / r["folder"] / "pipeline.json").is_file()}  # a running base may have none yet
    out = preregistration.departures(prereg, sweep, records)
    if matrices:  # with no whole games at all, the markdown says so once
        out += [f"agent {a} has no whole games in every replicate: not reported" for a in prereg.agents
                if a not in matrices]
        planned = contrasts(context, prereg)[:len(prereg.primary) + len(prereg.secondary)]
        out += [f"{family} contrast {x} − {y} is not reported: {', '.join(a for a in (x, y) if a not in matrices)} "
                f"has no whole games" for (x, y), family in planned if x not in matrices or y not in matrices]
        out += [f"seed {r['seed']} is done but not in the statistics" for r in replicates
                if r["status"] == "done" and r["seed"] not in seeds]
    if alpha != prereg.alpha:
        out.append(f"--alpha {alpha:g} differs from the pre-registration's 'analysis.alpha' {prereg.alpha:g}")
    return out


def report(args: Args) -> dict:
    folder = Path(args.folder)
    out = Path(args.out) if args.out else folder
    check_numbers(args, {"bootstrap_resamples": (1, None, True), "bootstrap_seed": (0, None, True)})
    if args.context < 2:
        raise ReportError(f"--context {args.context}: expected >= 2 (context 1 has no compared agents)")
    replicates = read_replicates(folder, args.context)
    prereg = find_preregistration(folder, args.preregistration)
    alpha = args.alpha if args.alpha is not None else prereg.alpha if prereg else ALPHA
    if not 0 < alpha < 1:
        raise ReportError(f"--alpha {alpha}: expected a number in (0, 1)")
    out.mkdir(parents=True, exist_ok=True)
    matrices, seeds = score_matrices(replicates, args.context)
    env_id = next((r["args"].get("env_id") for r in replicates if r["args"]), "?")
    stem = output_stem(args.context)
    previous = out / f"{stem}.json" if (out / f"{stem}.json").is_file() else folder / f"{stem}.json"
    previous_curves = read_json(previous, "an earlier report").get("curves", []) if previous.is_file() else []
    result = {"env_id": env_id, "context": args.context, "replicate_seeds": seeds,
              "whole_game_seed": next((r.get("whole_game_seed") for r in replicates if r["scores"]), None),
              "commits": sorted({c for r in replicates for c in r["commits"]}),
              "bootstrap": {"resamples": args.bootstrap_resamples, "seed": args.bootstrap_seed,
                            "confidence": stats.CONFIDENCE},
              "alpha": alpha, "test": "sign-flip exact paired over bases, Holm within each family",
              "preregistration": None if prereg is None else {
                  k: v for k, v in dataclasses.asdict(prereg).items()},
              "replicates": [{k: v for k, v in r.items() if k not in ("scores", "shares", "args")} for r in replicates],
              "agents": agent_table(matrices, args.bootstrap_resamples, args.bootstrap_seed, replicates),
              "pairs": pair_table(matrices, args.bootstrap_resamples, args.bootstrap_seed, args.context, prereg,
                                  alpha)}
    if prereg is not None:
        result["departures"] = departures(folder, prereg, replicates, seeds, matrices, args.context, alpha)
    result["curves"] = write_curves(folder, out, replicates, previous_curves)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / f"{stem}.md").write_text(markdown(result))
    if matrices:
        plot(out / f"{stem}.png", result, matrices)
    return result


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        result = report(args)
    except (ReportError, preregistration.PreregistrationError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    out = Path(args.out or args.folder)
    print(f"{result['env_id']}, context {args.context}: {plural(len(result['replicate_seeds']), 'replicate')} in the "
          f"statistics; {out / (output_stem(args.context) + '.md')}")
    for p in result["pairs"].values():
        print(f"  {p['x']} - {p['y']}: {ci(p['difference'])} (t {ci(p['t_interval'])}), sign-flip p "
              f"{p['sign_flip']['p_two_sided']:.4f}, Holm ({p['family']}) {p['p_holm']:.4f}: {p['verdict']}")
    for d in result.get("departures", []):
        print(f"  departure: {d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
