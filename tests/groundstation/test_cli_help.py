"""Basics: --version on all three programs; every subcommand and positional has help, examples."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from groundstation.cli import build_parser
from groundstation.helptext import commands

BIN = Path(sys.executable).parent


@pytest.mark.parametrize("program", ["groundstation", "relay", "quad-sim"])
def test_version(program: str) -> None:
    r = subprocess.run(
        [str(BIN / program), "--version"], capture_output=True, text=True, timeout=30, check=False
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"{program} 0.1.0"


def test_every_subcommand_and_positional_has_help_and_an_example() -> None:
    cmds = commands(build_parser())
    names = {n for n, _, _ in cmds}
    assert {"fly", "check", "report", "sim", "param set", "joystick", "replay"} <= names
    for name, sp, helpline in cmds:
        assert helpline, f"{name}: no help line in `groundstation --help`"
        assert sp.epilog and sp.epilog.startswith("examples:\n  groundstation "), name
        for a in sp._actions:
            if not a.option_strings and a.dest not in ("help",) and a.nargs != "A...":
                assert a.help, f"{name}: positional {a.dest} has no help"


def test_help_output_shows_the_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["fly", "--help"])
    out = capsys.readouterr().out
    assert "setpoint table (CSV)" in out
    assert "examples:\n  groundstation fly tables/square.csv --sim\n" in out
