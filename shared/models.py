"""pydantic models for values that cross program boundaries.

* :class:`SetpointCommand`: what a pilot (table, joystick) asks for, range
  checked before it becomes a wire :class:`~shared.messages.Setpoint`.
* :class:`TruthRecord`: one line of ``quad-sim --truth-log`` (read back by the
  ground station's flight report).
* :class:`HostPort` / :func:`parse_hostport`: ``HOST:PORT`` options of the
  relay and the ground station.
"""

from __future__ import annotations

import ipaddress
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from shared.ids import SetpointFlag
from shared.messages import MAX_TILT_DEG, Setpoint

DEFAULT_MAX_TILT_DEG = 30.0
"""The configured maximum tilt for tables and sticks unless the user changes it."""


class SetpointCommand(BaseModel):
    """A validated attitude setpoint: power 0..1, angles in degrees.

    The wire allows tilts up to ±90 deg; validate with
    ``SetpointCommand.model_validate(data, context={"max_tilt_deg": 30})`` to
    hold a setpoint to the configured maximum tilt.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    power: Annotated[float, Field(ge=0.0, le=1.0)]
    angle_x: Annotated[float, Field(ge=-MAX_TILT_DEG, le=MAX_TILT_DEG)] = 0.0
    angle_y: Annotated[float, Field(ge=-MAX_TILT_DEG, le=MAX_TILT_DEG)] = 0.0
    angle_z: Annotated[float, Field(ge=-180.0, le=180.0)] = 0.0
    arm: bool = False
    failsafe: bool = False

    @field_validator("angle_x", "angle_y")
    @classmethod
    def _within_configured_tilt(cls, v: float, info: ValidationInfo) -> float:
        """With ``context={"max_tilt_deg": X}``, |angle_x| and |angle_y| must be <= X."""
        limit = (info.context or {}).get("max_tilt_deg")
        if limit is not None and abs(v) > float(limit):
            raise ValueError(f"|{info.field_name}| must be <= the maximum tilt of {limit} deg")
        return v

    @property
    def flags(self) -> int:
        f = SetpointFlag.NONE
        if self.arm:
            f |= SetpointFlag.ARM
        if self.failsafe:
            f |= SetpointFlag.FAILSAFE
        return int(f)

    def to_message(self) -> Setpoint:
        return Setpoint(self.power, self.angle_x, self.angle_y, self.angle_z, self.flags)

    @classmethod
    def from_message(cls, sp: Setpoint) -> SetpointCommand:
        return cls(
            power=sp.power,
            angle_x=sp.angle_x,
            angle_y=sp.angle_y,
            angle_z=sp.angle_z,
            arm=sp.armed,
            failsafe=sp.failsafe,
        )

    @classmethod
    def disarm(cls) -> SetpointCommand:
        return cls(power=0.0)


class TruthRecord(BaseModel):
    """One line of the simulator's truth log (JSON Lines, 50 Hz or more)."""

    model_config = ConfigDict(frozen=True, extra="allow")

    t: float
    true_q: tuple[float, float, float, float]
    est_q: tuple[float, float, float, float]
    setpoint: tuple[float, float, float, float, int] | None
    """None under ``quad-sim --fc betaflight``: the RC that Betaflight flies is the relay's."""
    motors: tuple[float, float, float, float]


class HostPort(BaseModel):
    """A UDP/TCP endpoint given as ``HOST:PORT`` (``[v6addr]:PORT`` for IPv6)."""

    model_config = ConfigDict(frozen=True)

    host: str
    port: Annotated[int, Field(ge=0, le=65535)]

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        if not v or any(c.isspace() for c in v):
            raise ValueError("host is empty or has spaces")
        return v

    def __str__(self) -> str:
        try:
            if ipaddress.ip_address(self.host).version == 6:
                return f"[{self.host}]:{self.port}"
        except ValueError:
            pass
        return f"{self.host}:{self.port}"

    @property
    def pair(self) -> tuple[str, int]:
        return (self.host, self.port)


def parse_hostport(text: str) -> HostPort:
    """Parse ``HOST:PORT``; raises ValueError with a one-line reason."""
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ValueError(f"{text!r} is not [IPv6]:PORT")
        port_s = rest[1:]
    else:
        host, sep, port_s = text.rpartition(":")
        if not sep:
            raise ValueError(f"{text!r} is not HOST:PORT")
    if not port_s.isdigit():
        raise ValueError(f"{text!r}: port {port_s!r} is not a number")
    port = int(port_s)
    if not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} outside 0..65535")
    if not host:
        raise ValueError(f"{text!r}: missing host")
    return HostPort(host=host, port=port)
