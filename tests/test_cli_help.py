"""``relay`` and ``quad-sim``: every subcommand, option and positional has help; examples.

The same mechanism as the ground station's (``shared.helptext``, its test is
``tests/groundstation/test_cli_help.py``); here also: every example of all three programs
parses, and a subcommand typed after the program's own options is one line, exit 2.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from groundstation.cli import build_parser as groundstation_parser
from onboard.cli import _parser as quad_sim_parser
from onboard.cli import main as quad_sim_main
from reflector.cli import build_parser as reflector_parser
from relay.cli import build_parser as relay_parser
from relay.cli import main as relay_main
from shared.helptext import EXAMPLES_HEADING, commands

BIN = Path(sys.executable).parent
PARSERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "groundstation": groundstation_parser,
    "relay": relay_parser,
    "quad-sim": quad_sim_parser,
    "quadlink-reflector": reflector_parser,
}
SUBCOMMANDS = {"relay": {"fc-setup", "doctor"}, "quad-sim": {"estimate"}}


def _examples(p: argparse.ArgumentParser) -> list[str]:
    _, sep, block = (p.epilog or "").partition(EXAMPLES_HEADING)
    assert sep and block, f"{p.prog}: no examples"
    return [line.strip() for line in block.splitlines()]


@pytest.mark.parametrize("program", ["relay", "quad-sim"])
def test_every_subcommand_option_and_positional_has_help_and_examples(program: str) -> None:
    top = PARSERS[program]()
    cmds = commands(top)
    assert {n for n, _, _ in cmds} == SUBCOMMANDS[program]
    for name, sp, helpline in [("", top, "(the program)"), *cmds]:
        assert helpline, f"{program} {name}: no help line in `{program} --help`"
        examples = _examples(sp)
        assert all(e.startswith(f"{program} {name}".rstrip() + " ") for e in examples), examples
        assert sp.epilog is not None and sp.epilog.rstrip().endswith(examples[-1])
        for a in sp._actions:
            if not isinstance(a, argparse._SubParsersAction):
                assert a.help, f"{program} {name}: {a.option_strings or a.dest} has no help"


@pytest.mark.parametrize(
    "argv",
    [
        ["relay", "--help"],
        ["relay", "fc-setup", "--help"],
        ["relay", "doctor", "--help"],
        ["quad-sim", "--help"],
        ["quad-sim", "estimate", "--help"],
    ],
)
def test_help_ends_with_the_examples(argv: list[str]) -> None:
    """As a user runs it: the real console script (``quad-sim estimate`` has its own parser)."""
    r = subprocess.run(
        [str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, timeout=30, check=False
    )
    assert r.returncode == 0 and r.stderr == "", r.stderr
    _, sep, block = r.stdout.partition(EXAMPLES_HEADING)
    assert sep, r.stdout
    lines = block.rstrip("\n").splitlines()
    assert lines and all(line.startswith(f"  {' '.join(argv[:-1])} ") for line in lines), lines
    if argv[1:2] == ["fc-setup"]:
        assert "Betaflight's landing throttle" in r.stdout
    if argv[0] == "relay" and len(argv) == 2:
        assert "fc-setup" in r.stdout and "Betaflight only" in r.stdout


@pytest.mark.parametrize("program", sorted(PARSERS))
def test_the_programs_own_help_ends_with_examples(program: str) -> None:
    out = PARSERS[program]().format_help()
    assert out.rstrip().splitlines()[-1].startswith(f"  {program} "), out
    assert all(e.startswith(f"{program} ") for e in _examples(PARSERS[program]()))


@pytest.mark.parametrize("program", sorted(PARSERS))
def test_every_example_parses(program: str) -> None:
    """Runnable as written: each example line is accepted by its program's parser."""
    top = PARSERS[program]()
    n = 0
    for _, sp in [("", top), *((name, sp) for name, sp, _ in commands(top))]:
        if EXAMPLES_HEADING not in (sp.epilog or ""):
            continue
        for line in _examples(sp):
            code = line.split("  #")[0].split(" > ")[0]  # no comment, no redirection
            words = shlex.split(code.replace('"$(make -s betaflight-sitl)"', "BINARY"))
            assert words[0] == program, line
            # as main() dispatches: the subcommand its first words name, else the program
            parser, rest = PARSERS[program](), words[1:]
            for name, sub, _ in sorted(commands(parser), key=lambda c: -len(c[0])):
                if rest[: len(name.split())] == name.split():
                    parser, rest = sub, rest[len(name.split()) :]
                    break
            assert parser.parse_args(rest) is not None  # SystemExit(2) on a bad example
            n += 1
    assert n >= 5


def test_subcommand_after_options_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        relay_main(["--listen", "127.0.0.1:0", "fc-setup", "--serial", "/dev/null"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "fc-setup must be the first word: relay fc-setup" in err
    with pytest.raises(SystemExit) as exc:
        quad_sim_main(["--seed", "3", "estimate", "imu.csv"])
    assert exc.value.code == 2
    assert "estimate must be the first word: quad-sim estimate" in capsys.readouterr().err
