"""Tables: ASCII numbers only, lines counted as editors count them, `check`'s wording."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.cli import main as gs_main
from groundstation.tables import parse_table

HEADER = "power,angle_x,angle_y,angle_z,duration\n"


def _rc(argv: list[str]) -> int:
    try:
        return gs_main(argv)
    except SystemExit as exc:  # a bad table ends the command with SystemExit(2)
        return int(exc.code or 0)


def errors_of(text: str) -> list[str]:
    table, errors = parse_table(text, "t.csv")
    assert (table is None) == bool(errors)
    return [str(e) for e in errors]


@pytest.mark.parametrize(
    "cell",
    ["4_0", "٤٠", "۴۰", "４０", "inf", "nan", "1e", "+-1", "0x10", "४०", "40.0.0"],
)
def test_only_ascii_numbers(cell: str) -> None:
    errs = errors_of(HEADER + f"{cell},0,0,0,1\n")
    assert errs == [f"t.csv:2: power: {cell.strip()!r} is not a number"], errs


@pytest.mark.parametrize("cell", ["40", "40%", " 40 ", "+40", "40.", ".5", "4e1", "40.0 %"])
def test_plain_numbers_still_parse(cell: str) -> None:
    assert errors_of(HEADER + f"{cell},0,0,0,1\n") == []


@pytest.mark.parametrize("sep", ["\x0b", "\x0c", "\x1c", "\x85", "\u2028", "\u2029"])
def test_only_newlines_break_lines(sep: str) -> None:
    # not a line break for an editor: it is part of line 2, so line 3 stays line 3
    text = HEADER + f"40,0,0,0,1 {sep} \n50,0,0,0,x\n"
    errs = errors_of(text)
    assert errs[-1] == "t.csv:3: duration: 'x' is not a number", errs


@pytest.mark.parametrize("nl", ["\n", "\r\n", "\r"])
def test_newlines_of_every_system(nl: str) -> None:
    text = HEADER.replace("\n", nl) + f"40,0,0,0,1{nl}50,0,0,0,x{nl}"
    assert errors_of(text) == ["t.csv:3: duration: 'x' is not a number"]


def test_check_wording_and_fraction_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    one = tmp_path / "one.csv"
    one.write_text(HEADER + "40,0,0,0,1\n")
    assert _rc(["check", str(one)]) == 0
    out, err = capsys.readouterr()
    assert out.startswith(f"{one}: ok, 1 row, 1 s") and err == ""

    frac = tmp_path / "frac.csv"
    frac.write_text(
        "# written in 0..1 by mistake\n" + HEADER + "0,0,0,0,1\n0.5,0,0,0,1\n1,0,0,0,1\n"
    )
    assert _rc(["check", str(frac)]) == 0
    out, err = capsys.readouterr()
    assert "3 rows" in out
    assert err.startswith(f"{frac}:4: power: warning: every power is <= 1 %")
    assert "percent" in err and len(err.strip().splitlines()) == 1

    zero = tmp_path / "zero.csv"
    zero.write_text(HEADER + "0,0,0,0,1\n")  # a ground test at zero power: nothing to warn
    assert _rc(["check", str(zero)]) == 0
    assert capsys.readouterr().err == ""


def test_file_level_errors_have_no_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert _rc(["check", str(empty)]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[0] == f"{empty}: no header row (power,angle_x,angle_y,angle_z,duration)"
    assert ":0:" not in err
    big = tmp_path / "big.csv"
    big.write_bytes(b"#" * (4 * 1024 * 1024 + 1))
    assert _rc(["check", str(big)]) == 2
    assert capsys.readouterr().err.splitlines()[0] == f"{big}: larger than 4 MiB"
    cr = tmp_path / "cr.csv"
    cr.write_bytes(HEADER.encode() + b"40,0,0,0,1\r50,0,0,0,1\r\xff,0,0,0,1\n")
    assert _rc(["check", str(cr)]) == 2
    assert capsys.readouterr().err.splitlines()[0] == f"{cr}:4: file: not UTF-8 text"
