"""report.py — Table 4.4, Table 4.5, the training curves of Fig. 4.3/4.4 and the whole-game headline from run folders.

    python report.py runs/asterix_pipeline                  # a pipeline.py folder: writes the report into it
    python report.py runs/a_c1 runs/a_c2 runs/a_memento --out report/   # any run folders of ppo_pnn_memento.py
    python report.py runs/pipe_a runs/pipe_b --label old new # two pipelines side by side -> runs/report__<time>/
    python report.py runs/thesis                            # a sweep (pipeline.py --env-ids): its games in one table

Inputs. Each pipeline folder (pipeline.json) and each folder of run folders is one source; the run folders given
one by one form one more source. Sources are reported side by side, every row labelled by its source (--label,
default the folder's name), and never pooled unless --pool asks for it. The report goes to --out (default: the one
source's folder; for several sources a new runs/report__<unix time>/, never an input folder). report_manifest.json
lists what it wrote: a rerun removes the files it wrote before and does not write again, and nothing else.

Every run is placed by its own files: its mode and column from its checkpoint (or, while it has none, its pipeline
stage or args.json), its parent from the lineage's parent_checkpoint_sha256 (matched to the other runs' best.pt /
latest.pt, or to the --init-checkpoint file inside another run's folder, e.g. candidates/step_*.pt). A run of context k (base: 1; Memento-PNN and PNN-normal column k; Memento and continued base trained
from a (k-1)-column checkpoint) is compared with the other agents that started from the same checkpoint (Sec. 4.2.1):
  - the score of a run = the mean charts/game_score of its games that ended in its final --final-steps agent steps
    (counted from the run's own start; the thesis: the last 1M steps; the whole run if it is shorter), then
    mean ± std (ddof 1, "—" for one seed) over seeds; a Memento agent's gain over its start states = the same mean
    of charts/episodic_return (game score minus the start state's score);
  - "at checkpoint" = the start checkpoint's smoothed game score (best.pt: its best moving average of the score
    window; latest.pt or candidates/*.pt: the moving average at its step) and its global step (Table 4.4, column
    1), with the selection games' mean when pipeline.json's selection chose it;
  - Fig. 4.2's relative improvements (agent - reference) / |reference|.
Curves (Fig. 4.3): charts/smoothed_game_score over agent steps; the chosen base seed (pipeline.json's selection, else
the parent of the compared agents) bold, the other base seeds faint; the compared agents start at the chosen
checkpoint's step, their seeds as mean ± std on a common step grid; a vertical line at each context start.
Whole games (<pipeline>/whole_games.json or --whole-games FILE): whole_games.md, headline.json and whole_games.png,
with mean and IQM and their stratified bootstrap CIs (stats.py) and the probability of improvement.
Runs that are still going are used as far as they are, and the report lists what is missing or incomplete.
A committed results folder (pipeline.json without its run folders) redraws Table 4.4 and 4.5 from the rows of its
table_4_4.json / table_4_5.json and the whole-game tables from whole_games.json; its curves need the run folders.
"""

from __future__ import annotations

import json
import math
import re
import sys
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from cli.sections import check_numbers
from reporting import stats
from reporting.whole_games_report import fmt, game_name, plural, read_whole_games, write_whole_games

# Table 4.4's compared agents, in its column order (pnn_normal: a new column on the normal game, issue 20.3)
AGENTS = ("base_final", "pnn_normal", "memento", "memento_pnn")
AGENT_OF_MODE = {"base": "base", "continued_base": "base_final", "memento": "memento", "memento_pnn": "memento_pnn",
                 "pnn_normal": "pnn_normal", "fresh_memento": "fresh_memento", "fresh_memento_wide": "fresh_memento_wide",
                 "random_column_pnn": "random_column_pnn"}
MODE_OF_AGENT = {a: m for m, a in AGENT_OF_MODE.items()}
MEMENTO_AGENTS = ("memento", "memento_pnn", "fresh_memento", "fresh_memento_wide", "random_column_pnn")  # trained from Memento start states: their gain differs from the score
LABEL = {"base": "Base", "base_final": "Base final", "pnn_normal": "PNN-normal", "memento": "Memento",
         "memento_pnn": "Memento-PNN", "fresh_memento": "Fresh on Memento", "fresh_memento_wide": "Fresh wide on Memento",
         "random_column_pnn": "PNN over an untrained column"}
COLOR = {"base": "tab:blue", "base_final": "tab:green", "pnn_normal": "tab:purple", "memento": "goldenrod",
         "memento_pnn": "tab:red", "fresh_memento": "tab:gray", "fresh_memento_wide": "tab:brown",
         "random_column_pnn": "tab:pink"}
MANIFEST = "report_manifest.json"




@dataclass
class Args:
    paths: Annotated[tuple[str, ...], tyro.conf.Positional,
                     tyro.conf.arg(metavar="FOLDER...", help_behavior_hint="")] = ()
    """pipeline.py folders (with pipeline.json), folders of run folders, or run folders (each with args.json and
    metrics.jsonl)"""
    out: Annotated[str | None, tyro.conf.arg(metavar="FOLDER", help_behavior_hint="(default: the one source's "
                                             "folder; with several sources runs/report__<unix time>)")] = None
    """where to write the report"""
    label: Annotated[tuple[str, ...], tyro.conf.arg(metavar="LABEL...", help_behavior_hint="(default: each "
                                                    "folder's name)")] = ()
    """one label per source, in the order given"""
    pool: bool = False
    """pool all sources into one (their seeds counted together) instead of reporting them side by side"""
    whole_games: Annotated[tuple[str, ...], tyro.conf.arg(metavar="FILE...", help_behavior_hint="(default: only "
                                                          "the pipeline folders' own)")] = ()
    """whole_games.json files to report besides the ones in the pipeline folders (never pooled)"""
    final_steps: int = 1_000_000
    """the final window of each run in agent steps (Sec. 4.2.1: the mean game score of the last 1M steps)"""
    grid_points: int = 200
    """points of the common step grid on which the seeds' curves are averaged"""
    bootstrap_resamples: int = stats.NUM_RESAMPLES
    """resamples of every bootstrap CI (stats.py)"""
    bootstrap_seed: int = stats.BOOTSTRAP_SEED
    """seed of every bootstrap CI, so that a table is reproducible"""


class ReportError(ValueError):
    pass


@dataclass
class CheckpointFile:
    """One checkpoint of a run that another run may start from."""
    sha256: str
    step: int | None  # its global step
    score: float | None  # best.pt: the best moving average of games; other files: the moving average at that step
    score_games: int | None  # games in that moving average
    best: bool  # best.pt (the maximum of the moving average) or not


def checkpoint_file(path: Path, ckpt: dict, window: int | None, smoothed: np.ndarray) -> CheckpointFile:
    state = ckpt.get("train_state") or {}
    step = ckpt.get("global_step", state.get("global_step"))
    if path.name == "best.pt":
        score, games = state.get("best_score"), window
    else:  # latest.pt or a candidate: the moving average of the games just before it
        recent = state.get("recent_scores") or []
        score, games = (float(np.mean(recent)), len(recent)) if recent else (None, None)
        logged = smoothed[smoothed[:, 0] <= step] if step is not None else smoothed[:0]
        if score is None and len(logged):  # not in the file: the run's last smoothed record up to its step
            score, games = float(logged[-1, 1]), window
    score = float(score) if score is not None and math.isfinite(score) else None
    return CheckpointFile(sha256(path), None if step is None else int(step), score, games, path.name == "best.pt")


@dataclass
class Run:
    name: str  # the run folder's name (prefixed with its source's label when sources are pooled)
    path: Path
    env_id: str
    seed: int
    agent: str  # base / base_final / pnn_normal / memento / memento_pnn
    column: int
    context: int
    parent_sha256: str | None
    parent_path: Path | None
    checkpoints: dict[str, CheckpointFile]  # best.pt, latest.pt (and candidates/<f> a run starts from) by file
    best_step: int | None  # best.pt's global step
    best_score: float | None
    last_step: int
    finished: bool
    progress: str
    episodes: np.ndarray  # (n, 3): global_step, game score, episodic return (NaN where not logged)
    smoothed: np.ndarray  # (n, 2): global_step, smoothed game score
    offset: float = 0.0  # x of this run's step 0 on the chain's axis
    offset_known: bool = True
    root_sha256: str | None = None  # the first checkpoint of its lineage (context 2's start, C): its chain's key

    @property
    def shas(self) -> dict[str, str]:
        return {n: c.sha256 for n, c in self.checkpoints.items()}


@dataclass
class Source:
    """One input of the report: a pipeline folder, a folder of runs, or the run folders given one by one."""
    label: str
    root: Path  # the folder it stands for (the default output of a one-source report)
    inputs: list[Path]  # the folders given on the command line
    run_dirs: list[Path] = field(default_factory=list)
    hints: dict[Path, str] = field(default_factory=dict)  # run folder -> agent of its pipeline stage
    prefixes: dict[Path, str] = field(default_factory=dict)  # pooled: run folder -> its source's label
    chosen_base: list[str] = field(default_factory=list)  # pipeline.json's selections["c1"]["chosen"]
    selection: dict = field(default_factory=dict)  # pipeline.json's selections["c1"] (the chosen checkpoint's games)
    missing: list[str] = field(default_factory=list)  # human-readable lines
    runs: list[Run] = field(default_factory=list)
    whole_games: Path | None = None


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
                episodes.append((r["global_step"], r["charts/game_score"], r.get("charts/episodic_return", math.nan)))
            if "charts/smoothed_game_score" in r:
                smoothed.append((r["global_step"], r["charts/smoothed_game_score"]))
    return np.array(episodes, float).reshape(-1, 3), np.array(smoothed, float).reshape(-1, 2), last


def resolve(run_dir: Path, p: str | None) -> Path | None:
    """A path from a run's args/lineage: absolute, or relative to the trainer's cwd (runs/<name>/ lives in it)."""
    if not p:
        return None
    path = Path(p)
    for candidate in ((path,) if path.is_absolute() else (run_dir.parent.parent / path, run_dir / path, path)):
        if candidate.exists():
            return candidate
    return None


def mode_from_args(args: dict, hint: str | None) -> str:
    """The mode of a run that has no checkpoint yet: its pipeline stage's agent, else what its flags say."""
    if hint in MODE_OF_AGENT:
        return MODE_OF_AGENT[hint]
    add = args.get("add_column")
    add = True if add in (True, "yes", "true", "add") else False if add in (False, "no", "false") else None
    if not args.get("init_checkpoint"):
        return (("fresh_memento_wide" if args.get("capacity_of_column") else "fresh_memento")
                if args.get("memento_buffer") else "base")
    if args.get("memento_buffer"):
        if args.get("untrained_earlier_columns"):
            return "random_column_pnn"
        return "memento" if add is False else "memento_pnn"
    return "pnn_normal" if add is True else "continued_base"  # an explicit --add-column without a buffer


def read_run(run_dir: Path, hint: str | None = None, name: str | None = None) -> Run:
    from pnn import load_checkpoint

    args = json.loads((run_dir / "args.json").read_text())
    ckpts = {n: load_checkpoint(run_dir / n) for n in ("latest.pt", "best.pt") if (run_dir / n).is_file()}
    ckpt = ckpts.get("latest.pt") or ckpts.get("best.pt")
    parent_path = resolve(run_dir, args.get("init_checkpoint"))
    if ckpt is not None:
        mode, column, lineage = ckpt["mode"], int(ckpt["column"]), ckpt.get("lineage") or {}
        parent_sha, env_id = lineage.get("parent_checkpoint_sha256"), ckpt["env"]["env_id"]
    else:  # no checkpoint yet (a run that just started): what its stage or args say
        mode = mode_from_args(args, hint)
        parent = load_checkpoint(parent_path) if parent_path else None
        column = 1 if parent is None else int(parent["column"]) + (mode in ("memento_pnn", "pnn_normal",
                                                                          "random_column_pnn"))
        parent_sha = sha256(parent_path) if parent_path else None
        env_id = args.get("env_id") or (parent["env"]["env_id"] if parent else "?")
    if mode not in AGENT_OF_MODE:
        raise ReportError(f"{run_dir}: field 'mode' is {mode!r}, expected one of {', '.join(AGENT_OF_MODE)}")
    agent = AGENT_OF_MODE[mode]
    # context: a new column starts one; the single-column agents train on the next context with the old column
    context, root = column + (agent in ("base_final", "memento")), parent_sha
    ancestors = lineage_ancestors(lineage) if ckpt is not None else []
    if ancestors:  # each stage one context on: a control that goes on from its own run of the context before, too
        context, root = len(ancestors) + 1, ancestors[-1]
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
    window = (best or {}).get("args", args).get("score_window_episodes")
    files = {n: checkpoint_file(run_dir / n, c, window, smoothed) for n, c in ckpts.items()}
    return Run(name=name or run_dir.name, path=run_dir, env_id=env_id, seed=int(args.get("seed", 0)), agent=agent,
               column=column, context=context, parent_sha256=parent_sha, parent_path=parent_path, checkpoints=files,
               best_step=None if best is None else files["best.pt"].step,
               best_score=None if best is None else files["best.pt"].score,
               last_step=last, finished=finished, progress=progress, episodes=episodes, smoothed=smoothed,
               root_sha256=root)


def lineage_ancestors(lineage: dict) -> list[str]:
    """The sha256 of each checkpoint a run's lineage started from, its parent first."""
    shas = []
    while isinstance(lineage, dict) and lineage.get("parent_checkpoint_sha256"):
        shas.append(lineage["parent_checkpoint_sha256"])
        lineage = lineage.get("parent_lineage")
    return shas


def read_pipeline(p: Path, source: Source) -> None:
    try:
        record = json.loads((p / "pipeline.json").read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{p / 'pipeline.json'}: not readable JSON ({e})")
    selection = (record.get("selections") or {}).get("c1") or {}
    if selection.get("chosen"):
        source.chosen_base.append(selection["chosen"])
        source.selection = selection
    for name, st in record["stages"].items():
        if st["kind"] == "train":
            d = p / "runs" / name
            if (d / "args.json").is_file():
                source.run_dirs.append(d)
                if st.get("agent"):
                    source.hints[d] = st["agent"]
            if st["status"] != "done":
                source.missing.append(f"{name}: {st['status']}" + (f" ({st['note']})" if st.get("note") else "")
                                      + ("" if (d / "args.json").is_file() else ", no run folder yet"))
        elif st["status"] != "done":
            what = f"buffer of context {st.get('context')}" if st["kind"] == "eval" else f"{st['kind']} stage"
            source.missing.append(f"{name}: {st['status']} ({what})")


def sweep_games(p: Path) -> list[Path]:
    """The pipeline folders of a sweep folder (pipeline.py --env-ids: one per game); none if `p` is not one."""
    if (p / "pipeline.json").is_file() or not p.is_dir():
        return []
    return sorted(d for d in p.iterdir() if (d / "pipeline.json").is_file())


def find_sources(paths: tuple[str, ...]) -> list[Source]:
    sources, loose = [], None
    for p in [g for q in map(Path, paths) for g in (sweep_games(q) or [q])]:  # a sweep stands for its games
        if (p / "pipeline.json").is_file():
            s = Source(label=p.resolve().name, root=p, inputs=[p])
            read_pipeline(p, s)
            if (p / "whole_games.json").is_file():
                s.whole_games = p / "whole_games.json"
            sources.append(s)
        elif (p / "args.json").is_file():
            if loose is None:  # run folders given one by one form one source, where the first one is given
                loose = Source(label="", root=p, inputs=[])
                sources.append(loose)
            loose.inputs.append(p)
            loose.run_dirs.append(p)
        elif p.is_dir() and any((d / "args.json").is_file() for d in p.iterdir() if d.is_dir()):
            s = Source(label=p.resolve().name, root=p, inputs=[p],
                       run_dirs=sorted(d for d in p.iterdir() if (d / "args.json").is_file()))
            if (p / "whole_games.json").is_file():
                s.whole_games = p / "whole_games.json"
            sources.append(s)
        else:
            raise ReportError(f"{p}: neither a pipeline folder (pipeline.json) nor a run folder (args.json) nor a "
                              f"folder of run folders")
    if loose is not None:
        loose.root = _common_parent([d.resolve() for d in loose.run_dirs])
        loose.label = loose.root.name or str(loose.root)
    return sources


def label_sources(sources: list[Source], labels: tuple[str, ...]) -> None:
    if labels:
        if len(labels) != len(sources):
            raise ReportError(f"--label: {len(labels)} label(s) for {len(sources)} source(s) "
                              f"({', '.join(str(s.root) for s in sources)}), expected one per source")
        if len(set(labels)) != len(labels):
            raise ReportError(f"--label {' '.join(labels)}: a label appears twice, expected distinct labels")
        for s, label in zip(sources, labels):
            s.label = label
        return
    names = [s.label for s in sources]
    for s, name in zip(sources, names):  # two folders of the same name: their parents tell them apart
        if names.count(name) > 1:
            s.label = f"{s.root.resolve().parent.name}/{name}"
    if len({s.label for s in sources}) < len(sources):
        for s in sources:
            s.label = str(s.root.resolve())


def pooled(sources: list[Source]) -> Source:
    s = Source(label=" + ".join(x.label for x in sources), root=sources[0].root,
               inputs=[p for x in sources for p in x.inputs])
    for x in sources:
        s.run_dirs += x.run_dirs
        s.hints.update(x.hints)
        s.prefixes.update({d: x.label for d in x.run_dirs})
        s.chosen_base += [f"{x.label}/{c}" for c in x.chosen_base]
        s.missing += [f"{x.label}/{m}" for m in x.missing]
    return s


def read_runs(source: Source) -> None:
    for d in source.run_dirs:
        name = f"{source.prefixes[d]}/{d.name}" if d in source.prefixes else d.name
        run = read_run(d, source.hints.get(d), name)
        source.runs.append(run)
        if not run.finished and not any(m.startswith(run.name + ":") for m in source.missing):
            source.missing.append(f"{run.name}: incomplete ({run.progress})")


def _common_parent(dirs: list[Path]) -> Path:
    parents = [d.parent for d in dirs]
    common = parents[0]
    while not all(p == common or common in p.parents for p in parents):
        common = common.parent
    return common


def output_folder(args: Args, sources: list[Source], whole_game_files: list[Path]) -> Path:
    inputs = {p.resolve() for s in sources for p in (s.root, *s.inputs, *s.run_dirs)}
    if args.out:
        out = Path(args.out)
        if len(sources) > 1 and out.resolve() in inputs:
            raise ReportError(f"--out {out}: is one of the input folders; a report of {len(sources)} sources "
                              f"goes to a folder of its own (it would replace that source's tables)")
        return out
    if len(sources) == 1:
        return sources[0].root
    if not sources and len(whole_game_files) == 1:
        return whole_game_files[0].parent
    return Path("runs") / f"report__{int(time.time())}"


# ----- scores ----------------------------------------------------------------------------------------------------
def final_window(run: Run, final_steps: int) -> np.ndarray:
    """The episodes (step, score, return) that ended in the run's last `final_steps` agent steps."""
    return run.episodes[run.episodes[:, 0] > run.last_step - final_steps]


def final_score(run: Run, final_steps: int) -> tuple[float | None, int]:
    """Mean game score of the episodes that ended in the run's last `final_steps` agent steps, and their count."""
    window = final_window(run, final_steps)
    return (float(window[:, 1].mean()), len(window)) if len(window) else (None, 0)


def final_gain(run: Run, final_steps: int) -> float | None:
    """Mean episodic return (game score - the start state's score) of the same window."""
    returns = final_window(run, final_steps)[:, 2]
    returns = returns[np.isfinite(returns)]
    return float(returns.mean()) if len(returns) else None


def seed_stats(runs: list[Run], final_steps: int) -> dict:
    per_seed = {}
    for r in sorted(runs, key=lambda r: r.seed):
        score, n = final_score(r, final_steps)
        key = str(r.seed) if str(r.seed) not in per_seed else r.name  # pooled sources: two runs of one seed
        per_seed[key] = {"run": r.name, "score": score, "gain": final_gain(r, final_steps),
                                 "episodes_in_window": n, "window_steps": min(final_steps, r.last_step),
                                 "last_step": r.last_step, "finished": r.finished}
    scores = [v["score"] for v in per_seed.values() if v["score"] is not None]
    gains = [v["gain"] for v in per_seed.values() if v["gain"] is not None]
    return {"mean": float(np.mean(scores)) if scores else None, "std": stats.std_ddof1(scores), "n": len(scores),
            "gain": {"mean": float(np.mean(gains)) if gains else None, "std": stats.std_ddof1(gains),
                     "n": len(gains)},
            "seeds": per_seed}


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
    find_other_parents(runs, by_sha)
    groups: dict[tuple, Group] = {}
    # Memento-PNN first: a group's start checkpoint is its Memento-PNN's parent (from context 3 on, each control
    # goes on from its own run; a group holds the agents of one context that descend from one checkpoint C)
    for r in sorted(runs, key=lambda r: r.agent != "memento_pnn"):
        if r.parent_sha256 is None:
            continue
        parent, fname = by_sha.get(r.parent_sha256, (None, None))
        key = (r.env_id, r.context, r.root_sha256 if r.context >= 3 else r.parent_sha256)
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
        step = parent.checkpoints[fname].step
        base, known = offset(parent, depth + 1)
        return base + float(step or 0), known

    for r in runs:
        r.offset, r.offset_known = offset(r)
    return sorted(groups.values(), key=lambda g: (g.env_id, g.context, g.parent.name if g.parent else "")), by_sha


def find_other_parents(runs: list[Run], by_sha: dict[str, tuple[Run, str]]) -> None:
    """A run that started from another checkpoint of a run given (e.g. candidates/step_*.pt, chosen by
    select_checkpoint.py): its --init-checkpoint file, if its sha256 is the lineage's, joins that run's files."""
    from pnn import load_checkpoint

    for r in runs:
        if r.parent_sha256 is None or r.parent_sha256 in by_sha or r.parent_path is None:
            continue
        path = r.parent_path.resolve()
        owner = next((o for o in runs if o.path.resolve() in path.parents), None)
        if owner is None or sha256(path) != r.parent_sha256:
            continue
        window = owner.checkpoints["best.pt"].score_games if "best.pt" in owner.checkpoints else None
        name = path.relative_to(owner.path.resolve()).as_posix()
        owner.checkpoints[name] = checkpoint_file(path, load_checkpoint(path), window, owner.smoothed)
        by_sha[r.parent_sha256] = (owner, name)


def checkpoint_info(g: Group, selection: dict | None = None) -> dict:
    """The start checkpoint of a group: its run and file, its training score and step, and the selection games'
    mean when pipeline.json's selection chose this file (an independent evaluation, optimistic as a maximum)."""
    p = g.parent
    if p is None:
        return {"run": None, "file": None, "sha256": g.parent_sha256, "score": None, "global_step": None,
                "score_window_games": None, "best": None, "selection_games": None}
    f = p.checkpoints[g.parent_file]
    picked = None
    if selection and selection.get("checkpoint") == f"runs/{p.path.name}/{g.parent_file}":
        s = (selection.get("selected") or {}).get(selection.get("chosen")) or {}
        if s.get("mean") is not None:
            picked = {"mean": s["mean"], "ci95": s.get("ci95"), "n_games": s.get("n_games")}
    return {"run": p.name, "file": f"{p.name}/{g.parent_file}", "sha256": g.parent_sha256, "score": f.score,
            "global_step": f.step, "score_window_games": f.score_games, "best": f.best, "agent": p.agent,
            "selection_games": picked}


def fmt_steps(step: float | None) -> str:
    if step is None:
        return "?"
    return f"{step / 1e6:.1f}M" if step >= 1e6 else f"{step / 1e3:.1f}k" if step >= 1e3 else f"{int(step)}"


def fmt_pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:+.1f}%"


def fmt_mean_std(mean: float | None, std: float | None, n: int) -> str:
    """mean ± std (n=...): the std is "—" for one seed, never a ± 0.00."""
    if mean is None:
        return "— (n=0)"
    return f"{fmt(mean)} ± {fmt(std) if n > 1 else '—'} (n={n})"


def fmt_stat(s: dict, gain: bool = False) -> str:
    cell = fmt_mean_std(s["mean"], s["std"], s["n"])
    if gain and s["mean"] is not None:  # a Memento agent: what it adds to its start states
        g = s["gain"]
        cell += f"; gain {fmt_mean_std(g['mean'], g['std'], g['n'])}"
    return cell


def fmt_span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return fmt_steps(lo) if fmt_steps(lo) == fmt_steps(hi) else f"{fmt_steps(lo)}-{fmt_steps(hi)}"


def window_text(lengths: list[int], final_steps: int) -> str:
    """What the final window really is for runs of these lengths in agent steps (a run shorter than --final-steps
    uses all of its steps)."""
    if not lengths:
        return f"final {fmt_steps(final_steps)} agent steps"
    if all(final_steps >= n for n in lengths):
        return (f"all {fmt_span(lengths)} agent steps of each run (each is shorter than the final window of "
                f"{fmt_steps(final_steps)} steps)")
    windows = [min(final_steps, n) for n in lengths]
    return f"final {fmt_span(windows)} of its {fmt_span(lengths)} agent steps"


def fmt_checkpoint(ck: dict) -> str:
    who = LABEL.get(ck.get("agent", ""), "?") if ck["run"] else "not among the runs"
    n = ck.get("score_window_games")
    games = (f"best {n}-game average, " if ck.get("best") else f"{n}-game average at that step, ") if n else ""
    text = (f"{fmt(ck['score'])} ({games}{fmt_steps(ck['global_step'])} steps; "
            f"{who}: {ck['file'] or ck['sha256'][:12]})")
    picked = ck.get("selection_games")
    if picked:
        ci = f" [{fmt(picked['ci95'][0])}, {fmt(picked['ci95'][1])}]" if picked.get("ci95") else ""
        text += f"; selection games {fmt(picked['mean'])}{ci} (n={picked['n_games']}, the max over candidates)"
    return text


def fmt_rel(x: float | None, n_agent: int, n_ref: int | None) -> str:
    if x is None:
        return "—"
    return f"{fmt_pct(x)} (n={n_agent} vs {n_ref})" if n_ref is not None else f"{fmt_pct(x)} (n={n_agent})"


IMPROVEMENTS = (  # Fig. 4.2 (key, agent, reference, header); reference "checkpoint" = the start checkpoint's score
    ("memento_vs_base_final", "memento", "base_final", "Memento vs base final"),
    ("memento_pnn_vs_base_final", "memento_pnn", "base_final", "Memento-PNN vs base final"),
    ("pnn_normal_vs_base_final", "pnn_normal", "base_final", "PNN-normal vs base final"),
    ("memento_pnn_vs_pnn_normal", "memento_pnn", "pnn_normal", "Memento-PNN vs PNN-normal"),
    ("memento_vs_checkpoint", "memento", "checkpoint", "Memento vs checkpoint"),
    ("memento_pnn_vs_checkpoint", "memento_pnn", "checkpoint", "Memento-PNN vs checkpoint"),
    ("pnn_normal_vs_checkpoint", "pnn_normal", "checkpoint", "PNN-normal vs checkpoint"),
    ("base_final_vs_checkpoint", "base_final", "checkpoint", "base final vs checkpoint"),
)


def table_4_4(sourced: list[tuple[Source, list[Group]]], final_steps: int) -> tuple[str, list[dict], str]:
    """Table 4.4's markdown, its rows (one per source and group) and the final window's text."""
    compared = [r for _, groups in sourced for g in groups for rs in g.agents.values() for r in rs]
    rows = []
    for source, groups in sourced:
        for g in groups:
            ck = checkpoint_info(g, source.selection)
            agent_stats = {a: seed_stats(g.agents.get(a, []), final_steps) for a in AGENTS}
            improvements = {}
            for key, agent, ref, _ in IMPROVEMENTS:
                reference = ck["score"] if ref == "checkpoint" else agent_stats[ref]["mean"]
                improvements[key] = relative(agent_stats[agent]["mean"], reference)
            rows.append({"source": source.label, "env_id": g.env_id, "game": game_name(g.env_id),
                         "context": g.context, "checkpoint": ck, "agents": agent_stats, "improvements": improvements})
    window = window_text([r.last_step for r in compared], final_steps)
    return table_4_4_md(rows, window, several=len(sourced) > 1), rows, window


def table_4_4_md(rows: list[dict], window: str, several: bool) -> str:
    """Table 4.4 and Fig. 4.2's improvements from their rows (table_4_4.json): a committed folder redraws from them."""
    md = [f"# Table 4.4: agent performance (mean game score over each run's {window}; "
          "mean ± std (ddof 1) over seeds, n = seeds)\n",
          "A Memento agent's gain = the same mean of its episodic return (game score minus its start state's "
          "score): what it adds to the Memento states it starts from.\n"]
    head = "| folder " * several + "| game | context | start checkpoint (score @ step) | " + " | ".join(
        LABEL[a] for a in AGENTS) + " |"
    md += [head, "|---" * (head.count("|") - 1) + "|"]
    for row in rows:
        cells = [fmt_checkpoint(row["checkpoint"]), *(fmt_stat(row["agents"][a], a in MEMENTO_AGENTS) for a in AGENTS)]
        md.append(f"| {row['source']} " * several + f"| {row['game']} | {row['context']} | " + " | ".join(cells) + " |")
    md.append("\n## Fig. 4.2: relative improvement\n")
    head = "| folder " * several + "| game | context | " + " | ".join(h for *_, h in IMPROVEMENTS) + " |"
    md += [head, "|---" * (head.count("|") - 1) + "|"]
    for row in rows:
        cells = []
        for key, agent, ref, _ in IMPROVEMENTS:
            n_ref = None if ref == "checkpoint" else row["agents"][ref]["n"]
            cells.append(fmt_rel(row["improvements"][key], row["agents"][agent]["n"], n_ref))
        md.append(f"| {row['source']} " * several + f"| {row['game']} | {row['context']} | " + " | ".join(cells) + " |")
    md.append("\n(agent - reference) / |reference| of the means, n = seeds of each; the checkpoint's score is a "
              "moving average of its run's training games (best.pt: the best one, train_state.best_score; another "
              "file: the one at its step), the others are final-window means.")
    return "\n".join(md) + "\n"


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


def table_4_5(sourced: list[tuple[Source, list[Chain]]], final_steps: int) -> tuple[str, list[dict], str]:
    runs = [r for _, chain_list in sourced for ch in chain_list for g in ch.groups
            for r in g.agents.get("memento_pnn", [])]
    rows = []
    for source, chain_list in sourced:
        for ch in chain_list:
            ck = checkpoint_info(ch.root, source.selection)
            entries = [{"context": 1, "mean": ck["score"], "std": None, "n": 1 if ck["score"] is not None else 0,
                        "score_window_games": ck["score_window_games"], "best": ck["best"], "source": ck["file"]}]
            for g in ch.groups:
                s = seed_stats(g.agents.get("memento_pnn", []), final_steps)
                entries.append({"context": g.context, "mean": s["mean"], "std": s["std"], "n": s["n"],
                                "gain": s["gain"], "seeds": s["seeds"]})
            for prev, e in zip([None, *entries], entries):
                e["improvement_vs_previous"] = relative(e["mean"], prev["mean"]) if prev else None
            rows.append({"source": source.label, "env_id": ch.env_id, "game": game_name(ch.env_id),
                         "contexts": entries})
    window = window_text([r.last_step for r in runs], final_steps)
    return table_4_5_md(rows, window, several=len(sourced) > 1), rows, window


def table_4_5_md(rows: list[dict], window: str, several: bool) -> str:
    """Table 4.5 from its rows (table_4_5.json)."""
    md = ["# Table 4.5: Memento-PNN per context (context 1: the base checkpoint's best moving average of games; "
          f"context k >= 2: mean game score over column k's {window}, mean ± std (ddof 1) over seeds, n = seeds)\n"]
    head = "| folder " * several + "| game | context | game score | vs context k-1 |"
    md += [head, "|---" * (head.count("|") - 1) + "|"]
    for row in rows:
        entries = row["contexts"]
        for prev, e in zip([None, *entries], entries):
            if e["context"] == 1:
                games = e["score_window_games"]
                score = fmt(e["mean"]) + ((f" (best {games}-game average)" if e["best"] else
                                           f" ({games}-game average at its step)") if games else "")
            else:
                score = fmt_stat(e, gain=True)
            rel = fmt_rel(e["improvement_vs_previous"], e["n"], prev["n"]) if prev else "—"
            md.append(f"| {row['source']} " * several + f"| {row['game']} | {e['context']} | {score} | {rel} |")
    return "\n".join(md) + "\n"


# ----- curves ----------------------------------------------------------------------------------------------------
def band(runs: list[Run], points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int] | None:
    """Mean and std (ddof 1; NaN for one seed) over seeds of the smoothed score on a common grid of the runs' own
    steps (NaN past a run's end: a run still going counts where it has data), and the number of seeds."""
    curves = [r.smoothed for r in runs if len(r.smoothed)]
    if not curves:
        return None
    hi = max(c[-1, 0] for c in curves)
    lo = min(c[0, 0] for c in curves)
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    values = np.stack([np.where((grid >= c[0, 0]) & (grid <= c[-1, 0]), np.interp(grid, c[:, 0], c[:, 1]), np.nan)
                       for c in curves])
    with warnings.catch_warnings():  # grid points with fewer than 2 seeds get no std, silently
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(values, 0), np.nanstd(values, 0, ddof=1), len(curves)


def chosen_base(ch: Chain, base_runs: list[Run], source: Source) -> Run | None:
    """The base seed the compared agents start from: pipeline.json's selection, else the chain's parent run."""
    names = {r.name: r for r in base_runs}
    for name in source.chosen_base:
        if name in names:
            return names[name]
    parent = ch.root.parent
    return parent if parent is not None and parent.agent == "base" else None


def draw_chain(ax, ch: Chain, base_runs: list[Run], chosen: Run | None, agents: tuple[str, ...], points: int,
               title: str) -> None:
    others = [r for r in base_runs if r is not chosen and len(r.smoothed)]
    for i, r in enumerate(others):  # the other base seeds, faint: they are not what the agents continue
        ax.plot(r.smoothed[:, 0], r.smoothed[:, 1], color=COLOR["base"], lw=0.8, alpha=0.35,
                label=f"Base, other seeds (n={len(others)})" if i == 0 else None)
    if chosen is not None and len(chosen.smoothed):
        ax.plot(chosen.smoothed[:, 0], chosen.smoothed[:, 1], color=COLOR["base"], lw=2.2,
                label=f"Base {chosen.name} (chosen, n=1)")
        start = chosen.checkpoints.get(ch.root.parent_file) if ch.root.parent is chosen else None
        if start is not None and start.step is not None:  # the checkpoint the compared agents start from
            y = start.score if start.score is not None else np.interp(start.step, *chosen.smoothed.T)
            ax.plot([start.step], [y], "o", color=COLOR["base"], ms=5,
                    label=f"start checkpoint: {ch.root.parent_file} at {fmt_steps(start.step)} steps")
    for g in ch.groups:
        start = ch_offset(g)
        ax.axvline(start, color="gray", lw=1)
        ax.text(start, 0.01, f" context {g.context}", transform=ax.get_xaxis_transform(), va="bottom", fontsize=8,
                color="gray")
        for a in agents:
            b = band(g.agents.get(a, []), points)
            if b is None:
                continue
            x, mean, std, n = b
            # one colour per agent, one line style per context: a context's runs may go on past the next one's start
            style = ("-", "--", ":", "-.")[(g.context - 1) % 4]
            ax.plot(x + start, mean, color=COLOR[a], lw=1.6, ls=style, label=f"{LABEL[a]}, context {g.context} "
                                                                              f"(n={n} seed{'s' * (n > 1)})")
            if n > 1:
                ax.fill_between(x + start, mean - std, mean + std, color=COLOR[a], alpha=0.2, lw=0)
    ax.set_xlabel("agent steps (start checkpoint's step + the run's own steps)")
    ax.set_ylabel("smoothed game score")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=7)
    ax.grid(alpha=0.3)


def plot_panels(path: Path, panels: list[tuple], agents: tuple[str, ...], points: int) -> None:
    """One figure, one panel per (chain, base runs, chosen base, title), side by side with a shared y axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(9 if len(panels) == 1 else 6.5 * len(panels), 4.8),
                             sharey=True, squeeze=False)
    for ax, (ch, base_runs, chosen, title) in zip(axes[0], panels):
        draw_chain(ax, ch, base_runs, chosen, agents, points, title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def ch_offset(g: Group) -> float:
    runs = [r for rs in g.agents.values() for r in rs]
    return runs[0].offset if runs else 0.0


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text.replace("NoFrameskip-v4", "")).strip("_")


# ----- main ------------------------------------------------------------------------------------------------------
def write_text(path: Path, text: str) -> None:
    from memento_env import atomic_write

    atomic_write(path, lambda f: f.write(text.encode()))


def previous_files(out: Path) -> list[str]:
    """The files the last report into `out` wrote (its manifest), to remove those not written again."""
    try:
        files = json.loads((out / MANIFEST).read_text()).get("files", [])
    except (OSError, json.JSONDecodeError, AttributeError):
        return []
    return [f for f in files if isinstance(f, str) and Path(f).name == f and f != MANIFEST]


def whole_game_inputs(sources: list[Source], files: tuple[str, ...]) -> list[tuple[str, Path]]:
    items = [(s.label, s.whole_games) for s in sources if s.whole_games is not None]
    seen = {p.resolve() for _, p in items}
    for f in map(Path, files):
        if not f.is_file():
            raise ReportError(f"--whole-games {f}: file not found")
        if f.resolve() in seen:
            continue
        seen.add(f.resolve())
        label = f.resolve().parent.name
        if any(label == x for x, _ in items):
            label = f"{label}/{f.name}"
        items.append((label, f))
    return items


def write_tables(out: Path, sources: list[Source], final_steps: int) -> tuple[list[str], list, list, list[str]]:
    """Table 4.4 and 4.5 (md + json) of all sources, one row per source and group; the files, groups, chains and
    the missing-or-incomplete lines."""
    several = len(sources) > 1
    missing, sourced_groups, sourced_chains, written = [], [], [], []
    for s in sources:
        groups, _ = place(s.runs)
        for r in s.runs:
            if not r.offset_known:
                s.missing.append(f"{r.name}: its start checkpoint's own parent is not among the runs "
                                 f"(x offset counts only the last checkpoint's steps)")
        missing += [f"{s.label}: {m}" if several else m for m in s.missing]
        sourced_groups.append((s, groups))
        sourced_chains.append((s, chains(groups)))
    source_list = [{"label": s.label, "paths": [str(p) for p in s.inputs]} for s in sources]
    tables = [("table_4_4", table_4_4(sourced_groups, final_steps))]
    if any(chain_list for _, chain_list in sourced_chains):
        tables.append(("table_4_5", table_4_5(sourced_chains, final_steps)))
    for stem, (md, rows, window) in tables:
        write_text(out / f"{stem}.md", md + missing_md(missing))
        write_text(out / f"{stem}.json", json.dumps({"final_steps": final_steps, "window": window,
                                                      "sources": source_list, "rows": rows, "missing": missing},
                                                     indent=2) + "\n")
        written += [f"{stem}.md", f"{stem}.json"]
    return written, sourced_groups, sourced_chains, missing


def missing_md(missing: list[str]) -> str:
    return ("\n## Missing or incomplete\n\n" + "\n".join(f"- {m}" for m in missing) + "\n") if missing else ""


def seed_lengths(stem: str, rows: list[dict]) -> list[int]:
    """The compared runs' lengths in agent steps, from a table's rows (a table_*.json written before it held its
    window's text)."""
    stats_of = ([a for row in rows for a in row["agents"].values()] if stem == "table_4_4" else
                [e for row in rows for e in row["contexts"][1:]])
    return [seed["last_step"] for a in stats_of for seed in a["seeds"].values()]


def redraw_tables(folder: Path, out: Path) -> tuple[list[str], list[str]]:
    """A committed pipeline folder without its run folders: Table 4.4 and 4.5 from the rows of its table_4_4.json
    and table_4_5.json, as report.py wrote them from the runs (issue 43.4); the files written, and a line for each
    table of an earlier format (before its rows named their source), whose committed markdown stands."""
    written, kept = [], []
    for stem, render in (("table_4_4", table_4_4_md), ("table_4_5", table_4_5_md)):
        path = folder / f"{stem}.json"
        if not path.is_file():
            continue
        try:
            table = json.loads(path.read_text())
            if "sources" not in table:
                kept.append(f"{path}: written by an earlier report.py (no sources field), its {stem}.md stands, "
                            f"not redrawn")
                continue
            window = table.get("window") or window_text(seed_lengths(stem, table["rows"]), table["final_steps"])
            md = render(table["rows"], window, several=len(table["sources"]) > 1)
            md += missing_md(table.get("missing", []))
        except json.JSONDecodeError as e:
            raise ReportError(f"{path}: not JSON ({e.msg} at line {e.lineno}), expected a table written by "
                              f"report.py") from None
        except (KeyError, TypeError, IndexError, AttributeError) as e:
            raise ReportError(f"{path}: field {e} missing or malformed, expected a table written by report.py") \
                from None
        write_text(out / f"{stem}.md", md)
        written.append(f"{stem}.md")
        if out.resolve() != folder.resolve():
            write_text(out / f"{stem}.json", path.read_text())
            written.append(f"{stem}.json")
    return written, kept


def write_curves(out: Path, sourced_chains: list[tuple[Source, list[Chain]]], points: int) -> list[str]:
    """Fig. 4.3 (and 4.4 for K >= 3) per source and chain; with several sources also one side-by-side figure."""
    several = len(sourced_chains) > 1
    written, panels_by_env = [], defaultdict(list)
    for s, chain_list in sourced_chains:
        base_by_env = defaultdict(list)
        for r in s.runs:
            if r.agent == "base":
                base_by_env[r.env_id].append(r)
        for ch in chain_list:
            same_env = [c for c in chain_list if c.env_id == ch.env_id]
            suffix = (f"__{slug(s.label)}" if several else "") + (
                f"_{same_env.index(ch) + 1}" if len(same_env) > 1 else "")
            base_runs = base_by_env[ch.env_id]
            chosen = chosen_base(ch, base_runs, s)
            who = f" — {s.label}" if several else ""
            name = f"curves_{slug(ch.env_id)}{suffix}.png"
            plot_panels(out / name, [(ch, base_runs, chosen, f"{game_name(ch.env_id)}: base and continued agents "
                                                            f"(Fig. 4.3){who}")], AGENTS, points)
            written.append(name)
            panels_by_env[ch.env_id].append((ch, base_runs, chosen, f"{s.label}: {game_name(ch.env_id)}"))
            if len(ch.groups) >= 2:  # Fig. 4.4: the Memento-PNN over its contexts
                name = f"contexts_{slug(ch.env_id)}{suffix}.png"
                plot_panels(out / name, [(ch, base_runs, chosen, f"{game_name(ch.env_id)}: Memento-PNN over "
                                                                f"{len(ch.groups) + 1} contexts (Fig. 4.4){who}")],
                            ("memento_pnn",), points)
                written.append(name)
    for env_id, panels in panels_by_env.items():  # the sources side by side, one panel each, on one y axis
        if several and len(panels) > 1:
            name = f"curves_{slug(env_id)}__side_by_side.png"
            plot_panels(out / name, panels, AGENTS, points)
            written.append(name)
    return written


def remove_stale(out: Path, written: list[str]) -> list[str]:
    """Remove what the last report into `out` wrote (its manifest) and this one did not; then the new manifest."""
    removed = []
    for name in previous_files(out):
        if name not in written and (out / name).is_file():
            (out / name).unlink()
            removed.append(name)
    write_text(out / MANIFEST, json.dumps({"written_by": "report.py", "files": written}, indent=2) + "\n")
    return removed


def report(args: Args) -> dict:
    check_numbers(args, {"final_steps": (1, None, True), "grid_points": (2, None, True),
                         "bootstrap_resamples": (1, None, True)})
    if not args.paths and not args.whole_games:
        raise ReportError("no folder given, expected a pipeline folder or run folders (or --whole-games FILE)")
    sources = find_sources(args.paths)
    label_sources(sources, args.label)
    whole_games = [(label, path, read_whole_games(path))  # checked before anything is written
                   for label, path in whole_game_inputs(sources, args.whole_games)]
    sweeps = [Path(p) for p in args.paths if sweep_games(Path(p))]
    # one sweep folder: the combined report goes into it (as a pipeline folder's report goes into that folder)
    out = sweeps[0] if not args.out and len(args.paths) == 1 and sweeps else output_folder(
        args, sources, [p for _, p, _ in whole_games])
    if args.pool and len(sources) > 1:
        sources = [pooled(sources)]
    runless = []  # a committed results folder: its tables and whole games redraw, its curves need the run folders
    for s in sources:
        read_runs(s)
        if not s.runs:
            runless.append(s.root)
    if runless and not whole_games and not any((f / "table_4_4.json").is_file() for f in runless):
        raise ReportError(f"{'; '.join(map(str, runless))}: no run folders with args.json, no table_4_4.json and no "
                          f"whole_games.json, expected a pipeline folder, run folders or --whole-games FILE")
    sources = [s for s in sources if s.runs]
    out.mkdir(parents=True, exist_ok=True)
    written, missing, groups = [], [], []
    if sources:
        written, groups, sourced_chains, missing = write_tables(out, sources, args.final_steps)
        written += write_curves(out, sourced_chains, args.grid_points)
    for folder in runless if not sources else []:  # beside run folders its tables would overwrite theirs
        tables, kept = redraw_tables(folder, out)
        written += tables
        missing += kept
        redrawn = " and ".join(f for f in tables if f.endswith(".md"))
        games = any(p == folder / "whole_games.json" for _, p, _ in whole_games)
        missing.append(f"{folder}: no run folders (not committed): "
                       + (f"{redrawn} redrawn from the rows of its json; " if redrawn else "no table redrawn; ")
                       + "the curves need the run folders, not redrawn"
                       + ("; the whole-game tables redrawn from whole_games.json" if games else ""))
    if sources:
        missing += [f"{f}: no run folders (not committed), not reported beside run folders: report it alone"
                    for f in runless]
    if whole_games:
        written += write_whole_games(out, whole_games, args.bootstrap_resamples, args.bootstrap_seed)
    # without the run folders nothing this report did not write is stale: the committed files stay
    removed = remove_stale(out, written) if not runless else []
    return {"out": out, "written": written, "removed": removed, "missing": missing,
            "runs": sum(len(s.runs) for s in sources), "groups": sum(len(g) for _, g in groups),
            "sources": len(sources), "whole_games": len(whole_games)}


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv, description=__doc__.split("\n\n")[0])
    try:
        result = report(args)
    except (ReportError, ValueError, OSError) as e:  # one-line errors, also pnn's CheckpointError
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None
    except KeyError as e:  # args.json / pipeline.json / a checkpoint without a field this report reads
        raise SystemExit(f"error: field {e} missing in a run's files, expected files of ppo_pnn_memento.py / "
                         f"pipeline.py") from None
    print(f"report of {plural(result['runs'], 'run')} ({plural(result['groups'], 'group')} of compared agents) "
          f"from {plural(result['sources'], 'source')}"
          + (f" and {plural(result['whole_games'], 'whole-game file')}" if result["whole_games"] else "")
          + f" -> {result['out']}:")
    for name in result["written"]:
        print(f"  {result['out'] / name}")
    if result["removed"]:
        print(f"removed (written by an earlier report, not now): {', '.join(result['removed'])}")
    if result["missing"]:
        print("missing or incomplete:")
        for m in result["missing"]:
            print(f"  {m}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
