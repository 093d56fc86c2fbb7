"""The line budgets of the lean layout, as a report (not a test a fork must pass): the trainer under 800 lines (it
reads like CleanRL's), no file over 1,000, no class over 300, no function over 100. Prints each module's size and
what exceeds its budget; exits 0 either way.

    python benchmarks/line_budget.py
"""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUDGETS = {"trainer": 800, "file": 1000, "class": 300, "function": 100}

over = []
packages = sorted(init.parent for init in ROOT.glob("*/__init__.py"))  # the folders of internals
for path in [*sorted(ROOT.glob("*.py")), *(p for pkg in packages for p in sorted(pkg.glob("*.py")))]:
    name = str(path.relative_to(ROOT))
    lines = path.read_text().splitlines()
    budget = BUDGETS["trainer"] if path.name == "ppo_pnn_memento.py" else BUDGETS["file"]
    print(f"{name:36s} {len(lines):6,} lines (budget {budget:,})")
    if len(lines) > budget:
        over.append(f"{name}: {len(lines)} lines > {budget}")
    for node in ast.walk(ast.parse("\n".join(lines))):
        size = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
        kind = "class" if isinstance(node, ast.ClassDef) else "function" if isinstance(node, ast.FunctionDef) else None
        if kind and size > BUDGETS[kind]:
            over.append(f"{name}: {kind} {node.name} {size} lines > {BUDGETS[kind]}")
print("\nover budget:" if over else "\nevery module within its budget")
for line in over:
    print(f"  {line}")
