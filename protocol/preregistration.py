"""protocol/preregistration.py — a replicate experiment's plan, fixed before it runs: the game and the design flags,
the base seeds in the order they are tried and the stopping rule, the agents, the primary and secondary contrasts,
the test, the correction, alpha, the exclusion rule and what we expect. A TOML file (read with the stdlib's tomllib):

    expectation = '''Memento-PNN above the capacity-matched fresh network: the laterals transfer the base's
    features to the plateau states (Breakout K = 2 at 1.0x: +1.95, t [-2.39, +6.29] over 5 bases).'''

    [design]                     # each must equal pipeline.py's flag of the same name (check_against)
    env_id = "MinAtar/Breakout-v1"
    contexts = 2
    base_timesteps = 8_000_000   # the cap of each base run (it stops at its plateau)
    context_budget_multiple = 1.0
    baselines = true
    train_args = "--num-envs 16 --num-steps 128 --num-minibatches 4 --update-epochs 4"
    context_train_args = ""
    eval_args = "--num-envs 16"
    eval_episodes = 1000
    select_episodes = 100
    whole_games = 200
    whole_game_seed = 1000

    [seeds]
    base_seeds = [7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22]   # tried in this order
    plateaued_bases_needed = 8   # stop starting bases once this many plateaued ...
    max_bases_tried = 16         # ... or this many were tried

    [analysis]
    agents = ["base_final", "memento_score", "pnn_normal", "fresh_memento_score", "fresh_memento_wide_score",
              "random_column_pnn_score", "memento_pnn_score"]
    primary = [["memento_pnn_score", "fresh_memento_wide_score"], ["memento_pnn_score", "random_column_pnn_score"]]
    secondary = [["memento_pnn_score", "base_final"]]
    test = "sign-flip exact paired over bases"
    correction = "holm"
    alpha = 0.05
    exclusion = "only the plateau rule"

Optional [design] keys (compared when given): whole_game_args, probe_args, context_timesteps, buffer_seed,
select_seed, probe_seed. `pipeline.py --replicates --preregistration FILE` refuses to start when the file is invalid or
disagrees with its flags, runs the planned seeds in order under the stopping rule and records the file's sha256 in
replicates_sweep.json and every base's pipeline.json; `replicates.py` reports the primary contrasts first and lists
every departure from the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shlex
import tomllib
from dataclasses import dataclass
from pathlib import Path

from protocol.pipeline_plan import BASELINE_AGENTS

TEST = "sign-flip exact paired over bases"
CORRECTION = "holm"
# the pipeline flags that fix the design: pipeline_plan.Args field -> its type (a bool is no int here)
DESIGN = {"env_id": str, "contexts": int, "base_timesteps": int, "context_budget_multiple": float, "baselines": bool,
          "train_args": str, "context_train_args": str, "eval_args": str, "eval_episodes": int,
          "select_episodes": int, "whole_games": int, "whole_game_seed": int}
DESIGN_OPTIONAL = {"whole_game_args": str, "probe_args": str, "context_timesteps": int, "buffer_seed": int,
                   "select_seed": int, "probe_seed": int}
FLAG_STRINGS = ("train_args", "context_train_args", "eval_args", "whole_game_args", "probe_args")


class PreregistrationError(ValueError):
    pass


@dataclass(frozen=True)
class Preregistration:
    path: str
    sha256: str
    design: dict  # pipeline_plan.Args field -> the planned value
    base_seeds: tuple[int, ...]  # tried in this order
    plateaued_bases_needed: int  # N: stop once N bases plateaued
    max_bases_tried: int  # M: or once M were tried
    agents: tuple[str, ...]
    primary: tuple[tuple[str, str], ...]  # (X, Y): X - Y
    secondary: tuple[tuple[str, str], ...]
    test: str
    correction: str
    alpha: float
    exclusion: str
    expectation: str

    @property
    def env_id(self) -> str:
        return self.design["env_id"]


def sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# ----- reading ------------------------------------------------------------------------------------------------------
def _field(path, table: dict, name: str, kind, where: str, required: bool = True):
    """table[name] checked against kind (float accepts an int; bool is no int), or a one-line error naming it."""
    key = f"{where}.{name}" if where else name
    if name not in table:
        if required:
            raise PreregistrationError(f"{path}: field '{key}' is missing, expected {_kind(kind)}")
        return None
    value = table[name]
    ok = (isinstance(value, bool) if kind is bool else isinstance(value, (int, float)) and not isinstance(value, bool)
          if kind is float else isinstance(value, kind) and not isinstance(value, bool))
    if not ok:
        raise PreregistrationError(f"{path}: field '{key}' is {value!r}, expected {_kind(kind)}")
    return float(value) if kind is float else value


def _kind(kind) -> str:
    return {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list",
            dict: "a table"}[kind]


def _pairs(path, table: dict, name: str, agents: tuple[str, ...], required: bool) -> tuple[tuple[str, str], ...]:
    value = _field(path, table, name, list, "analysis", required) or []
    for i, pair in enumerate(value):
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(a, str) for a in pair)):
            raise PreregistrationError(f"{path}: field 'analysis.{name}[{i}]' is {pair!r}, expected a pair of agent "
                                       f"names [X, Y] (the contrast X - Y)")
        for a in pair:
            if a not in agents:
                raise PreregistrationError(f"{path}: field 'analysis.{name}[{i}]' names {a!r}, expected one of "
                                           f"'analysis.agents' ({', '.join(agents)})")
    if required and not value:
        raise PreregistrationError(f"{path}: field 'analysis.{name}' is empty, expected at least one contrast")
    return tuple(tuple(p) for p in value)


def load(path: str | Path) -> Preregistration:
    """The pre-registration at `path`, checked field by field (PreregistrationError: one line naming the field)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PreregistrationError(f"{path}: not found, expected a pre-registration (TOML, preregistration.py)"
                                   ) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise PreregistrationError(f"{path}: not readable TOML ({' '.join(str(e).split())})") from None
    tables = {t: _field(path, raw, t, dict, "") for t in ("design", "seeds", "analysis")}
    design = {k: _field(path, tables["design"], k, kind, "design") for k, kind in DESIGN.items()}
    for k, kind in DESIGN_OPTIONAL.items():
        if (v := _field(path, tables["design"], k, kind, "design", required=False)) is not None:
            design[k] = v
    unknown = sorted(set(tables["design"]) - set(DESIGN) - set(DESIGN_OPTIONAL))
    if unknown:
        raise PreregistrationError(f"{path}: field 'design.{unknown[0]}' is not a design flag, expected one of "
                                   f"{', '.join([*DESIGN, *DESIGN_OPTIONAL])}")
    for k in FLAG_STRINGS:
        try:
            shlex.split(design.get(k, ""))
        except ValueError as e:
            raise PreregistrationError(f"{path}: field 'design.{k}' is {design[k]!r}, expected shell syntax ({e})"
                                       ) from None
    seeds_table = tables["seeds"]
    seeds = _field(path, seeds_table, "base_seeds", list, "seeds")
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds) or len(set(seeds)) < len(
            seeds):
        raise PreregistrationError(f"{path}: field 'seeds.base_seeds' is {seeds!r}, expected a non-empty list of "
                                   f"distinct integers (the order they are tried in)")
    needed = _field(path, seeds_table, "plateaued_bases_needed", int, "seeds")
    most = _field(path, seeds_table, "max_bases_tried", int, "seeds")
    if not 1 <= needed <= most <= len(seeds):
        raise PreregistrationError(f"{path}: fields 'seeds.plateaued_bases_needed' {needed} and "
                                   f"'seeds.max_bases_tried' {most}: expected 1 <= needed <= tried <= "
                                   f"{len(seeds)} (the planned seeds)")
    a = tables["analysis"]
    agents = _field(path, a, "agents", list, "analysis")
    if not agents or not all(isinstance(x, str) and x for x in agents):
        raise PreregistrationError(f"{path}: field 'analysis.agents' is {agents!r}, expected a list of agent names")
    agents = tuple(agents)
    primary, secondary = _pairs(path, a, "primary", agents, True), _pairs(path, a, "secondary", agents, False)
    if set(primary) & set(secondary):
        raise PreregistrationError(f"{path}: field 'analysis.secondary' repeats a primary contrast "
                                   f"{sorted(set(primary) & set(secondary))[0]}, expected each contrast in one family")
    test, correction = _field(path, a, "test", str, "analysis"), _field(path, a, "correction", str, "analysis")
    if test != TEST:
        raise PreregistrationError(f"{path}: field 'analysis.test' is {test!r}, expected {TEST!r}")
    if correction != CORRECTION:
        raise PreregistrationError(f"{path}: field 'analysis.correction' is {correction!r}, expected {CORRECTION!r}")
    alpha = _field(path, a, "alpha", float, "analysis")
    if not 0 < alpha < 1:
        raise PreregistrationError(f"{path}: field 'analysis.alpha' is {alpha}, expected a number in (0, 1)")
    texts = {k: _field(path, t, k, str, w) for k, t, w in (("exclusion", a, "analysis"), ("expectation", raw, ""))}
    for k, v in texts.items():
        if not v.strip():
            raise PreregistrationError(f"{path}: field '{'analysis.' if k == 'exclusion' else ''}{k}' is empty, "
                                       f"expected text")
    return Preregistration(str(path), sha256(path), design, tuple(seeds), needed, most, agents, primary, secondary,
                           test, correction, alpha, texts["exclusion"], texts["expectation"])


# ----- against the pipeline's flags ---------------------------------------------------------------------------------
def _as_dict(args) -> dict:
    return dataclasses.asdict(args) if dataclasses.is_dataclass(args) else dict(args)


def design_disagreements(prereg: Preregistration, args) -> list[str]:
    """Each design flag whose value in `args` (pipeline_plan.Args or a pipeline.json's 'args') differs from the plan;
    flag strings compare as words (whitespace aside)."""
    args, out = _as_dict(args), []
    for k, planned in prereg.design.items():
        given = args.get(k)
        if k in FLAG_STRINGS and isinstance(given, str):
            same = shlex.split(given) == shlex.split(planned)
        elif isinstance(planned, float):  # 1 and 1.0 are the same multiple
            same = isinstance(given, (int, float)) and not isinstance(given, bool) and float(given) == planned
        else:
            same = given == planned
        if not same:
            out.append(f"--{k.replace('_', '-')} is {given!r}, the pre-registration's 'design.{k}' is {planned!r}")
    controls = tuple(args.get("controls") or BASELINE_AGENTS)
    if prereg.design.get("baselines") and set(controls) != set(BASELINE_AGENTS):  # baselines = every control
        out.append(f"--controls is {' '.join(controls)}, the pre-registration's 'design.baselines' = true trains "
                   f"every control ({' '.join(BASELINE_AGENTS)})")
    return out


def check_against(prereg: Preregistration, args) -> list[str]:
    """The disagreements between the plan and a replicate sweep's flags: every design flag, and the base seeds, which
    must be an in-order prefix of the planned order."""
    out = design_disagreements(prereg, args)
    seeds = list(_as_dict(args).get("base_seeds") or ())
    if seeds != list(prereg.base_seeds[:len(seeds)]):
        out.append(f"--base-seeds {' '.join(map(str, seeds))} is not a prefix of the planned order "
                   f"{' '.join(map(str, prereg.base_seeds))} ('seeds.base_seeds')")
    return out


# ----- the stopping rule --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Next:
    start: tuple[int, ...]  # seeds to start now, in the planned order
    stop: str | None  # why no more seeds will start; None while more may


def next_seeds(prereg: Preregistration, outcomes: dict[int, bool | None], slots: int,
               order: tuple[int, ...] | None = None) -> Next:
    """The stopping rule: the seeds of `order` (default: the planned ones) in order until N plateaued, at most M
    tried. outcomes: every seed started so far -> True (plateaued), False (did not), None (running). A seed starts
    only while the plateaued and running ones are fewer than N, so never more than N plateau."""
    order = prereg.base_seeds if order is None else order
    plateaued = sum(v is True for v in outcomes.values())
    running = sum(v is None for v in outcomes.values())
    needed, most = prereg.plateaued_bases_needed, prereg.max_bases_tried
    start, tried = [], len(outcomes)
    for seed in (s for s in order if s not in outcomes):
        if len(start) >= slots or plateaued + running + len(start) >= needed or tried + len(start) >= most:
            break
        start.append(seed)
    stop = None
    if plateaued >= needed:
        stop = f"rule met: {plateaued} bases plateaued (needed {needed}) after {tried} tried"
    elif not start and not running:
        left = [s for s in order if s not in outcomes]
        stop = (f"{tried} bases tried (at most {most}), {plateaued} plateaued of the {needed} needed" if tried >= most
                else f"the given seeds are all tried ({tried} of at most {most}), {plateaued} plateaued of the "
                     f"{needed} needed" if not left else None)
    return Next(tuple(start), stop)


def record_in(record: dict, path: str | Path) -> None:
    """Record the file's path and sha256 in a pipeline.json or replicates_sweep.json; an earlier, different sha256
    stays in 'preregistration_history' (a departure that replicates.py lists)."""
    entry = {"path": str(path), "sha256": sha256(path)}
    history = record.setdefault("preregistration_history", [])
    if not history or {k: history[-1].get(k) for k in entry} != entry:
        history.append(dict(entry))
    record["preregistration"] = entry


# ----- departures ---------------------------------------------------------------------------------------------------
def plateaued(seed: int, entry: dict, record: dict | None) -> bool | None:
    """Did this base plateau? From its pipeline.json's selection when it got that far, else its sweep status."""
    c1 = ((record or {}).get("selections") or {}).get("c1") or {}
    steps = c1.get("plateau_steps") or {}
    if f"c1_base_s{seed}" in steps:
        return steps[f"c1_base_s{seed}"] is not None
    return {"done": True, "left_out": False}.get(entry.get("status"))


def _sha_departures(prereg: Preregistration, where: str, record: dict) -> list[str]:
    entries = record.get("preregistration_history") or ([record["preregistration"]] if record.get("preregistration")
                                                        else [])
    if not entries:
        return [f"{where} records no pre-registration (run without --preregistration)"]
    return [f"{where} records pre-registration sha256 {e.get('sha256', '?')[:12]} ({e.get('path')}), the file "
            f"{prereg.path} has {prereg.sha256[:12]}" for e in entries if e.get("sha256") != prereg.sha256]


def departures(prereg: Preregistration, sweep: dict, records: dict[int, dict]) -> list[str]:
    """Every way the run departed from the plan: a seed added beyond the plan, skipped, out of order or re-run; the
    stopping rule not followed or not reached; a base not finished; a design flag that differs; a recorded sha256 that
    is not the file's. sweep: replicates_sweep.json; records: base seed -> its pipeline.json (where there is one)."""
    out = _sha_departures(prereg, "replicates_sweep.json", sweep)
    games = {int(s): e for s, e in (sweep.get("games") or {}).items()}
    plan = list(prereg.base_seeds)
    for s in sorted(set(games) - set(plan)):
        out.append(f"seed {s} was run but is not in the planned order ('seeds.base_seeds')")
    ran = [s for s in plan if s in games]
    last = plan.index(ran[-1]) if ran else -1
    out += [f"seed {s} skipped: a seed after it in the planned order was run" for s in plan[:last + 1]
            if s not in games]
    started = sorted((e.get("started_at") or "", s) for s, e in games.items() if s in plan and e.get("started_at"))
    for (t1, a), (t2, b) in zip(started, started[1:]):
        if t1 < t2 and plan.index(a) > plan.index(b):
            out.append(f"seed {b} started after seed {a}, which comes later in the planned order")
    outcomes, stopped_at = {}, None
    for s in ran:  # replay the stopping rule in the planned order
        if stopped_at is not None:
            out.append(f"seed {s} was run after the stopping rule had stopped the sweep ({stopped_at})")
        outcomes[s] = plateaued(s, games[s], records.get(s))
        if outcomes[s] is None:
            out.append(f"seed {s} is {games[s].get('status')}: whether it plateaued is not known")
        elif outcomes[s] and games[s].get("status") != "done":
            out.append(f"seed {s} plateaued but its pipeline is {games[s].get('status')}: it is not in the statistics")
        rule = next_seeds(prereg, {k: v for k, v in outcomes.items() if v is not None}, 1)
        stopped_at = stopped_at or rule.stop
    if stopped_at is None and all(v is not None for v in outcomes.values()):
        out.append(f"the stopping rule is not reached: {sum(v is True for v in outcomes.values())} of "
                   f"{prereg.plateaued_bases_needed} bases plateaued after {len(outcomes)} of at most "
                   f"{prereg.max_bases_tried} tried")
    for s, e in sorted(games.items()):
        finals = [h.get("status") for h in e.get("history") or [] if h.get("status") in ("done", "left_out")]
        if len(set(finals)) > 1:
            out.append(f"seed {s} re-run: it ended {', then '.join(finals)}")
        record = records.get(s)
        if record is None:
            continue
        where = f"{e.get('out', f'base_s{s}')}/pipeline.json"
        starts = [a for a in (record.get("stages", {}).get(f"c1_base_s{s}", {}).get("attempts") or [])
                  if a.get("action") == "start"]
        if len(starts) > 1:
            out.append(f"seed {s}: its base run was started from scratch {len(starts)} times ({where})")
        out += [f"{where}: {d}" for d in design_disagreements(prereg, record.get("args") or {})]
        out += _sha_departures(prereg, where, record)
    return out
