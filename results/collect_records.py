"""Copy one finished replicate's records out of a sweep folder into results/, self-contained (issue 41: commit each
base as it finishes): pipeline.json, whole_games*.json, every whole-game, buffer and selection summary, the base
run's plateau checks (from its latest.pt), each run's compact curve, its `analyze.py` folder (`analysis/`, if
written there), and nothing heavy (no checkpoint, buffer or run folder). Absolute paths of this machine become
relative: the interpreter -> python, the repository's scripts -> their names, the sweep folder -> nothing (paths
relative to the replicate's folder); numbers are untouched.

    python analyze.py runs/seaquest_prereg/base_s10 --parts transfer     # optional: writes base_s10/analysis/
    python results/collect_records.py runs/seaquest_prereg base_s10 results/minatar/seaquest_prereg
"""
import json
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import replicates  # noqa: E402  (compact_curve: the same 50 points replicates.py commits)


def relative(text: str, sweep: Path, replicate: Path) -> str:
    # the checkout the sweep ran from (a worktree of the recorded commit), whose scripts its commands name
    tree = subprocess.run(["git", "-C", str(sweep), "rev-parse", "--show-toplevel"], capture_output=True,
                          text=True).stdout.strip() or str(ROOT)
    for prefix, to in ((sys.executable, "python"), (str(replicate.resolve()) + "/", ""),
                       (str(sweep.resolve()) + "/", ""), (tree + "/", ""), (str(ROOT) + "/", "")):
        text = text.replace(prefix, to)
    return text


def main(sweep: str, name: str, out: str) -> None:
    sweep, out = Path(sweep), Path(out)
    replicate, target = sweep / name, out / name
    record = json.loads((replicate / "pipeline.json").read_text())
    sweep_record = sweep / "replicates_sweep.json"
    games = json.loads(sweep_record.read_text())["games"] if sweep_record.is_file() else {}
    left_out = any(g.get("out") == name and g.get("status") == "left_out" for g in games.values())
    unfinished = [s for s, r in record["stages"].items() if r["status"] not in ("done", "left_out")]
    if unfinished and not left_out:  # a base left out by the plateau rule has records too (an exclusion)
        raise SystemExit(f"error: {replicate}/pipeline.json: stages {', '.join(unfinished)} are not done, expected a "
                         f"finished replicate")
    files = [replicate / "pipeline.json", *replicate.glob("whole_games*.json"),
             *replicate.glob("buffers/*.summary.json"), *replicate.glob("whole_games/*.summary.json"),
             *replicate.glob("selections/*.json"), *replicate.glob("analysis/*.md"),
             *replicate.glob("analysis/*.json")]
    figures = sorted(replicate.glob("analysis/*.png"))  # analyze.py's figures, copied as they are
    for f in files + figures:
        dest = target / f.relative_to(replicate)
        dest.parent.mkdir(parents=True, exist_ok=True)
        if f in figures:
            dest.write_bytes(f.read_bytes())
        else:
            dest.write_text(relative(f.read_text(), sweep, replicate))
    files += figures
    checks = {}
    for run in sorted(replicate.glob("runs/c1_base_s*/latest.pt")):
        state = torch.load(run, map_location="cpu", weights_only=True)["train_state"]
        checks[run.parent.name] = {"plateau_step": state.get("plateau_step"), "checks": state.get("plateau_checks")}
    (target / "plateau_checks.json").write_text(json.dumps(checks, indent=1) + "\n")
    for run in sorted(replicate.glob("runs/*/metrics.jsonl")):  # each run's training curve in 50 points
        curve = replicates.compact_curve(run)
        if curve is not None:
            path = out / "curves" / name / f"{run.parent.name}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(curve) + "\n")
            files.append(path)
    if sweep_record.is_file():  # the sweep's record of every seed tried so far (the stopping rule's input)
        (out / "replicates_sweep.json").write_text(relative(sweep_record.read_text(), sweep, replicate))
    print(f"{replicate} -> {target}: {len(files) + 1} files")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__.split("\n\n")[1].strip())
    main(*sys.argv[1:])
