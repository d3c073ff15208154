"""Preflight simulation: ``check TABLE --sim`` and the lockstep flight behind it."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.preflight import MAX_TOUCHDOWN_MPS, preflight
from groundstation.tables import load_table, parse_table

from .helpers import run_gs

TABLES = sorted((Path(__file__).parents[2] / "tables").glob("*.csv"))
HEADER = "power,angle_x,angle_y,angle_z,duration\n"


@pytest.mark.parametrize("path", TABLES, ids=lambda p: p.name)
def test_every_shipped_table_ends_gently_on_the_ground(path: Path) -> None:
    r = preflight(load_table(path))
    assert r.ok, r.problem()
    assert r.final_height_m == 0.0 and r.touchdown_mps <= 1.0


def test_a_table_that_ends_in_the_air_fails() -> None:
    table, _ = parse_table(HEADER + "60%,0,0,0,5\n")
    assert table is not None
    r = preflight(table)
    assert r.left_ground and not r.ends_on_ground and not r.ok
    assert r.max_height_m > 20.0 and r.final_height_m > 20.0
    assert r.touchdown_mps > 10.0  # what the disarm at the end would do
    problem = r.problem()
    assert problem is not None and "m up" in problem


def test_a_hard_landing_fails() -> None:
    table, _ = parse_table(HEADER + "60%,0,0,0,1.5\n35%,0,0,0,3\n")
    assert table is not None
    r = preflight(table)
    assert r.ends_on_ground and r.touchdown_mps > MAX_TOUCHDOWN_MPS and not r.ok


def test_below_hover_never_leaves_the_ground() -> None:
    table, _ = parse_table(HEADER + "40%,0,0,0,3\n")
    assert table is not None
    r = preflight(table)
    assert r.ok and not r.left_ground and r.max_height_m == 0.0
    assert "never leaves the ground" in r.summary()


async def test_check_sim_prints_the_flight_and_exits_1_when_it_ends_in_the_air(
    tmp_path: Path,
) -> None:
    bad = tmp_path / "up.csv"
    bad.write_text(HEADER + "60%,0,0,0,5\n")
    res = await run_gs("check", str(bad), "--sim")
    assert res.rc == 1, res.err
    assert "simulated: highest" in res.out and "touchdown" in res.out
    assert res.err.count("\n") == 1 and "ends" in res.err and str(bad) in res.err
    good = tmp_path / "hop.csv"
    good.write_text(HEADER + "54%,0,0,0,1\n46%,0,0,0,1\n49.5%,0,0,0,3\n45%,0,0,0,1\n")
    res = await run_gs("check", str(good), "--sim")
    assert res.rc == 0, res.err
    assert "simulated: highest" in res.out and res.err == ""
    res = await run_gs("check", str(bad))  # without --sim: the table itself is valid
    assert res.rc == 0
