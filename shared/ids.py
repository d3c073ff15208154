"""The one table of numeric identifiers of wire protocol v2 and its v3 superset.

Every id that appears on the wire is defined here and nowhere else:
command ids, status codes, module ids, setpoint flags, parameter types,
relay states (PROTOCOL.md sections 2, 3, 4 and 6) and the LIST_CHECKER event
codes (:class:`CheckerEvent`, the project's controller's; docs/ONBOARD.md).
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

PROTOCOL_V2 = 2
PROTOCOL_V3 = 3
PROTOCOL_VERSION = PROTOCOL_V3
"""The highest protocol version this code speaks (negotiated per session, PROTOCOL.md 8)."""

RESPONSE_BIT = 0x80
"""Bit 7 of the cmd byte marks a response: response cmd = request cmd | 0x80."""

RELAY_CMD_FIRST = 0x20
RELAY_CMD_LAST = 0x2F
"""Ids 0x20..0x2F are relay-level: never written to the serial link."""


class Cmd(IntEnum):
    """Command ids (PROTOCOL.md section 2), without the response bit."""

    RESET = 0x01
    ENABLE_DEVICE = 0x02
    DISABLE_DEVICE = 0x03
    SET_CONFIG = 0x04
    LIST_ACTIVE = 0x05
    LIST_SUPPORTED = 0x06
    LIST_PARAM = 0x07
    OUTPUT = 0x08
    CURR_OUTPUT = 0x09
    LIST_CHECKER = 0x0A
    REQUEST_MEASUREMENT = 0x0B
    SETPOINT = 0x10
    SETPOINT_V = 0x11
    """Protocol v3: a SETPOINT with a vertical mode (PROTOCOL.md section 8)."""
    RELAY_STATUS = 0x20
    HELLO = 0x21
    CHALLENGE = 0x22
    JOIN = 0x23
    TABLE_LOAD = 0x24
    """v3: begin the upload of a table into the session (PROTOCOL.md 8)."""
    TABLE_CHUNK = 0x25
    """v3: bytes of the table being uploaded, at an offset."""
    TABLE_START = 0x26
    """v3: check the uploaded table's hash and rows, and play it on the relay now."""
    HEARTBEAT = 0x27
    """v3: the ground station supervises an onboard table (never answered)."""


class Status(IntEnum):
    """Response status codes (PROTOCOL.md section 3)."""

    OK = 0
    UNKNOWN_CMD = 1
    BAD_ARGS = 2
    UNKNOWN_MODULE = 3
    UNKNOWN_PARAM = 4
    OUT_OF_RANGE = 5
    NOT_ALLOWED = 6
    MODULE_DISABLED = 7
    BUSY = 8
    """JOIN only: another ground station's session controls the relay."""


class Module(IntEnum):
    """Firmware module ids (PROTOCOL.md section 4)."""

    I2C = 1
    MPU6050 = 2
    QUATERNION = 3
    IMU_HORIZON = 4
    ATTITUDE_CTRL = 5
    PWM_OUT = 6
    CONNECTION = 7
    CONFIG_PARAM = 8


class SetpointFlag(IntFlag):
    """SETPOINT flags byte. Bits other than these must be zero."""

    NONE = 0
    ARM = 0x01
    FAILSAFE = 0x02
    HOLD = 0x04
    """v3: relay -> controller during a link hold (stage 1, PROTOCOL.md 8); the relay never
    forwards it from a ground station."""


SETPOINT_FLAGS_MASK = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE | SetpointFlag.HOLD)


V3_RELAY_CMDS = frozenset({0x24, 0x25, 0x26, 0x27})
"""Relay-level commands of version 3: in a v2 session they are unknown (``unknown_cmd``)."""

V3_CMDS = V3_RELAY_CMDS | {int(Cmd.SETPOINT_V)}
"""Every command a v2 session does not have (the relay counts them ``unknown_cmd`` there,
as a v2 relay does): the relay-level ones and SETPOINT_V (0x11)."""


class PlayerState(IntEnum):
    """The relay's table player, in a v3 RELAY_STATUS (PROTOCOL.md 8)."""

    NONE = 0
    LOADING = 1
    """An upload is in progress."""
    LOADED = 2
    """A complete upload waits for TABLE_START."""
    PLAYING = 3
    DONE = 4
    """The last row was played; the player disarmed the vehicle."""
    STOPPED = 5
    """Stopped before its end: a ground-station setpoint took over, or supervision was lost."""


class VerticalMode(IntEnum):
    """SETPOINT_V ``mode`` byte (PROTOCOL.md section 8): what ``value`` means.

    POWER is the plain SETPOINT (0x10; never inside a SETPOINT_V frame)."""

    POWER = 0
    CLIMB = 1
    """``value`` = vertical speed in m/s, up positive."""
    HEIGHT = 2
    """``value`` = height in m above the take-off point (the controller's estimate)."""


class ParamType(IntEnum):
    """Type of a configuration parameter's 4-byte value (LIST_PARAM, SET_CONFIG)."""

    F32 = 0
    I32 = 1


class RelayState(IntEnum):
    """Relay link state, as reported in RELAY_STATUS (PROTOCOL.md section 6)."""

    WAITING = 0
    LINKED = 1
    FAILSAFE = 2
    LANDED = 3
    HOLD = 4
    """v3 sessions only: stage 1 of a link loss (PROTOCOL.md 8); a v2 status never carries it."""


class CheckerEvent(IntEnum):
    """Event codes (u16) of LIST_CHECKER entries; docs/ONBOARD.md lists them.

    The controller (``shared.checker.Event`` is this class) logs them; the ground station
    names them (``groundstation errors``) and waits on them (ARMED, DISARMED, ...).
    """

    ARMED = 1
    """ATTITUDE_CTRL: armed on an ARM setpoint with power < 0.05."""
    DISARMED = 2
    """ATTITUDE_CTRL: disarmed by a setpoint with ARM clear."""
    ARM_REFUSED = 3
    """ATTITUDE_CTRL: ARM setpoint refused (power >= 0.05, FAILSAFE set, module disabled)."""
    WATCHDOG_FIRED = 4
    """CONNECTION: no SETPOINT for watchdog_timeout while armed: levelling, descending."""
    WATCHDOG_DISARMED = 5
    """CONNECTION: failsafe_duration elapsed: disarmed."""
    WATCHDOG_CLEARED = 6
    """CONNECTION: SETPOINTs came back during the failsafe descent."""
    GYRO_SATURATED = 7
    """MPU6050: a gyro axis at full scale."""
    ACCEL_SATURATED = 8
    """MPU6050: an accelerometer axis at full scale."""
    BAD_FRAME = 9
    """CONNECTION: bytes rejected by the frame decoder (bad length, crc, truncated)."""
    BAD_REQUEST = 10
    """CONNECTION: a frame answered with UNKNOWN_CMD or BAD_ARGS, or a bad SETPOINT dropped."""
    REFUSED_COMMAND = 11
    """CONNECTION: a command refused with NOT_ALLOWED or MODULE_DISABLED."""
    RELAY_CMD_IGNORED = 12
    """CONNECTION: a relay-level command (0x20..0x2F) arrived on serial and was ignored."""
    RESET = 13
    """CONNECTION: RESET executed (the log restarts with this entry)."""
    BENCH_OUTPUT_TIMEOUT = 14
    """PWM_OUT: bench OUTPUT not repeated within watchdog_timeout: motors stopped."""
    CONFIG_CHANGED = 15
    """CONFIG_PARAM: a SET_CONFIG was applied."""
    LANDED_DISARMED = 16
    """ATTITUDE_CTRL: failsafe descent ended on the ground (touchdown, or already down)."""
    FC_NOT_ANSWERING = 17
    """CONNECTION (relay, Betaflight): no valid MSP reply from the flight controller for
    the relay's FC_SILENT_S; telemetry from it is stale from then on."""
    FC_SETTINGS_UNSAFE = 18
    """ATTITUDE_CTRL (relay, Betaflight): the controller came back (reconnect, reboot)
    armed with settings the relay cannot fly: level at min(power, failsafe_power)."""
    BARO_FAILED = 19
    """ATTITUDE_CTRL (quad-sim): the barometer's readings were rejected (not finite, out of
    range, stuck, or far from the estimate) for 1 s: the height is the accelerometer's."""


def is_response(cmd_byte: int) -> bool:
    """True when the cmd byte has the response bit set."""
    return bool(cmd_byte & RESPONSE_BIT)


def base_cmd(cmd_byte: int) -> int:
    """The command id without the response bit."""
    return cmd_byte & ~RESPONSE_BIT & 0xFF


def is_relay_level(cmd_byte: int) -> bool:
    """True for relay-level commands (0x20..0x2F, either direction)."""
    return RELAY_CMD_FIRST <= base_cmd(cmd_byte) <= RELAY_CMD_LAST
