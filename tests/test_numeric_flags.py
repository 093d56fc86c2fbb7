"""Every script refuses a numeric flag out of its range with one line that names the flag, and writes nothing
(issue 43.5): the check runs before any file is read or written, so the other arguments may name files that do not
exist."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CASES = [  # (the command after the interpreter, the flag the error must name)
    (["ppo_pnn_memento.py", "--env-id", "MinAtar/Breakout-v1", "--total-timesteps", "-100"], "--total-timesteps -100"),
    (["ppo_pnn_memento.py", "--env-id", "MinAtar/Breakout-v1", "--gamma", "1.5"], "--gamma 1.5"),
    (["evaluate_memento_buffer.py", "--checkpoint", "none.pt", "--output", "b.npz", "--num-episodes", "-5"],
     "--num-episodes"),
    (["pnn.py", "--columns", "0"], "--columns 0"),
    (["report.py", "runs", "--bootstrap-resamples", "0"], "--bootstrap-resamples 0"),
    (["replicates.py", "runs", "--bootstrap-resamples", "-1"], "--bootstrap-resamples -1"),
    (["analyze.py", "runs", "--transfer-games", "-1"], "--transfer-games -1"),
    (["pipeline.py", "--env-id", "MinAtar/Breakout-v1", "--whole-games", "-3"], "--whole-games -3"),
    (["-m", "protocol.select_checkpoint", "--run", "runs/r", "--output", "s.json", "--episodes", "-1"],
     "--episodes -1"),
    (["-m", "evaluation.column_selector", "--checkpoint", "none.pt", "--output", "p.pt", "--epsilon", "2"],
     "--epsilon 2"),
]


@pytest.mark.parametrize("argv, flag", CASES, ids=[" ".join(c[0][:2]) + " " + c[1] for c in CASES])
def test_a_number_out_of_range_is_a_one_line_error_and_nothing_is_written(tmp_path, argv, flag):
    (tmp_path / "runs").mkdir()
    script = argv if argv[0] == "-m" else [str(ROOT / argv[0]), *argv[1:]]
    run = subprocess.run([sys.executable, *script], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "WANDB_MODE": "disabled"})
    assert run.returncode != 0
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and flag in lines[0], run.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["runs"]  # nothing written
