"""report.py — Table 4.4, Table 4.5 and the training curves of Fig. 4.3/4.4 from run folders.

    python report.py runs/asterix_pipeline                  # a pipeline.py folder: writes the report into it
    python report.py runs/a_c1 runs/a_c2 runs/a_memento --out report/   # any run folders of ppo_pnn_memento.py

Every run is placed by its own files: its mode and column from its checkpoint (or args.json while it has none),
its parent from the lineage's parent_checkpoint_sha256 (matched to the other runs' best.pt / latest.pt). A run of
context k (base: 1; Memento-PNN column k; Memento and continued base trained from a (k-1)-column checkpoint) is
compared with the other agents that started from the same checkpoint (Sec. 4.2.1):
  - the score of a run = the mean charts/game_score of its episodes in its final --final-steps agent steps
    (counted from the run's own start; the thesis: the last 1M steps), then mean +- std (ddof 0) over seeds;
  - "at checkpoint" = the start checkpoint's best smoothed game score and its global step (Table 4.4, column 1);
  - Fig. 4.2's relative improvements (agent - base final) / |base final| and vs the checkpoint's score.
Curves: charts/smoothed_game_score over agent steps, x = the start checkpoint's global step (summed along the
lineage) + the run's own steps, seeds as mean +- std on a common step grid, a vertical line at each context start.
Runs that are still going are used as far as they are, and the report lists what is missing or incomplete.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

AGENTS = ("base_final", "memento", "memento_pnn")  # Table 4.4's compared agents, in its column order
AGENT_OF_MODE = {"base": "base", "continued_base": "base_final", "memento": "memento", "memento_pnn": "memento_pnn"}
LABEL = {"base": "Base", "base_final": "Base final", "memento": "Memento", "memento_pnn": "Memento-PNN"}
COLOR = {"base": "tab:blue", "base_final": "tab:green", "memento": "goldenrod", "memento_pnn": "tab:red"}


@dataclass
class Args:
    paths: tyro.conf.Positional[tuple[str, ...]]
    """a pipeline.py folder (with pipeline.json), or run folders (each with args.json and metrics.jsonl)"""
    out: str | None = None
    """where to write the report (default: the pipeline folder, else the run folders' common parent)"""
    final_steps: int = 1_000_000
    """the final window of each run in agent steps (Sec. 4.2.1: the mean game score of the last 1M steps)"""
    grid_points: int = 200
    """points of the common step grid on which the seeds' curves are averaged"""


class ReportError(ValueError):
    pass


@dataclass
class Run:
    name: str
    path: Path
    env_id: str
    seed: int
    agent: str  # base / base_final / memento / memento_pnn
    column: int
    context: int
    parent_sha256: str | None
    parent_path: Path | None
    shas: dict[str, str]  # best.pt / latest.pt -> sha256
    best_step: int | None  # best.pt's global step
    best_score: float | None
    last_step: int
    finished: bool
    progress: str
    episodes: np.ndarray  # (n, 2): global_step, game score
    smoothed: np.ndarray  # (n, 2): global_step, smoothed game score
    offset: float = 0.0  # x of this run's step 0 on the chain's axis
    offset_known: bool = True


# ----- reading runs -------------------------------------------------------------------------------------------
def sha256(path: Path) -> str:
    from memento_env import sha256_file

    return sha256_file(path)


def read_metrics(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    episodes, smoothed, last = [], [], 0
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a line torn by a running writer
                continue
            last = max(last, int(r.get("global_step", 0)))
            if "charts/game_score" in r:
                episodes.append((r["global_step"], r["charts/game_score"]))
            if "charts/smoothed_game_score" in r:
                smoothed.append((r["global_step"], r["charts/smoothed_game_score"]))
    return np.array(episodes, float).reshape(-1, 2), np.array(smoothed, float).reshape(-1, 2), last


def resolve(run_dir: Path, p: str | None) -> Path | None:
    """A path from a run's args/lineage: absolute, or relative to the trainer's cwd (runs/<name>/ lives in it)."""
    if not p:
        return None
    path = Path(p)
    for candidate in ((path,) if path.is_absolute() else (run_dir.parent.parent / path, run_dir / path, path)):
        if candidate.exists():
            return candidate
    return None


def read_run(run_dir: Path) -> Run:
    from pnn import load_checkpoint

    args = json.loads((run_dir / "args.json").read_text())
    ckpts = {n: load_checkpoint(run_dir / n) for n in ("latest.pt", "best.pt") if (run_dir / n).is_file()}
    ckpt = ckpts.get("latest.pt") or ckpts.get("best.pt")
    parent_path = resolve(run_dir, args.get("init_checkpoint"))
    if ckpt is not None:
        mode, column, lineage = ckpt["mode"], int(ckpt["column"]), ckpt.get("lineage") or {}
        parent_sha, env_id = lineage.get("parent_checkpoint_sha256"), ckpt["env"]["env_id"]
    else:  # no checkpoint yet (a run that just started): what its args say
        mode = ("base" if not args.get("init_checkpoint") else "continued_base" if not args.get("memento_buffer")
                else "memento_pnn" if args.get("add_column", True) else "memento")
        parent = load_checkpoint(parent_path) if parent_path else None
        column = 1 if parent is None else int(parent["column"]) + (mode == "memento_pnn")
        parent_sha = sha256(parent_path) if parent_path else None
        env_id = args.get("env_id") or (parent["env"]["env_id"] if parent else "?")
    agent = AGENT_OF_MODE[mode]
    # context: a new column starts one; the single-column agents train on the next context with the old column
    context = column + (agent in ("base_final", "memento"))
    episodes, smoothed, last = read_metrics(run_dir / "metrics.jsonl")
    if ckpt is not None:
        state, a = ckpt.get("train_state", {}), ckpt.get("args", args)
        num_updates = a["total_timesteps"] // (a["num_envs"] * a["num_steps"])
        finished = state.get("update", 0) >= num_updates or (state.get("plateau_step") is not None
                                                            and bool(a.get("stop_on_plateau")))
        progress = f"step {state.get('global_step', 0):,} of {a['total_timesteps']:,}"
    else:
        finished, progress = False, f"no checkpoint yet (step {last:,} in metrics.jsonl)"
    best = ckpts.get("best.pt")
    return Run(name=run_dir.name, path=run_dir, env_id=env_id, seed=int(args.get("seed", 0)), agent=agent,
               column=column, context=context, parent_sha256=parent_sha, parent_path=parent_path,
               shas={n: sha256(run_dir / n) for n in ckpts}, best_step=None if best is None else best["global_step"],
               best_score=None if best is None else float(best["train_state"]["best_score"]),
               last_step=last, finished=finished, progress=progress, episodes=episodes, smoothed=smoothed)


@dataclass
class Sources:
    runs: list[Run]
    out: Path
    missing: list[str] = field(default_factory=list)  # human-readable lines


def collect(args: Args) -> Sources:
    if not args.paths:
        raise ReportError("no folder given, expected a pipeline folder or run folders")
    run_dirs, missing, out = [], [], None
    for p in map(Path, args.paths):
        if (p / "pipeline.json").is_file():
            out = out or p
            record = json.loads((p / "pipeline.json").read_text())
            for name, st in record["stages"].items():
                if st["kind"] == "train":
                    d = p / "runs" / name
                    if (d / "args.json").is_file():
                        run_dirs.append(d)
                    if st["status"] != "done":
                        missing.append(f"{name}: {st['status']}" + (f" ({st['note']})" if st.get("note") else "")
                                       + ("" if (d / "args.json").is_file() else ", no run folder yet"))
                elif st["status"] != "done":
                    missing.append(f"{name}: {st['status']} (buffer of context {st['context']})")
        elif (p / "args.json").is_file():
            run_dirs.append(p)
        elif p.is_dir() and any((d / "args.json").is_file() for d in p.iterdir() if d.is_dir()):
            run_dirs += sorted(d for d in p.iterdir() if (d / "args.json").is_file())
        else:
            raise ReportError(f"{p}: neither a pipeline folder (pipeline.json) nor a run folder (args.json)")
    if not run_dirs:
        raise ReportError(f"{', '.join(args.paths)}: no run folders with args.json yet")
    runs = []
    for d in run_dirs:
        run = read_run(d)
        runs.append(run)
        if not run.finished and not any(m.startswith(run.name + ":") for m in missing):
            missing.append(f"{run.name}: incomplete ({run.progress})")
    if args.out:
        out = Path(args.out)
    elif out is None:  # next to the run folders
        out = _common_parent([d.resolve() for d in run_dirs])
    return Sources(runs=runs, out=out, missing=missing)


def _common_parent(dirs: list[Path]) -> Path:
    parents = [d.parent for d in dirs]
    common = parents[0]
    while not all(p == common or common in p.parents for p in parents):
        common = common.parent
    return common


# ----- scores ----------------------------------------------------------------------------------------------------
def final_score(run: Run, final_steps: int) -> tuple[float | None, int]:
    """Mean game score of the episodes that ended in the run's last `final_steps` agent steps, and their count."""
    if len(run.episodes) == 0:
        return None, 0
    window = run.episodes[run.episodes[:, 0] > run.last_step - final_steps]
    return (float(window[:, 1].mean()), len(window)) if len(window) else (None, 0)


def seed_stats(runs: list[Run], final_steps: int) -> dict:
    per_seed = {}
    for r in sorted(runs, key=lambda r: r.seed):
        score, n = final_score(r, final_steps)
        per_seed[str(r.seed)] = {"run": r.name, "score": score, "episodes_in_window": n, "last_step": r.last_step,
                                 "finished": r.finished}
    scores = [v["score"] for v in per_seed.values() if v["score"] is not None]
    return {"mean": float(np.mean(scores)) if scores else None, "std": float(np.std(scores)) if scores else None,
            "n": len(scores), "seeds": per_seed}


def relative(agent: float | None, reference: float | None) -> float | None:
    if agent is None or reference is None or reference == 0:
        return None
    return (agent - reference) / abs(reference)


@dataclass
class Group:
    """The agents of one context that started from one checkpoint (one row of Table 4.4)."""
    env_id: str
    context: int
    parent_sha256: str
    parent: Run | None  # the run whose best.pt / latest.pt is the start checkpoint
    parent_file: str | None
    agents: dict[str, list[Run]]


def place(runs: list[Run]) -> tuple[list[Group], dict[str, tuple[Run, str]]]:
    """Link every run to its parent by sha256, give it its x offset, and group the compared agents."""
    by_sha = {sha: (r, n) for r in runs for n, sha in r.shas.items()}
    groups: dict[tuple, Group] = {}
    for r in runs:
        if r.parent_sha256 is None:
            continue
        parent, fname = by_sha.get(r.parent_sha256, (None, None))
        key = (r.env_id, r.context, r.parent_sha256)
        g = groups.setdefault(key, Group(r.env_id, r.context, r.parent_sha256, parent, fname, defaultdict(list)))
        g.agents[r.agent].append(r)

    def offset(r: Run, depth=0) -> tuple[float, bool]:
        if r.parent_sha256 is None or depth > 50:
            return 0.0, True
        parent, fname = by_sha.get(r.parent_sha256, (None, None))
        if parent is None:  # not among the runs given: its step from the file, its own offset unknown
            if r.parent_path is not None:
                from pnn import load_checkpoint

                return float(load_checkpoint(r.parent_path)["global_step"]), False
            return 0.0, False
        step = parent.best_step if fname == "best.pt" else parent.last_step
        base, known = offset(parent, depth + 1)
        return base + float(step or 0), known

    for r in runs:
        r.offset, r.offset_known = offset(r)
    return sorted(groups.values(), key=lambda g: (g.env_id, g.context, g.parent.name if g.parent else "")), by_sha


def checkpoint_info(g: Group) -> dict:
    p = g.parent
    if p is None:
        return {"run": None, "file": None, "sha256": g.parent_sha256, "score": None, "global_step": None}
    if g.parent_file == "best.pt":
        return {"run": p.name, "file": f"{p.name}/best.pt", "sha256": g.parent_sha256, "score": p.best_score,
                "global_step": p.best_step, "agent": p.agent}
    return {"run": p.name, "file": f"{p.name}/latest.pt", "sha256": g.parent_sha256, "score": None,
            "global_step": p.last_step, "agent": p.agent}


def game_name(env_id: str) -> str:
    if env_id.startswith("MinAtar/"):
        return f"{env_id.split('/')[1].rsplit('-', 1)[0]} (MinAtar)"
    return env_id.replace("NoFrameskip-v4", "")


def fmt(x: float | None) -> str:
    if x is None or math.isnan(x):
        return "—"
    digits = 1 if abs(x) >= 10 else 2  # the thesis's one decimal; small (MinAtar) scores need two
    return f"{x:,.{digits}f}".replace(",", " ")


def fmt_steps(step: float | None) -> str:
    if step is None:
        return "?"
    return f"{step / 1e6:.1f}M" if step >= 1e6 else f"{step / 1e3:.1f}k" if step >= 1e3 else f"{int(step)}"


def fmt_pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:+.1f}%"


def fmt_stat(s: dict) -> str:
    if s["mean"] is None:
        return "—"
    return f"{fmt(s['mean'])} ± {fmt(s['std'])} (n={s['n']})"


def table_4_4(groups: list[Group], final_steps: int) -> tuple[str, list[dict]]:
    rows, md = [], []
    md.append(f"# Table 4.4: agent performance (mean game score of each run's final {fmt_steps(final_steps)} agent "
              "steps, mean ± std over seeds)\n")
    md.append("| game | context | start checkpoint (score @ step) | Base final | Memento | Memento-PNN |")
    md.append("|---|---|---|---|---|---|")
    for g in groups:
        ck = checkpoint_info(g)
        stats = {a: seed_stats(g.agents.get(a, []), final_steps) for a in AGENTS}
        improvements = {}
        for a in ("memento", "memento_pnn", "base_final"):
            improvements[f"{a}_vs_base_final"] = relative(stats[a]["mean"], stats["base_final"]["mean"])
            improvements[f"{a}_vs_checkpoint"] = relative(stats[a]["mean"], ck["score"])
        del improvements["base_final_vs_base_final"]
        rows.append({"env_id": g.env_id, "game": game_name(g.env_id), "context": g.context, "checkpoint": ck,
                     "agents": stats, "improvements": improvements})
        who = LABEL.get(ck.get("agent", ""), "?") if ck["run"] else "not among the runs"
        md.append(f"| {game_name(g.env_id)} | {g.context} | {fmt(ck['score'])} ({fmt_steps(ck['global_step'])} "
                  f"steps; {who}: {ck['file'] or ck['sha256'][:12]}) | "
                  + " | ".join(fmt_stat(stats[a]) for a in AGENTS) + " |")
    md.append("\n## Fig. 4.2: relative improvement\n")
    md.append("| game | context | Memento vs base final | Memento-PNN vs base final | Memento vs checkpoint | "
              "Memento-PNN vs checkpoint | base final vs checkpoint |")
    md.append("|---|---|---|---|---|---|---|")
    for row in rows:
        i = row["improvements"]
        md.append(f"| {row['game']} | {row['context']} | {fmt_pct(i['memento_vs_base_final'])} | "
                  f"{fmt_pct(i['memento_pnn_vs_base_final'])} | {fmt_pct(i['memento_vs_checkpoint'])} | "
                  f"{fmt_pct(i['memento_pnn_vs_checkpoint'])} | {fmt_pct(i['base_final_vs_checkpoint'])} |")
    md.append("\n(agent - reference) / |reference|; the checkpoint's score is its best smoothed game score "
              "(train_state.best_score of best.pt), the others are final-window means.")
    return "\n".join(md) + "\n", rows


@dataclass
class Chain:
    """One game's Memento-PNN chain: the base checkpoint, then per context the Memento-PNN group (Table 4.5)."""
    env_id: str
    root: Group  # the context-2 group (its parent is the base checkpoint)
    groups: list[Group]  # context 2, 3, ...: each group's parent is a Memento-PNN run of the one before


def chains(groups: list[Group]) -> list[Chain]:
    result = []
    for g in groups:
        if g.context != 2:
            continue
        chain, current = [g], g
        while True:
            shas = {sha for r in current.agents.get("memento_pnn", []) for sha in r.shas.values()}
            nxt = [h for h in groups if h.context == current.context + 1 and h.parent_sha256 in shas]
            if not nxt:
                break
            current = nxt[0]
            chain.append(current)
        result.append(Chain(g.env_id, g, chain))
    return result


def table_4_5(chain_list: list[Chain], final_steps: int) -> tuple[str, list[dict]]:
    md = ["# Table 4.5: Memento-PNN per context (context 1: the base checkpoint's best smoothed game score; "
          f"context k >= 2: mean game score of column k's final {fmt_steps(final_steps)} agent steps, mean ± std "
          "over seeds)\n", "| game | context | game score | vs context k-1 |", "|---|---|---|---|"]
    rows = []
    for ch in chain_list:
        ck = checkpoint_info(ch.root)
        entries = [{"context": 1, "mean": ck["score"], "std": None, "n": 1 if ck["score"] is not None else 0,
                    "source": ck["file"]}]
        for g in ch.groups:
            s = seed_stats(g.agents.get("memento_pnn", []), final_steps)
            entries.append({"context": g.context, "mean": s["mean"], "std": s["std"], "n": s["n"],
                            "seeds": s["seeds"]})
        for prev, e in zip([None, *entries], entries):
            e["improvement_vs_previous"] = relative(e["mean"], prev["mean"]) if prev else None
            score = fmt(e["mean"]) + (f" ± {fmt(e['std'])} (n={e['n']})" if e["context"] > 1 and e["mean"] is not None
                                      else "")
            md.append(f"| {game_name(ch.env_id)} | {e['context']} | {score} | {fmt_pct(e['improvement_vs_previous'])} |")
        rows.append({"env_id": ch.env_id, "game": game_name(ch.env_id), "contexts": entries})
    return "\n".join(md) + "\n", rows


# ----- curves ----------------------------------------------------------------------------------------------------
def band(runs: list[Run], points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and std over seeds of the smoothed score on a common grid of the runs' own steps (NaN past a run's
    end: a run still going counts where it has data)."""
    curves = [r.smoothed for r in runs if len(r.smoothed)]
    if not curves:
        return None
    hi = max(c[-1, 0] for c in curves)
    lo = min(c[0, 0] for c in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    values = np.stack([np.where((grid >= c[0, 0]) & (grid <= c[-1, 0]), np.interp(grid, c[:, 0], c[:, 1]), np.nan)
                       for c in curves])
    with warnings.catch_warnings():  # all-NaN grid points (no seed there yet) stay NaN, silently
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(values, 0), np.nanstd(values, 0)


def plot_chain(ch: Chain, base_runs: list[Run], path: Path, agents: tuple[str, ...], points: int,
               title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.8))

    def draw(runs: list[Run], agent: str, context: int, offset: float):
        b = band(runs, points)
        if b is None:
            return
        x, mean, std = b
        # one colour per agent, one line style per context: a context's runs may go on past the next one's start
        style = ("-", "--", ":", "-.")[(context - 1) % 4]
        label = f"{LABEL[agent]}, context {context} ({len(runs)} seed{'s' * (len(runs) > 1)})"
        ax.plot(x + offset, mean, color=COLOR[agent], lw=1.6, ls=style, label=label)
        ax.fill_between(x + offset, mean - std, mean + std, color=COLOR[agent], alpha=0.2, lw=0)

    draw(base_runs, "base", 1, 0.0)
    for g in ch.groups:
        start = ch_offset(g)
        ax.axvline(start, color="gray", lw=1)
        ax.text(start, 1.0, f" context {g.context}", transform=ax.get_xaxis_transform(), va="top", fontsize=8,
                color="gray")
        for a in agents:
            if g.agents.get(a):
                draw(g.agents[a], a, g.context, start)
    ax.set_xlabel("agent steps (start checkpoint's step + the run's own steps)")
    ax.set_ylabel("smoothed game score")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ch_offset(g: Group) -> float:
    runs = [r for rs in g.agents.values() for r in rs]
    return runs[0].offset if runs else 0.0


def slug(env_id: str) -> str:
    return env_id.replace("/", "_").replace("NoFrameskip-v4", "")


# ----- main ------------------------------------------------------------------------------------------------------
def write_text(path: Path, text: str) -> None:
    from memento_env import atomic_write

    atomic_write(path, lambda f: f.write(text.encode()))


def report(args: Args) -> dict:
    if args.final_steps < 1 or args.grid_points < 2:
        raise ReportError(f"--final-steps {args.final_steps} / --grid-points {args.grid_points}: expected >= 1 / >= 2")
    src = collect(args)
    src.out.mkdir(parents=True, exist_ok=True)
    groups, _ = place(src.runs)
    for r in src.runs:
        if not r.offset_known:
            src.missing.append(f"{r.name}: its start checkpoint's own parent is not among the runs "
                               f"(x offset counts only the last checkpoint's steps)")
    written = []
    md44, rows44 = table_4_4(groups, args.final_steps)
    notes = ("\n## Missing or incomplete\n\n" + "\n".join(f"- {m}" for m in src.missing) + "\n") if src.missing else ""
    write_text(src.out / "table_4_4.md", md44 + notes)
    write_text(src.out / "table_4_4.json", json.dumps({"final_steps": args.final_steps, "rows": rows44,
                                                        "missing": src.missing}, indent=2) + "\n")
    written += ["table_4_4.md", "table_4_4.json"]
    chain_list = chains(groups)
    if chain_list:
        md45, rows45 = table_4_5(chain_list, args.final_steps)
        write_text(src.out / "table_4_5.md", md45 + notes)
        write_text(src.out / "table_4_5.json", json.dumps({"final_steps": args.final_steps, "rows": rows45,
                                                            "missing": src.missing}, indent=2) + "\n")
        written += ["table_4_5.md", "table_4_5.json"]
    base_by_env = defaultdict(list)
    for r in src.runs:
        if r.agent == "base":
            base_by_env[r.env_id].append(r)
    for i, ch in enumerate(chain_list):
        suffix = "" if sum(c.env_id == ch.env_id for c in chain_list) == 1 else f"_{i + 1}"
        name = f"curves_{slug(ch.env_id)}{suffix}.png"  # Fig. 4.3: the base and all compared agents
        plot_chain(ch, base_by_env[ch.env_id], src.out / name, AGENTS, args.grid_points,
                   f"{game_name(ch.env_id)}: base and continued agents (Fig. 4.3)")
        written.append(name)
        if len(ch.groups) >= 2:  # Fig. 4.4: the Memento-PNN over its contexts
            name = f"contexts_{slug(ch.env_id)}{suffix}.png"
            plot_chain(ch, base_by_env[ch.env_id], src.out / name, ("memento_pnn",), args.grid_points,
                       f"{game_name(ch.env_id)}: Memento-PNN over {len(ch.groups) + 1} contexts (Fig. 4.4)")
            written.append(name)
    return {"out": src.out, "written": written, "missing": src.missing, "runs": len(src.runs), "groups": len(groups)}


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        result = report(args)
    except (ReportError, ValueError, OSError) as e:  # one-line errors, also pnn's CheckpointError
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    except KeyError as e:  # args.json / pipeline.json / a checkpoint without a field this report reads
        raise SystemExit(f"error: field {e} missing in a run's files, expected files of ppo_pnn_memento.py / "
                         f"pipeline.py") from None
    print(f"report of {result['runs']} runs ({result['groups']} groups of compared agents) -> {result['out']}:")
    for name in result["written"]:
        print(f"  {result['out'] / name}")
    if result["missing"]:
        print("missing or incomplete:")
        for m in result["missing"]:
            print(f"  {m}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
