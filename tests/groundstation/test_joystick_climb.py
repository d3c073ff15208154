"""Joystick climb-rate mode (``[climb] enabled = true``): the power stick as a climb rate,
centre = hold the height; off by default; refused against a controller without it."""

from __future__ import annotations

import tomllib

import pytest

from groundstation.joystick import (
    Action,
    MappingError,
    StickPilot,
    load_mapping,
    mapping_from_dict,
    shipped_mappings,
)
from groundstation.joystick_flight import climb_check
from groundstation.tables import VerticalAbility
from shared.ids import Cmd, SetpointFlag, VerticalMode

from .test_joystick import TEST_MAPPING

CLIMB = (
    TEST_MAPPING.replace(
        '[axes.power]\nid = 5\nrange = "full"',
        '[axes.power]\nid = 1\ninvert = true\nrange = "half"',
    )
    + """
[climb]
enabled = true
max_climb_mps = 1.0
max_sink_mps = 0.5
deadzone = 0.1
"""
)


def pilot() -> StickPilot:
    p = StickPilot(mapping_from_dict(tomllib.loads(CLIMB), "t", None))
    p.added(7, "pad", {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0})
    return p


def test_climb_mode_is_off_in_every_shipped_mapping() -> None:
    for path in shipped_mappings().values():
        assert not load_mapping(path).climb.enabled, path


def test_centre_holds_the_height_and_the_stick_commands_a_climb_rate() -> None:
    p = pilot()
    p.axis(7, 1, -0.5)  # stick half up (axis inverted): climbing: no arming
    assert p.button(7, 0).detail == "power is not at zero"
    p.axis(7, 1, 0.0)  # centre
    assert p.button(7, 0).action == Action.ARMED
    s = p.sticks(0.0)
    sp = p.setpoint(s)
    assert sp.cmd == Cmd.SETPOINT and sp.power == 0.0 and sp.flags == SetpointFlag.ARM
    p.controller_armed()
    p.sticks(0.1)
    s = p.sticks(0.7)  # after the 0.5 s at power 0
    sp = p.setpoint(s)
    assert sp.cmd == Cmd.SETPOINT_V and sp.mode == VerticalMode.CLIMB and sp.target == 0.0
    assert sp.power == pytest.approx(0.8)  # power_max: the loop's ceiling
    p.axis(7, 1, -1.0)  # full up
    assert p.setpoint(p.sticks(0.8)).target == pytest.approx(1.0)
    p.axis(7, 1, 1.0)  # full down
    assert p.setpoint(p.sticks(0.9)).target == pytest.approx(-0.5)
    p.axis(7, 1, -0.05)  # inside the deadzone: hold
    assert p.setpoint(p.sticks(1.0)).target == 0.0


def test_disarm_needs_the_stick_fully_down_kill_always_works() -> None:
    p = pilot()
    p.axis(7, 1, 0.0)
    assert p.button(7, 0).action == Action.ARMED
    oc = p.button(7, 1)
    assert oc.action == Action.DISARM_REFUSED and "fully down" in oc.detail
    p.axis(7, 1, 1.0)
    for airborne in (None, True):  # descending, but not known to be down: no drop
        p.airborne = airborne
        oc = p.button(7, 1)
        assert oc.action == Action.DISARM_REFUSED and "on the ground" in oc.detail
    p.airborne = False
    assert p.button(7, 1).action == Action.DISARMED and not p.armed
    p.axis(7, 1, 0.0)
    assert p.button(7, 0).action == Action.ARMED
    assert p.button(7, 3).action == Action.KILL and not p.armed


def test_bad_climb_settings_are_one_line() -> None:
    bad = CLIMB.replace("max_sink_mps = 0.5", "max_sink_mps = 9")
    with pytest.raises(MappingError, match=r"^t: climb.max_sink_mps: "):
        mapping_from_dict(tomllib.loads(bad), "t", None)


def test_climb_mode_needs_a_controller_that_holds_height() -> None:
    m = mapping_from_dict(tomllib.loads(CLIMB), "t", None)
    check = climb_check(m)
    assert check(VerticalAbility(1.5, 1.0, True)) == []
    assert check(VerticalAbility(lands=False, why_not="the controller cannot hold height")) == [
        "mapping 'SDL virtual pad (test)': climb mode: the controller cannot hold height"
    ]
    (line,) = check(VerticalAbility(0.8, 1.0, True))
    assert "beyond the controller's climb_max 0.8" in line
