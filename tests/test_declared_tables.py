"""The tables that declare pairing and dispatch once: each is complete and consistent."""

from __future__ import annotations

import dataclasses

import pytest

from groundstation.admin_commands import ADMIN_COMMANDS
from groundstation.cli import build_parser
from groundstation.options import Options
from onboard import firmware
from shared.checker import Event
from shared.ids import RELAY_CMD_FIRST, RESPONSE_BIT, CheckerEvent, Cmd
from shared.messages import REQUESTS, RESPONSE_TYPES, Ack, Message, Setpoint, response_type


def _controller_requests() -> list[type[Message]]:
    return [c for cmd, c in REQUESTS.items() if cmd < RELAY_CMD_FIRST and c is not Setpoint]


def test_every_controller_request_names_its_response() -> None:
    for cls in _controller_requests():
        resp = RESPONSE_TYPES[cls.CMD]
        assert resp is Ack or resp.CMD == cls.CMD | RESPONSE_BIT, cls
    assert response_type(Setpoint(0.0)) is None
    assert set(RESPONSE_TYPES) == {c.CMD for c in _controller_requests()}


def test_the_controller_serves_every_request_from_its_table() -> None:
    served = set(firmware._HANDLERS) | set(firmware._MODULE_HANDLERS)
    assert served == set(_controller_requests())
    assert not set(firmware._HANDLERS) & set(firmware._MODULE_HANDLERS)


def test_the_betaflight_backend_answers_every_request_from_its_table() -> None:
    from relay import betaflight

    assert set(betaflight._HANDLERS) == set(_controller_requests())


def test_admin_table_matches_the_parser() -> None:
    p = build_parser()
    names = set()
    for cmd in ("modules", "errors", "reset"):
        names.add(Options.from_namespace(p.parse_args([cmd, "--sim"])).admin_command)
    for args in (["list", "M"], ["get", "M", "n"], ["set", "M", "n", "1"]):
        names.add(Options.from_namespace(p.parse_args(["param", *args, "--sim"])).admin_command)
    assert names == set(ADMIN_COMMANDS)


def test_options_are_frozen_and_typed() -> None:
    opts = Options.from_namespace(build_parser().parse_args(["fly", "t.csv", "--sim"]))
    assert opts.link is not None and opts.link.sim and opts.flight is not None
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.command = "x"  # type: ignore[misc]


def test_checker_events_have_one_definition() -> None:
    assert Event is CheckerEvent
    assert Cmd.LIST_CHECKER in RESPONSE_TYPES
