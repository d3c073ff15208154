"""Help for every ``groundstation`` subcommand: a one-line help, positional help, examples.

:func:`document` walks the finished parser and fills in what :mod:`groundstation.cli`
left out, from the tables below, with the mechanism the three programs share
(:mod:`shared.helptext`); ``tests/groundstation/test_cli_help.py`` fails for a command or
positional argument without an entry.
"""

from __future__ import annotations

import argparse

from shared import helptext as shared_helptext
from shared.helptext import HelpTables, commands

__all__ = ["EXAMPLES", "HELP", "POSITIONALS", "TABLES", "commands", "document"]

HELP: dict[str, str] = {
    "param list": "list a module's parameters with their values",
    "param get": "read one parameter",
    "param set": "set one parameter (checked, then read back: old -> new)",
}
"""Subcommands whose parser gives no help= of its own."""

POSITIONALS: dict[tuple[str, str], str] = {
    ("keygen", "keyfile"): "where to write the new key (mode 0600)",
    ("check", "table"): (
        "setpoint table (CSV: power,angle_x,angle_y,angle_z,duration; power: a percent, "
        "'3 m', 'climb 0.5' or 'land')"
    ),
    ("fly", "table"): "setpoint table (CSV), validated whole before anything is sent",
    ("param list", "module"): "module name (any case) or id, from `groundstation modules`",
    ("param get", "module"): "module name (any case) or id, from `groundstation modules`",
    ("param get", "name"): "parameter name (any case), from `param list`",
    ("param set", "module"): "module name (any case) or id, from `groundstation modules`",
    ("param set", "name"): "parameter name (any case), from `param list`",
    ("param set", "value"): "the new value (an integer for i32 parameters)",
    ("plot", "logfile"): "flight log (flights/*.jsonl)",
    ("replay", "logfile"): "flight log (flights/*.jsonl)",
    ("mavlink", "url"): "where the GCS is: udpout:HOST:PORT (QGroundControl/MAVProxy listening "
    "there, 14550 by default) or udpin:HOST:PORT (wait here for a GCS to send first)",
    ("report", "logfile"): "flight log (flights/*.jsonl); its -truth.jsonl beside it is used",
}

_LINK = "--relay 192.168.1.50:14650 --key relay.key"
EXAMPLES: dict[str, list[str]] = {
    "": [  # `groundstation --help`: the first things to try
        "groundstation fly tables/square.csv --sim      # a table, against the simulator",
        "groundstation joystick --keyboard --sim        # fly by hand, no gamepad needed",
        "groundstation sim                              # a simulator for admin commands",
        f"groundstation fly tables/hover-test.csv {_LINK}",
    ],
    "keygen": ["groundstation keygen relay.key"],
    "check": [
        "groundstation check tables/square.csv",
        "groundstation check my.csv --max-tilt 10",
        "groundstation check tables/tilts-3m.csv --sim   # heights per row",
    ],
    "fly": [
        "groundstation fly tables/square.csv --sim",
        f"groundstation fly tables/hover-test.csv {_LINK} --max-tilt 10",
        "groundstation fly tables/square.csv --sim --dashboard 127.0.0.1:8765",
        "groundstation fly tables/square.csv --sim --link lte.csv --link-start 600  # replayed 4G",
        "groundstation fly tables/square.csv --sim --mavlink udpout:127.0.0.1:14550  # QGC watches",
    ],
    "mavlink": [
        "groundstation mavlink udpout:127.0.0.1:14550 --sim  # QGC/MAVProxy on this PC flies",
        f"groundstation mavlink udpout:127.0.0.1:14550 {_LINK} --max-tilt 10",
        "groundstation mavlink udpin:0.0.0.0:14551 --sim --sysid 2   # a GCS sends to :14551",
    ],
    "joystick": [
        "groundstation joystick --list-devices",
        "groundstation joystick --sim",
        "groundstation joystick --keyboard --sim",
        "groundstation joystick --keyboard --sim --link trace.csv   # over a replayed link",
        f"groundstation joystick {_LINK} --max-tilt 10",
        "groundstation joystick --keyboard --sim --mavlink udpout:127.0.0.1:14550",
    ],
    "modules": ["groundstation modules --sim", f"groundstation modules {_LINK} --json"],
    "param": [
        f"groundstation param list ATTITUDE_CTRL {_LINK}",
        f"groundstation param set CONNECTION failsafe_power 0.35 {_LINK}",
    ],
    "param list": [f"groundstation param list ATTITUDE_CTRL {_LINK}"],
    "param get": [f"groundstation param get CONNECTION failsafe_power {_LINK}"],
    "param set": [f"groundstation param set CONNECTION failsafe_power 0.35 {_LINK}"],
    "errors": [f"groundstation errors {_LINK}", f"groundstation errors {_LINK} --json"],
    "reset": [f"groundstation reset {_LINK}"],
    "plot": [
        "groundstation plot flights/20261216-171534-square.jsonl",
        "groundstation plot flights/20261216-171534-square.jsonl --out square.png",
    ],
    "replay": [
        "groundstation replay flights/20261216-171534-square.jsonl --dashboard 127.0.0.1:8765",
        "groundstation replay LOG --dashboard 127.0.0.1:8765 --speed 4 --linger 0",
    ],
    "report": [
        "groundstation report flights/20261216-171534-square.jsonl",
        "groundstation report flights/20261216-171534-square.jsonl --json",
    ],
    "sim": [
        "groundstation sim            # prints the --relay ... --key ... to use",
        "groundstation sim --listen 127.0.0.1:14650 --key sim.key",
        "groundstation sim --link trace.csv --link-start 120   # behind a replayed 4G link",
    ],
    "link-test": [
        f"groundstation link-test {_LINK} --seconds 60",
        f"groundstation link-test {_LINK} --seconds 300 --record field.csv",
        "groundstation link-test --sim --link field.csv --seconds 30   # check the replay",
    ],
}


TABLES = HelpTables(HELP, POSITIONALS, EXAMPLES)


def document(p: argparse.ArgumentParser) -> None:
    """Fill in help lines, positional help and example epilogs on ``p``'s subcommands."""
    shared_helptext.document(p, TABLES)
