"""Table parsing: every error kind with its line number, and a fuzzed parser."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.tables import TableInvalid, load_table, parse_table

from .helpers import TABLES, run_gs


def errors_of(text: str, max_tilt: float = 30.0) -> list[str]:
    table, errors = parse_table(text, "t.csv", max_tilt)
    assert (table is None) == bool(errors)
    return [str(e) for e in errors]


def test_thesis_table1_exactly() -> None:
    t = load_table(TABLES / "thesis-table1.csv")
    rows = [(r.power_pct, r.angle_x, r.angle_y, r.angle_z, r.duration) for r in t.rows]
    assert rows == [
        (20, 0, 0, 0, 2),
        (40, 0, 5, 0, 1),
        (40, 0, -5, 0, 1),
        (40, -5, 0, 0, 1),
        (40, 5, 0, 0, 1),
        (20, 0, 0, 0, 2),
    ]
    assert t.duration == 8
    assert t.row_at(0) == 0 and t.row_at(1.99) == 0 and t.row_at(2.0) == 1
    assert t.row_at(7.99) == 5 and t.row_at(8.0) is None


@pytest.mark.parametrize("name", sorted(p.name for p in TABLES.glob("*.csv")))
def test_shipped_tables_valid_and_commented(name: str) -> None:
    text = (TABLES / name).read_text()
    assert text.startswith("#"), "each shipped table says what it is for"
    load_table(TABLES / name)


def test_header_forms() -> None:
    text = "# c\n\n Power , ANGLE X,angle-y,Angle_Z, duration \n20%,0,0,0,2s\n"
    table, errors = parse_table(text)
    assert not errors and table is not None
    assert table.rows[0].power == pytest.approx(0.2)
    # columns in another order
    table, errors = parse_table("duration,power,angle_z,angle_y,angle_x\n1,50,10,2,3\n")
    assert table is not None
    r = table.rows[0]
    assert (r.duration, r.power, r.angle_z, r.angle_y, r.angle_x) == (1, 0.5, 10, 2, 3)


def test_every_error_kind_with_line_numbers() -> None:
    text = "\n".join(
        [
            "# comment line 1",
            "power,angle_x,angle_y,angle_z,duration",  # 2
            "20%,0,0,0,2",  # 3 ok
            "abc,0,0,0,1",  # 4 power not a number
            "101,0,0,0,1",  # 5 power > 100
            "-1,0,0,0,1",  # 6 power < 0
            "40,31,0,0,1",  # 7 tilt x
            "40,0,-30.5,0,1",  # 8 tilt y
            "40,0,0,181,1",  # 9 heading
            "40,0,0,0,0",  # 10 duration 0
            "40,0,0,0,-2",  # 11 duration negative
            "40,0,0,0",  # 12 too few cells
            "40,0,0,0,1,9",  # 13 too many cells
            "40,nan,0,0,1",  # 14 nan
            "40,0,inf,0,1",  # 15 inf
            "40,0,0,0,",  # 16 empty cell
            "40,0,0,0,5000",  # 17 too long
            "40%,x,y,0,1",  # 18 two bad cells on one line: both reported
        ]
    )
    errs = errors_of(text)
    assert errs == [
        "t.csv:4: power: 'abc' is not a number",
        "t.csv:5: power: 101 % outside 0..100",
        "t.csv:6: power: -1 % outside 0..100",
        "t.csv:7: angle_x: 31 deg beyond the maximum tilt ±30",
        "t.csv:8: angle_y: -30.5 deg beyond the maximum tilt ±30",
        "t.csv:9: angle_z: 181 deg outside -180..180",
        "t.csv:10: duration: 0 s must be > 0",
        "t.csv:11: duration: -2 s must be > 0",
        "t.csv:12: row: 4 cells, expected 5",
        "t.csv:13: row: 6 cells, expected 5",
        "t.csv:14: angle_x: 'nan' is not a number",
        "t.csv:15: angle_y: 'inf' is not a number",
        "t.csv:16: duration: '' is not a number",
        "t.csv:17: duration: 5000 s longer than 3600 s",
        "t.csv:18: angle_x: 'x' is not a number",
        "t.csv:18: angle_y: 'y' is not a number",
    ]


def test_max_tilt_option() -> None:
    assert errors_of("power,angle_x,angle_y,angle_z,duration\n40,12,0,0,1\n", 10) == [
        "t.csv:2: angle_x: 12 deg beyond the maximum tilt ±10"
    ]


def test_header_errors() -> None:
    assert errors_of("power,angle_x,angle_y,duration\n40,0,0,1\n") == [
        "t.csv:1: angle_z: missing column in header"
    ]
    errs = errors_of("# only\n20,0,0,0,2\n")
    assert errs[0].startswith("t.csv:2: ")
    assert errors_of("power,angle_x,angle_x,angle_y,angle_z,duration\n") == [
        "t.csv:1: angle_x: column appears twice"
    ]
    assert errors_of("power,angle_x,angle_y,angle_z,duration,speed\n1,0,0,0,1,1\n") == [
        (
            "t.csv:1: speed: unknown column (expected ('power', 'angle_x', 'angle_y', "
            "'angle_z', 'duration'))"
        )
    ]
    assert errors_of("# nothing\n") == [
        "t.csv: no header row (power,angle_x,angle_y,angle_z,duration)"
    ]
    assert errors_of("power,angle_x,angle_y,angle_z,duration\n") == ["t.csv: the table has no rows"]


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(TableInvalid) as ei:
        load_table(tmp_path / "missing.csv")
    assert str(ei.value) == f"{tmp_path / 'missing.csv'}: No such file or directory"
    bad = tmp_path / "bin.csv"
    bad.write_bytes(b"power,angle_x,angle_y,angle_z,duration\n\xff\xfe,0,0,0,1\n")
    with pytest.raises(TableInvalid) as ei:
        load_table(bad)
    assert ei.value.errors[0].line == 2


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_parser_never_raises(text: str) -> None:
    table, errors = parse_table("power,angle_x,angle_y,angle_z,duration\n" + text)
    assert (table is None) == bool(errors)
    for e in errors:
        assert (e.line is None or e.line >= 1) and "\n" not in e.message
    if table is not None:
        for r in table.rows:
            assert 0 <= r.power <= 1 and abs(r.angle_x) <= 30 and r.duration > 0


async def test_check_command(tmp_path: Path) -> None:
    res = await run_gs("check", str(TABLES / "thesis-table1.csv"))
    assert res.rc == 0, res.err
    assert "6 rows, 8 s" in res.out and "angle_y   -5 .. 5 deg" in res.out
    bad = tmp_path / "bad.csv"
    bad.write_text("power,angle_x,angle_y,angle_z,duration\n20,0,0,0,1\n200,45,0,0,0\n")
    res = await run_gs("check", str(bad))
    assert res.rc == 2
    lines = res.err.strip().splitlines()
    assert lines[:3] == [
        f"{bad}:3: power: 200 % outside 0..100",
        f"{bad}:3: angle_x: 45 deg beyond the maximum tilt ±30",
        f"{bad}:3: duration: 0 s must be > 0",
    ]
    assert "Traceback" not in res.err
