"""The layout (issues 31 and 42) as properties of the source: the root holds the scripts a user runs and nothing else,
each folder of internals says what it holds, imports go one way between them (the table below), and no module is on
an import circle. Sizes are goals, not tests a fork must pass: benchmarks/line_budget.py prints them."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENTRY_SCRIPTS = {"ppo_pnn_memento", "evaluate_memento_buffer", "pnn", "memento_env",  # the design card's four
                 "pipeline", "report", "replicates", "analyze"}
# who may import whom: an entry script or a folder of internals -> the units it may import (besides itself)
MAY_IMPORT = {
    "memento_env": set(),  # the Memento env's contract: every backend builds on it
    "cli": set(),
    "pnn": {"memento_env"},
    "games": {"memento_env"},
    "reporting": {"memento_env"},
    "training": {"cli", "memento_env", "pnn"},
    "evaluation": {"cli", "memento_env", "pnn", "games"},
    "ppo_pnn_memento": {"cli", "games", "memento_env", "pnn", "training"},
    "evaluate_memento_buffer": {"cli", "evaluation", "games", "memento_env", "pnn"},
    "analyze": {"cli", "evaluation", "memento_env", "pnn"},
    "report": {"cli", "memento_env", "pnn", "reporting"},
    # the protocol runs the trainer and the evaluator (and reads their Args); neither of them imports it
    "protocol": {"cli", "evaluate_memento_buffer", "evaluation", "games", "memento_env", "pnn", "ppo_pnn_memento",
                 "reporting", "training"},
    "replicates": {"cli", "protocol", "reporting"},
    "pipeline": {"protocol"},
}
FOLDERS = sorted(set(MAY_IMPORT) - ENTRY_SCRIPTS)


def modules() -> dict[str, Path]:
    """Every module of the project by its import name: the root's scripts and the folders' modules."""
    found = {p.stem: p for p in ROOT.glob("*.py")}
    for folder in FOLDERS:
        found |= {f"{folder}.{p.stem}": p for p in (ROOT / folder).glob("*.py") if p.stem != "__init__"}
    return found


MODULES = modules()


def unit(module: str) -> str:
    """The entry script or folder a module belongs to."""
    return module.split(".")[0]


def project_imports(path: Path) -> set[str]:
    """Every project module `path` imports, at its top or inside a function (`from games import atari_env` and
    `from games.atari_env import x` both name games.atari_env)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in found if m in MODULES}


GRAPH = {m: project_imports(p) - {m} for m, p in MODULES.items()}


def test_the_root_holds_the_entry_scripts_only():
    assert {p.stem for p in ROOT.glob("*.py")} == ENTRY_SCRIPTS
    folders = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert folders == set(FOLDERS), "a folder of internals without its row in MAY_IMPORT, or a row without a folder"


def test_each_folder_says_in_its_init_what_it_holds_and_names_each_module():
    for folder in FOLDERS:
        init = ROOT / folder / "__init__.py"
        tree = ast.parse(init.read_text())
        doc = ast.get_docstring(tree)
        assert doc and len(tree.body) == 1, f"{init}: a docstring and nothing else"
        for module in (ROOT / folder).glob("*.py"):
            if module.stem != "__init__":
                assert re.search(rf"\b{module.name}\b", doc), f"{init} does not name {module.name}"


def test_imports_go_one_way_between_the_entry_scripts_and_the_folders():
    wrong = sorted(f"{m} imports {n}" for m, imported in GRAPH.items() for n in imported
                   if unit(n) != unit(m) and unit(n) not in MAY_IMPORT[unit(m)])
    assert wrong == [], wrong
    # the table itself goes one way: no unit may reach itself through the others
    def reaches(start: str, goal: str, seen: set) -> bool:
        return any(n == goal or (n not in seen and not seen.add(n) and reaches(n, goal, seen))
                   for n in MAY_IMPORT[start])
    assert [u for u in MAY_IMPORT if reaches(u, u, set())] == []


def test_the_modules_form_no_import_circle():
    def reaches(start: str, goal: str, seen: set) -> bool:
        return any(n == goal or (n not in seen and not seen.add(n) and reaches(n, goal, seen)) for n in GRAPH[start])

    circles = sorted(m for m in GRAPH if reaches(m, m, set()))
    assert circles == [], f"modules on an import circle: {circles}"
