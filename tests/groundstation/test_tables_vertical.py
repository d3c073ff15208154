"""Vertical rows in tables: ``land``, ``climb V``, ``H m`` (parsing, validation, what the
controller can fly, ``check --sim``) and one ``fly --sim`` of a height table end to end
through the real relay and quad-sim."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from groundstation.preflight import preflight
from groundstation.tables import RowKind, Table, VerticalAbility, load_table, parse_table
from shared.ids import Cmd, SetpointFlag, VerticalMode

from .helpers import TABLES, run_gs, write_table
from .test_sim import leftovers, run_in

HEADER = "power,angle_x,angle_y,angle_z,duration\n"
QUAD_SIM = VerticalAbility(1.5, 1.0, True)
BETAFLIGHT = VerticalAbility(
    lands=False, why_not="the controller cannot hold height (no climb_max)"
)


def table_of(body: str) -> Table:
    table, errors = parse_table(HEADER + body, "t.csv")
    assert table is not None, [str(e) for e in errors]
    return table


def errors_of(body: str) -> list[str]:
    table, errors = parse_table(HEADER + body, "t.csv")
    assert (table is None) == bool(errors)
    return [str(e) for e in errors]


def test_the_power_column_takes_land_climb_and_height() -> None:
    t = table_of(
        "3 m,0,0,0,5\nClimb -0.5,0,5,0,2\nclimb +1 m/s,0,0,0,1\n"
        "2.5m,0,0,10,2\n50%,0,0,0,1\nLAND,0,0,0,8\n"
    )
    kinds = [(r.kind, r.target) for r in t.rows]
    assert kinds == [
        (RowKind.HEIGHT, 3.0),
        (RowKind.CLIMB, -0.5),
        (RowKind.CLIMB, 1.0),
        (RowKind.HEIGHT, 2.5),
        (RowKind.POWER, 0.0),
        (RowKind.LAND, 0.0),
    ]
    assert [r.describe() for r in t.rows] == [
        "3 m",
        "climb -0.5",
        "climb 1",
        "2.5 m",
        "50 %",
        "land",
    ]
    sp = t.rows[1].setpoint()
    assert sp.cmd == Cmd.SETPOINT_V and sp.mode == VerticalMode.CLIMB and sp.target == -0.5
    assert sp.angle_y == 5.0 and sp.flags == SetpointFlag.ARM and sp.power == 1.0
    p = t.rows[4].setpoint()
    assert p.cmd == Cmd.SETPOINT and (p.power, p.mode) == (0.5, VerticalMode.POWER)
    assert t.extremes()["power"] == (50.0, 50.0)  # over the power rows only


def test_power_tables_parse_as_before() -> None:
    t = load_table(TABLES / "thesis-table1.csv")
    assert not t.vertical and all(r.kind == RowKind.POWER for r in t.rows)
    assert [r.setpoint().cmd for r in t.rows] == [Cmd.SETPOINT] * len(t.rows)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("climb x,0,0,0,1\n", "t.csv:2: power: climb 'x': not a number (m/s, e.g. climb -0.5)"),
        (
            "climb,0,0,0,1\n",
            "t.csv:2: power: 'climb': a climb row is 'climb V' (m/s, signed, e.g. climb -0.5)",
        ),
        ("climb 11,0,0,0,1\n", "t.csv:2: power: climb 11 m/s beyond ±10 m/s"),
        ("-1 m,0,0,0,1\n", "t.csv:2: power: -1 m outside 0..500 m (above the take-off point)"),
        ("x m,0,0,0,1\n", "t.csv:2: power: 'x m': a height row is 'H m' (e.g. 3 m)"),
        ("land,5,0,0,4\n", "t.csv:2: angle_x: a land row is level (the controller levels to land)"),
        ("3 m,0,0,0,0\n", "t.csv:2: duration: 0 s must be > 0"),
        ("3 m,0,40,0,1\n", "t.csv:2: angle_y: 40 deg beyond the maximum tilt ±30"),
    ],
)
def test_vertical_rows_are_validated_with_file_line_messages(body: str, message: str) -> None:
    assert errors_of(body) == [message]


def test_a_land_row_ends_the_table() -> None:
    errs = errors_of("3 m,0,0,0,5\nland,0,0,0,8\n3 m,0,0,0,1\n50,0,0,0,1\n")
    assert errs == ["t.csv:4: row: a land row (line 3) ends the table: nothing after it"]


def test_rows_the_controller_cannot_fly_are_named() -> None:
    t = table_of("50,0,0,0,1\n3 m,0,0,0,5\nclimb 2,0,0,0,1\nclimb -0.5,0,0,0,1\nland,0,0,0,8\n")
    assert [str(e) for e in t.refusals(QUAD_SIM)] == [
        (
            "t.csv:4: power: climb 2 m/s beyond the controller's limits (-1 .. 1.5 m/s: "
            "sink_max, climb_max)"
        )
    ]
    assert [str(e) for e in t.refusals(BETAFLIGHT)] == [
        "t.csv:3: power: 3 m: the controller cannot hold height (no climb_max)",
        "t.csv:4: power: climb 2: the controller cannot hold height (no climb_max)",
        "t.csv:5: power: climb -0.5: the controller cannot hold height (no climb_max)",
        "t.csv:6: power: land: the controller does not land itself (no descent_rate)",
    ]
    assert table_of("50,0,0,0,1\n").refusals(BETAFLIGHT) == []


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_height_table_passes_the_preflight_with_a_gentle_touchdown(seed: int) -> None:
    result = preflight(load_table(TABLES / "tilts-3m.csv"), seed)
    assert result.ok, result.problem()
    assert result.touchdown_mps <= 1.0 and result.ends_on_ground
    first, last = result.rows[0], result.rows[-1]
    assert 2.6 < first.end_m < 3.6 and last.what == "land" and last.landed


def test_a_land_row_too_short_for_its_height_is_refused() -> None:
    result = preflight(table_of("5 m,0,0,0,7\nland,0,0,0,3\n"), 1)
    assert not result.ok
    problem = result.problem()
    assert problem is not None and problem.startswith("line 3: the land row is too short")
    assert "give it at least" in problem


async def test_check_sim_reports_the_height_per_row(tmp_path: Path) -> None:
    table = write_table(tmp_path / "h.csv", "2 m,0,0,0,5\nland,0,0,0,8\n")
    res = await run_gs("check", str(table), "--sim")
    assert res.rc == 0, res.err
    assert "line 2    2 m          height 0.0 -> 2." in res.out, res.out
    assert "line 3    land         height 2." in res.out and "landed" in res.out
    short = write_table(tmp_path / "s.csv", "4 m,0,0,0,6\nland,0,0,0,2\n")
    res = await run_gs("check", str(short), "--sim")
    assert res.rc == 1 and "line 3: the land row is too short" in res.err, res.err


@pytest.mark.timeout(120)
async def test_fly_sim_flies_a_height_table_through_the_relay_and_lands(tmp_path: Path) -> None:
    """The real programs: groundstation -> UDP -> relay -> pty -> quad-sim; SETPOINT_V on
    the wire, the controller's landing ends the table (completed, not aborted)."""
    table = write_table(
        tmp_path / "h.csv", "2 m,0,0,0,5\n2 m,0,5,0,1\n2 m,0,-5,0,0.5\n2 m,0,0,0,1\nland,0,0,0,7\n"
    )
    logs = tmp_path / "logs"
    rc, out, err = await run_in(
        tmp_path, "fly", str(table), "--sim", "--log", str(logs), "--no-plot", timeout_s=100
    )
    assert rc == 0, out + err
    assert "\nflight report: completed (exit 0): took off" in out, out  # after the preflight
    (log,) = logs.glob("*-h.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    sps = [r for r in recs if r["type"] == "setpoint" and r.get("source") == "table"]
    assert {(r.get("mode"), r.get("target")) for r in sps[:50]} == {("height", 2.0)}
    land = [r for r in sps if r["flags"] == int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)]
    assert land and all(r["angle_x"] == r["angle_y"] == 0.0 for r in land)
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert "landed" in names and "abort" not in names
    truth = [json.loads(ln) for ln in (logs / (log.stem + "-truth.jsonl")).open()]
    assert 1.6 < max(r["pos"][2] for r in truth) < 2.8
    assert not truth[-1]["armed"] and truth[-1]["pos"][2] < 0.05
    assert not leftovers(tmp_path)
