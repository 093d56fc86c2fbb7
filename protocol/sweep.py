"""protocol/sweep.py — several pipelines as one command, side by side: one per game (pipeline.py --env-ids A B C, in
<out>/<game>, then report.py over <out> writes one combined table), or one per base seed (pipeline.py --replicates
--base-seeds 1 2 3 4 5, in <out>/base_s<seed>: bases as replicates, then replicates.py <out> reports them).

    python pipeline.py --env-ids AsterixNoFrameskip-v4 PhoenixNoFrameskip-v4 --contexts 3 --base-seeds 1 2 3 \
        --seeds 1 2 3 --baselines --launcher slurm --parallel 64 --out runs/thesis
    python -m protocol.sweep --env-ids ... # the same: pipeline.py's flags

<out>/sweep.json (replicates_sweep.json) records each game (replicate): its folder, its pipeline's command and how it ended
(a replicate whose base did not plateau: "left_out"; a sweep of replicates none of which is left exits 3). Rerunning
the same command continues every game (each pipeline continues on its own). With --preregistration FILE
(preregistration.py) the replicate sweep refuses to start when the file is invalid or disagrees with the flags, runs
the planned base seeds in order (--games-at-once at a time), starts no new base once the stopping rule is met (N
plateaued, or M tried), and records the file's path and sha256 in replicates_sweep.json and every base's
pipeline.json. A second sweep into the same --out adds its games (the
games of another --contexts, say), and `report.py <out>` reports all of them. Ctrl-C forwards one SIGINT to each
game's pipeline, which stops its stages, and exits 130.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

if not __package__:  # run by path (as pipeline.py's stage commands do): import the project from its root
    sys.path[0] = str(Path(__file__).resolve().parents[1])

from protocol import pipeline_plan as plan
from protocol import preregistration

FORMAT_VERSION = 1
SWEEP_ONLY = ("env_ids", "games_at_once", "out", "env_id", "replicates")  # set per game, never passed through
LEFT_OUT = 3  # pipeline.py's exit code when --require-plateau left every stage after the bases out


def game_folder(env_id: str) -> str:
    return env_id.replace("/", "_")


def cli_flags(args, defaults, prefix: str = "--") -> list[str]:
    """The flags that make tyro parse `defaults` into `args` (only the fields that differ; nested dataclasses as
    --field.subfield, the way tyro names them)."""
    flags = []
    for f in dataclasses.fields(args):
        value, default = getattr(args, f.name), getattr(defaults, f.name)
        name = f.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            flags += cli_flags(value, default, f"{prefix}{name}.")
        elif value == default:
            continue
        elif isinstance(value, bool):
            flags.append(f"{prefix}{name}" if value else f"{prefix}no-{name}")
        elif isinstance(value, tuple):
            flags += [f"{prefix}{name}", *map(str, value)]
        else:  # --flag=value: a value that starts with -- (--train-args) stays a value
            flags.append(f"{prefix}{name}={value}")
    return flags


def game_argv(args: plan.Args, env_id: str, out: Path) -> list[str]:
    """pipeline.py's command line of one game of the sweep."""
    game = dataclasses.replace(args, **{k: getattr(plan.Args(), k) for k in SWEEP_ONLY})
    return [sys.executable, str(plan.ROOT / "pipeline.py"), "--env-id", env_id, "--out", str(out),
            *cli_flags(game, plan.Args())]


def replicate_folder(seed: int) -> str:
    return f"base_s{seed}"


def replicate_argv(args: plan.Args, seed: int, out: Path) -> list[str]:
    """pipeline.py's command line of one replicate: one base seed, its compared agents trained once with its seed,
    the plateau premise required."""
    one = dataclasses.replace(args, **{k: getattr(plan.Args(), k) for k in SWEEP_ONLY}, base_seeds=(seed,),
                              seeds=(seed,), require_plateau=True)
    return [sys.executable, str(plan.ROOT / "pipeline.py"), "--env-id", args.env_id, "--out", str(out),
            *cli_flags(one, plan.Args())]


def read_sweep(path: Path) -> dict:
    if not path.is_file():
        return {"format_version": FORMAT_VERSION, "created_at": plan.now(), "games": {}}
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise plan.PipelineError(f"{path}: not readable JSON ({e})")
    if record.get("format_version") != FORMAT_VERSION:
        raise plan.PipelineError(f"{path}: field 'format_version' is {record.get('format_version')}, expected "
                                     f"{FORMAT_VERSION}")
    return record


def run_sweep(args: plan.Args) -> int:
    """One pipeline per game of --env-ids."""
    if args.preregistration:
        raise plan.PipelineError(f"--preregistration {args.preregistration} with --env-ids: expected --replicates (a "
                                 f"pre-registration plans one game's bases)")
    out = Path(args.out or f"runs/sweep__{int(time.time())}")
    if out.exists() and not out.is_dir():
        raise plan.PipelineError(f"--out {out}: is a file, expected a folder")
    folders = {g: out / game_folder(g) for g in args.env_ids}
    if len(set(folders.values())) < len(folders):
        raise plan.PipelineError(f"--env-ids {' '.join(args.env_ids)}: two games share a folder name")
    for g, folder in folders.items():  # every game's flags and folder, before anything starts
        game = dataclasses.replace(args, env_id=g, env_ids=(), out=str(folder))
        plan.check_args(game)
        plan.check_stage_flags(game)
        plan.load_record(folder, g)
    commands = {g: game_argv(args, g, folder) for g, folder in folders.items()}
    return run_pipelines(args, out, folders, commands, "sweep.json", plan.REPORT)


Planner = Callable[[dict[str, int | None], int], tuple[list[str], str | None]]  # (outcomes, free slots) -> start, stop


def in_order(keys: list[str]) -> Planner:
    """Every key in turn, whatever the others' outcomes."""
    return lambda outcomes, slots: ([g for g in keys if g not in outcomes][:max(slots, 0)], None)


def planned_order(args: plan.Args, argv: list[str] | None) -> tuple[preregistration.Preregistration, tuple[int, ...]]:
    """The pre-registration and the seeds to try in order: its planned ones, or --base-seeds when given (a prefix of
    them); a file that is invalid or disagrees with the flags stops here, before anything starts."""
    prereg = preregistration.load(args.preregistration)
    given = sys.argv[1:] if argv is None else argv
    order = args.base_seeds if any(a == "--base-seeds" or a.startswith("--base-seeds=") for a in given) else (
        prereg.base_seeds)
    problems = preregistration.check_against(prereg, dataclasses.replace(args, base_seeds=order))
    if problems:
        raise plan.PipelineError(f"--preregistration {args.preregistration}: the flags disagree with it: "
                                 f"{'; '.join(problems)}")
    return prereg, order


def stopping_rule(prereg: preregistration.Preregistration, order: tuple[int, ...]) -> Planner:
    """The pre-registered stopping rule over the replicate pipelines' exit codes (0: plateaued and done, 3: left
    out); after any other exit no new base starts (its outcome is not known: rerun to continue)."""
    def planner(outcomes: dict[str, int | None], slots: int) -> tuple[list[str], str | None]:
        failed = [g for g, rc in outcomes.items() if rc not in (None, 0, LEFT_OUT)]
        if failed:
            return [], f"base seed {failed[0]} ended with exit {outcomes[failed[0]]}: no new base starts"
        known = {int(g): None if rc is None else rc == 0 for g, rc in outcomes.items()}
        step = preregistration.next_seeds(prereg, known, slots, order)
        return [str(s) for s in step.start], step.stop
    return planner


def run_replicates(args: plan.Args, argv: list[str] | None = None) -> int:
    """One pipeline per base seed of --base-seeds (--replicates): bases as replicates; with --preregistration, the
    planned seeds in order under its stopping rule."""
    out = Path(args.out or f"runs/{args.env_id.replace('/', '_')}__replicates__{int(time.time())}")
    if out.exists() and not out.is_dir():
        raise plan.PipelineError(f"--out {out}: is a file, expected a folder")
    prereg, order = planned_order(args, argv) if args.preregistration else (None, args.base_seeds)
    folders = {str(b): out / replicate_folder(b) for b in order}
    plan.check_stage_flags(args)
    for folder in folders.values():
        plan.load_record(folder, args.env_id)
    commands = {str(b): replicate_argv(args, b, folders[str(b)]) for b in order}
    if prereg is None:
        return run_pipelines(args, out, folders, commands, "replicates_sweep.json", plan.ROOT / "replicates.py")
    print(f"pre-registration {prereg.path} (sha256 {prereg.sha256[:12]}): base seeds in order "
          f"{' '.join(map(str, order))}, until {prereg.plateaued_bases_needed} plateaued or "
          f"{prereg.max_bases_tried} tried", flush=True)
    return run_pipelines(args, out, folders, commands, "replicates_sweep.json", plan.ROOT / "replicates.py",
                         stopping_rule(prereg, order), prereg.path)


def run_pipelines(args: plan.Args, out: Path, folders: dict[str, Path], commands: dict[str, list[str]],
                  record_name: str, report_script: Path, planner: Planner | None = None,
                  prereg_path: str | None = None) -> int:
    """Run the pipelines side by side (--games-at-once), record each in <out>/<record_name>, then the report.
    planner: which pipelines start next (default: every one, in turn); only those it starts are recorded."""
    at_once = args.games_at_once or (1 if args.launcher == "local" else len(folders))
    if args.dry_run:  # the pipelines that would start first
        first = (planner or in_order(list(folders)))({}, at_once if planner else len(folders))[0]
        return max((subprocess.run(commands[g]).returncode for g in first), default=0)
    out.mkdir(parents=True, exist_ok=True)
    path = out / record_name
    record = read_sweep(path)
    if prereg_path is not None:
        preregistration.record_in(record, prereg_path)
    for g, folder in folders.items() if planner is None else ():
        record["games"].setdefault(g, {}).update({"out": folder.name, "argv": commands[g], "status": "pending"})
    planner = planner or in_order(list(folders))
    save = lambda: plan.write_json_atomic(path, record | {"updated_at": plan.now()})  # noqa: E731
    save()
    what = "games" if record_name == "sweep.json" else "replicates (base seeds)"
    print(f"sweep {out}: {len(folders)} {what}, {at_once} at a time", flush=True)
    running, outcomes, interrupts, forwarded = {}, {}, [], {}

    def forward(g: str):
        """One SIGINT per signal so far to game g's pipeline (its own process group)."""
        while forwarded.get(g, 0) < len(interrupts):
            forwarded[g] = forwarded.get(g, 0) + 1
            try:
                os.killpg(running[g][0].pid, signal.SIGINT)
            except ProcessLookupError:
                pass

    def on_signal(signum, frame):
        interrupts.append(signum)
        for g in list(running):
            forward(g)
        print(f"\nstop requested: forwarded to {len(running)} game pipeline(s), waiting for them", file=sys.stderr,
              flush=True)

    def start(g: str):
        proc = subprocess.Popen(commands[g], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})

        def copy_output():
            for line in proc.stdout:
                print(f"[{folders[g].name}] {line}", end="", flush=True)

        reader = threading.Thread(target=copy_output, daemon=True)
        reader.start()
        record["games"].setdefault(g, {}).update({"out": folders[g].name, "argv": commands[g], "status": "running",
                                                  "started_at": plan.now()})
        save()
        return proc, reader

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    stop = None
    try:
        while True:
            starting, stop = ([], stop) if interrupts else planner(outcomes, at_once - len(running))
            for g in starting:
                running[g], outcomes[g] = start(g), None
                forward(g)  # a signal that came while it was starting reaches it too
            if not running:
                break
            for g, (proc, reader) in list(running.items()):
                if proc.poll() is None:
                    continue
                reader.join()
                del running[g]
                rc = outcomes[g] = proc.returncode
                status = ("done" if rc == 0 else "interrupted" if rc == 130 else "left_out" if rc == LEFT_OUT
                          else "failed")
                ended = {"status": status, "returncode": rc, "finished_at": plan.now()}
                record["games"][g].update(ended)
                record["games"][g].setdefault("history", []).append(ended)
                save()
                print(f"==> [{folders[g].name}] {status} (exit {rc}): {folders[g] / 'pipeline.json'}", flush=True)
            time.sleep(0.2)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for proc, reader in running.values():  # only after an error in this process
            proc.send_signal(signal.SIGINT)
            proc.wait()
            reader.join()
    if prereg_path is not None:
        record["preregistration"]["stop"] = stop
        save()
    return finish_sweep(args, out, folders, record, record_name, report_script, bool(interrupts), stop)


def finish_sweep(args: plan.Args, out: Path, folders: dict[str, Path], record: dict, record_name: str,
                 report_script: Path, interrupted: bool, stop: str | None) -> int:
    """The sweep's summary, its report and its exit code (130 interrupted, 1 a failure, 3 no replicate left)."""
    statuses = {g: record["games"][g]["status"] for g in folders if g in record["games"]}
    print("\nsweep summary:", flush=True)
    for g, status in statuses.items():
        print(f"  {g}: {status} ({folders[g]})", flush=True)
    if stop is not None:
        print(f"  no further base started: {stop}", flush=True)
    if interrupted:
        print(f"interrupted: rerun the same command (with --out {out}) to continue", flush=True)
        return 130
    if any(s not in ("done", "left_out") for s in statuses.values()):
        print(f"failed games: see their pipeline.json and logs/; rerun the same command (with --out {out})",
              flush=True)
        return 1
    replicates = record_name == "replicates_sweep.json"
    if args.report:
        # replicates.py reports one context at a time: each of 2..K (report.py reads every context at once)
        contexts = range(2, args.contexts + 1) if replicates and args.contexts > 2 else [2]
        for k in contexts:
            result = subprocess.run([sys.executable, str(report_script), str(out),
                                     *(["--context", str(k)] if k > 2 else [])])
            if result.returncode != 0:
                print(f"warning: {report_script.name} failed", file=sys.stderr, flush=True)
    if replicates and "done" not in statuses.values():
        print(f"no replicate is left: every base seed was left out (no plateau within --base-timesteps "
              f"{args.base_timesteps:,})", flush=True)
        return LEFT_OUT
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m protocol.sweep --env-ids ...` or `--replicates ...`: the same as pipeline.py with those flags."""
    try:
        args = plan.parse_args(argv, __doc__.split("\n\n")[0])
        if not (args.env_ids or args.replicates):
            raise plan.PipelineError("sweep.py runs several pipelines: expected --env-ids or --replicates (one game: "
                                     "pipeline.py)")
        return run_sweep(args) if args.env_ids else run_replicates(args, argv)
    except (plan.PipelineError, ValueError) as e:
        raise SystemExit(f"error: {' '.join(str(e).split())}") from None


if __name__ == "__main__":
    sys.exit(main())
