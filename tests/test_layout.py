"""The lean layout (issue 31) as properties of the source: the imports between the project's modules form no
circle and the shared layer imports no backend. Sizes are goals, not tests a fork must pass: benchmarks/line_budget.py
prints them."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = {p.stem: p for p in ROOT.glob("*.py")}


def project_imports(path: Path) -> set[str]:
    """Every project module `path` imports, at its top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return {m for m in found if m in MODULES and m != path.stem}


def test_the_imports_form_no_circle_and_the_shared_layer_imports_no_backend():
    graph = {m: project_imports(p) for m, p in MODULES.items()}
    assert graph["memento_env"] == set()  # the backends build on it; game_backends.py picks one
    for backend in ("atari_env", "minatar_env", "gym_env"):
        assert graph[backend] <= {"memento_env"}, backend
    assert "pipeline" not in graph["sweep"]  # the pipeline uses the sweep, the sweep the plan below both

    def reaches(start: str, goal: str, seen: set) -> bool:
        return any(n == goal or (n not in seen and not seen.add(n) and reaches(n, goal, seen)) for n in graph[start])

    circles = sorted(m for m in graph if reaches(m, m, set()))
    assert circles == [], f"modules on an import circle: {circles}"
