"""Every reference in the repository's docs, code and data resolves inside a clone.

A fresh clone has no ``../shared/`` (the team's contract folder), no seed ``NOTES.md``,
no ``/work/...`` paths and no issue tracker: the docs say what they mean and point at
``docs/`` pages instead. This fails on a reference that a clone cannot follow.
"""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SUFFIXES = {".py", ".md", ".toml", ".json", ".yml", ".yaml", ".js", ".html", ".css", ".cfg"}
NAMES = {"Makefile", "Dockerfile"}
SKIP_DIRS = {
    ".git",
    ".venv",
    "build",
    ".mypy_cache",
    ".ruff_cache",
    ".pytest_cache",
    ".hypothesis",
    "flights",
    "artifacts",
    ".cache",
    "node_modules",
}
UNRESOLVABLE = re.compile(
    r"\.\./shared\b|\bshared/(?:spec|seed|vectors|data)/|/work/"
    r"|\bNOTES\.md\b|\bINTERFACES\.md\b|FLIGHTLOG_SCHEMA|\bissue \d+\b"
)


def _files() -> list[Path]:
    out = []
    for p in REPO.rglob("*"):
        rel = p.relative_to(REPO)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts):
            continue
        if p.is_file() and (p.suffix in SUFFIXES or p.name in NAMES):
            out.append(p)
    return out


def test_no_reference_points_outside_the_repository() -> None:
    me = Path(__file__).resolve()
    found = []
    for p in _files():
        if p.resolve() == me:
            continue
        for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace").split("\n"), 1):
            m = UNRESOLVABLE.search(line)
            if m:
                found.append(f"{p.relative_to(REPO)}:{n}: {m.group(0)!r}: {line.strip()[:90]}")
    assert not found, "references a clone does not have:\n" + "\n".join(found)
