"""pydantic models shared between programs."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from shared.extras import MissingExtra, require
from shared.ids import SetpointFlag
from shared.models import HostPort, SetpointCommand, TruthRecord, parse_hostport


def test_setpoint_command_to_wire_and_back() -> None:
    cmd = SetpointCommand(power=0.4, angle_y=5.0, arm=True)
    msg = cmd.to_message()
    assert msg.flags == SetpointFlag.ARM and msg.power == 0.4
    assert SetpointCommand.from_message(msg) == cmd
    assert SetpointCommand.disarm().flags == 0


@pytest.mark.parametrize(
    "fields",
    [
        {"power": 1.01},
        {"power": -0.01},
        {"power": math.nan},
        {"power": 0.5, "angle_x": 91.0},
        {"power": 0.5, "angle_y": -90.5},
        {"power": 0.5, "angle_z": 180.5},
        {"power": 0.5, "extra": 1},
    ],
)
def test_setpoint_command_ranges(fields: dict[str, float]) -> None:
    with pytest.raises(ValidationError):
        SetpointCommand(**fields)  # type: ignore[arg-type]


def test_setpoint_command_configured_tilt() -> None:
    ctx = {"max_tilt_deg": 30.0}
    assert SetpointCommand.model_validate({"power": 0.5, "angle_x": 30.0}, context=ctx)
    with pytest.raises(ValidationError, match="maximum tilt of 30"):
        SetpointCommand.model_validate({"power": 0.5, "angle_y": -30.5}, context=ctx)
    assert SetpointCommand(power=0.5, angle_x=45.0).angle_x == 45.0


def test_truth_record_parses_a_line() -> None:
    rec = TruthRecord.model_validate_json(
        '{"t": 0.02, "true_q": [1,0,0,0], "est_q": [1,0,0,0],'
        ' "setpoint": [0.4, 0, 5, 0, 1], "motors": [0.5,0.5,0.5,0.5], "extra": 3}'
    )
    assert rec.setpoint is not None and rec.setpoint[4] == 1 and rec.motors[0] == 0.5


def test_truth_record_without_setpoint() -> None:
    # quad-sim --fc betaflight: the setpoint is the relay's RC, not known to the plant
    rec = TruthRecord.model_validate_json(
        '{"t": 0.02, "true_q": [1,0,0,0], "est_q": [1,0,0,0],'
        ' "setpoint": null, "motors": [0,0,0,0], "armed": false}'
    )
    assert rec.setpoint is None


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("127.0.0.1:14550", HostPort(host="127.0.0.1", port=14550)),
        ("relay.example:9000", HostPort(host="relay.example", port=9000)),
        ("[::1]:5000", HostPort(host="::1", port=5000)),
    ],
)
def test_parse_hostport(text: str, expected: HostPort) -> None:
    assert parse_hostport(text) == expected
    assert str(expected) == text


@pytest.mark.parametrize(
    "text", ["", "host", "host:", ":80", "host:99999", "host:http", "[::1]5000"]
)
def test_parse_hostport_rejects(text: str) -> None:
    with pytest.raises(ValueError):
        parse_hostport(text)


def test_missing_extra_names_the_install() -> None:
    with pytest.raises(MissingExtra, match=r"pip install 'quadlink\[pc\]'"):
        require("pygame_does_not_exist_here", "pc")
    assert require("json").dumps([]) == "[]"
