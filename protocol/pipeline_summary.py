"""protocol/pipeline_summary.py — how a pipeline ends: the summary of its stages, whole_games.json (per context) from
the whole-game stages, and the headline (each agent's whole-game mean, the paired differences, what the budget
shows). p: the pipeline (pipeline.Pipeline).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from protocol.pipeline_plan import (REPORT, WHOLE_GAME_AGENTS, Stage, read_train_state, train_name, whole_game_output,
                                    whole_games_json, write_json_atomic)


def whole_game_stages(p) -> list[Stage]:
    return [s for s in p.stages if s.kind == "whole_game"]

def write_whole_games(p, context: int = 2) -> Path:
    """whole_games.json (context 2; whole_games_c<k>.json for k >= 3): every whole-game agent's per-game scores
    by seed, with the checkpoints' sha256 and the seeds that keep the test games apart from the buffer, selection
    and probe games (report.py and replicates.py read it)."""
    from memento_env import MementoBuffer

    agents: dict[str, dict] = {}
    stages = [s for s in whole_game_stages(p) if s.context == context]
    for stage in stages:
        out = whole_game_output(stage.agent, stage.seed, stage.context)
        prov = MementoBuffer.load(p.out / out).metadata["provenance"]
        seed = str(stage.seed if stage.seed is not None else best_seed_of_base(p))
        entry = agents.setdefault(stage.agent, {"seeds": {}, "checkpoints": {}, "column_shares": {},
                                                "command": {}})
        entry["seeds"][seed] = [float(x) for x in prov["episodes"]["score"]]
        entry["checkpoints"][seed] = prov["checkpoint_sha256"]
        entry["command"][seed] = p.rec(stage.name).get("command")
        steps = np.asarray(prov["episodes"].get("column_steps") or [], float)
        if steps.size:
            entry["column_shares"][seed] = (steps.sum(0) / max(steps.sum(), 1.0)).tolist()
    ordered = {a: agents[a] for a in WHOLE_GAME_AGENTS if a in agents}
    data = {"env_id": p.args.env_id, "eval_seed": p.args.whole_game_seed,
            "buffer_seeds": [p.args.buffer_seed], "select_seed": p.args.select_seed,
            "probe_game_seeds": p.record["seeds"]["probe_games"], "games_per_seed": p.args.whole_games,
            "commit": p.code["commit"], "dirty": p.code["dirty"],
            "stage_commits": sorted({str(p.rec(s.name).get("code", {}).get("commit"))
                                     for s in stages}), "context": context,
            "base_checkpoint": p.record["selections"].get("c1", {}).get("checkpoint"), "agents": ordered}
    path = p.out / whole_games_json(context)
    write_json_atomic(path, data)
    return path

def best_seed_of_base(p) -> int:
    chosen = p.record["selections"]["c1"]["chosen"]
    return int(chosen.rsplit("_s", 1)[1])

def summary(p, actions: dict[str, str], interrupted: bool) -> int:
    counts: dict[str, list[str]] = {}
    for s in p.stages:
        status, action = p.rec(s.name)["status"], actions.get(s.name)
        label = ("skipped (done before)" if action == "skip" else
                 "recorded (had finished)" if action == "recorded" else
                 f"{'resumed' if action == 'resume' else 'ran'}, done" if status == "done" else
                 "failed" if status == "failed" else
                 "left out (no plateaued base, --require-plateau)" if status == "left_out" else
                 "interrupted" if action else "not started")
        counts.setdefault(label, []).append(s.name)
    print("\nsummary:", flush=True)
    for label, names in counts.items():
        print(f"  {label}: {', '.join(names)}", flush=True)
    for c, sel in p.record["selections"].items():
        k = int(c[1:])
        if k >= p.args.contexts:  # the last context's pick starts nothing (a longer rerun would use it)
            continue
        if k == 1 and "selected" not in sel:  # --require-plateau left every base out
            print(f"  no checkpoint for context 2: {sel['rule']}", flush=True)
            continue
        if k == 1:
            pick = sel["selected"][sel["chosen"]]
            why = (f"mean {pick['mean']:.2f} [{pick['ci95'][0]:.2f}, {pick['ci95'][1]:.2f}] over "
                   f"{pick['n_games']} selection games; optimistic as the max over candidates and seeds")
        else:
            why = f"its Memento-PNN best_score {sel['best_scores'][sel['chosen']]:.2f}, a training-curve maximum"
        print(f"  checkpoint that context {k + 1} starts from: {sel['checkpoint']} ({why})", flush=True)
    print(f"  pipeline.json: {p.out / 'pipeline.json'}", flush=True)
    if interrupted:
        print(f"interrupted: rerun the same command (with --out {p.out}) to continue", flush=True)
        return 130
    if any(p.rec(s.name)["status"] == "failed" for s in p.stages):
        print(f"failed stages: see {p.out / 'logs'}; rerun the same command (with --out {p.out}) after "
              f"fixing them", flush=True)
        return 1
    if any(p.rec(s.name)["status"] == "left_out" for s in p.stages):
        print(f"no base seed plateaued within --base-timesteps {p.args.base_timesteps:,}: the stages after "
              f"the bases were left out (--require-plateau; exit 3)", flush=True)
        return 3
    for k in sorted({s.context for s in whole_game_stages(p)}):
        print(f"  whole games of context {k}: {write_whole_games(p, k)}", flush=True)
    if p.args.report:
        result = subprocess.run([p.python, str(REPORT), str(p.out)])
        if result.returncode != 0:
            print("warning: report.py failed", file=sys.stderr, flush=True)
        elif (p.out / "headline.json").is_file():
            print_headline(p)
    return 0

def print_headline(p) -> None:
    """The answer, after the paths: each agent's whole-game mean with its CI, Memento-PNN's paired differences
    against the controls, the best agent, the wall time, and what a budget of this size can show."""
    source = json.loads((p.out / "headline.json").read_text())["sources"][0]
    agents = source["agents"]
    print(f"\nheadline (whole games from the real start, mean [95% CI], every seed on the same games; what each "
          f"agent is: the legend of {p.out / 'whole_games.md'}):", flush=True)
    for name, a in agents.items():
        low, high = a["mean"]["ci95"]
        print(f"  {name:24s} {a['mean']['value']:7.2f} [{low:.2f}, {high:.2f}]  ({a['n_seeds']} seed(s) x "
              f"{a['n_games'] // max(a['n_seeds'], 1)} games)", flush=True)
    for d in (source.get("paired_differences") or {}).values():
        if d is not None:
            print(f"  {d['x']} - {d['y']}: {d['value']:+.2f} [{d['ci95'][0]:+.2f}, {d['ci95'][1]:+.2f}] (paired, "
                  f"{d['n_seeds']} seed(s))", flush=True)
    best = max(agents, key=lambda n: agents[n]["mean"]["value"])
    wall = sum(p.rec(s.name).get("wall_s", 0.0) for s in p.stages)
    print(f"  best agent: {best}; stage wall time {wall / 60:.1f} min in all", flush=True)
    c1 = p.record["selections"].get("c1", {})
    steps = c1.get("checkpoint_agent_steps") or read_train_state(p.out / c1["checkpoint"])["global_step"]
    argv = p.rec(train_name(2, "memento_pnn", p.args.seeds[0])).get("argv") or []
    budget = int(argv[argv.index("--total-timesteps") + 1]) if "--total-timesteps" in argv else None
    ratio = budget / steps if budget and steps else None
    plateaued = (c1.get("plateau_steps") or {}).get(c1.get("chosen")) is not None  # the base the agents start from
    base = "plateaued" if plateaued else "did not plateau"
    if ratio is None or ratio < 0.6 or not plateaued:
        print(f"  what this can show: the compared agents trained {ratio or 0:.2f}x the base checkpoint's agent "
              f"steps (the thesis: 0.6x-2.8x) from a base that {base}; at such a budget the numbers test the "
              f"machinery, not the thesis's claim (a Memento-PNN below its controls is expected here, not a "
              f"broken install); docs/results.md has the experiments", flush=True)
    else:
        print(f"  what this can show: compared agents at {ratio:.2f}x the plateaued base's steps, "
              f"{len(p.args.seeds)} seed(s) from one base (base variance is in no CI: pipeline.py --replicates "
              f"makes the bases the replicates)", flush=True)
