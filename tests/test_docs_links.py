"""Every relative link in README.md and docs/ (and benchmarks/README.md) points at a file that exists, and every
#anchor at a heading of that file, as GitHub renders heading anchors (issue 42)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmarks" / "README.md"]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")  # [text](target)
CODE = re.compile(r"```.*?```", re.S)  # fenced blocks hold commands, not links


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped (hyphens and underscores kept), spaces to '-'."""
    text = re.sub(r"[`*]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    found, seen = set(), {}
    for line in CODE.sub("", page.read_text()).splitlines():
        if (m := re.match(r"#{1,6} (.+)", line)):
            a = anchor(m[1])
            n = seen.get(a, 0)
            seen[a] = n + 1
            found.add(a if n == 0 else f"{a}-{n}")  # a repeated heading gets -1, -2, ...
    return found


def test_anchor_follows_githubs_rule():
    assert anchor("MinAtar Breakout, K = 3, on the same bases (2026-12-20)") == \
        "minatar-breakout-k--3-on-the-same-bases-2026-12-20"
    assert anchor("`pipeline.py`") == "pipelinepy"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(page):
    broken = []
    for target in LINK.findall(CODE.sub("", page.read_text())):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, fragment = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no file {dest.relative_to(ROOT) if dest.is_relative_to(ROOT) else dest}")
        elif fragment and dest.suffix == ".md" and fragment not in anchors(dest):
            broken.append(f"{target}: no heading with anchor #{fragment} in {dest.relative_to(ROOT)}")
    assert broken == [], "\n".join(broken)
