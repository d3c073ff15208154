"""``make demo`` on a fresh clone: what it flies exists and is valid, its story comes first."""

from __future__ import annotations

import re

from groundstation.tables import load_table

from .helpers import REPO


def _demo_recipe() -> list[str]:
    lines = (REPO / "Makefile").read_text().splitlines()
    start = lines.index(next(ln for ln in lines if ln.startswith("demo:")))
    recipe = []
    for ln in lines[start + 1 :]:
        if not ln.startswith("\t"):
            break
        recipe.append(ln.strip())
    return recipe


def test_the_demo_tells_its_story_before_flying() -> None:
    recipe = _demo_recipe()
    first_fly = next(i for i, ln in enumerate(recipe) if " fly " in ln)
    story = " ".join(recipe[:first_fly])
    for needle in ("thesis-table1.csv", "hover", "stays on the ground", "square.csv"):
        assert needle in story, needle
    after = " ".join(recipe[first_fly:])
    assert "--dashboard" in after and "picture" in after and "groundstation sim" in after


def test_the_demo_tables_exist_and_are_valid() -> None:
    tables = set(re.findall(r"fly (tables/\S+\.csv) --sim", "\n".join(_demo_recipe())))
    assert tables == {"tables/thesis-table1.csv", "tables/square.csv"}
    for t in tables:
        assert load_table(REPO / t).rows
    # table 1 stays below the simulated hover power (what the story says), square above it
    assert max(r.power_pct for r in load_table(REPO / "tables/thesis-table1.csv").rows) < 50
    assert max(r.power_pct for r in load_table(REPO / "tables/square.csv").rows) > 50
