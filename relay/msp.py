"""MSP payloads the relay uses (Betaflight ``msp/msp.c``): command ids, the RC frame and
the replies it parses. Framing is :mod:`shared.msp`; everything is little-endian.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from shared.bf_arming import ARMING_DISABLE_NAMES, flag_names
from shared.msp import encode_request


class MspCmd(IntEnum):
    """The MSP command ids this project uses (Betaflight ``msp/msp_protocol.h``)."""

    API_VERSION = 1
    FC_VARIANT = 2
    FC_VERSION = 3
    BOARD_INFO = 4
    MODE_RANGES = 34
    SET_MODE_RANGE = 35
    FEATURE_CONFIG = 36
    SET_FEATURE_CONFIG = 37
    RX_CONFIG = 44
    SET_RX_CONFIG = 45
    FAILSAFE_CONFIG = 75
    SET_FAILSAFE_CONFIG = 76
    RXFAIL_CONFIG = 77
    SET_RXFAIL_CONFIG = 78
    PID_ADVANCED = 94
    SET_PID_ADVANCED = 95
    STATUS = 101
    RAW_IMU = 102
    MOTOR = 104
    RC = 105
    ATTITUDE = 108
    ANALOG = 110
    RC_TUNING = 111
    PID = 112
    BOXIDS = 119
    STATUS_EX = 150
    SET_RAW_RC = 200
    SET_PID = 202
    SET_RC_TUNING = 204
    MULTIPLE_MSP = 230
    EEPROM_WRITE = 250


_SET_RAW_RC_CACHE: dict[int, struct.Struct] = {}


def encode_rc(channels: tuple[int, ...] | list[int]) -> bytes:
    """MSP_SET_RAW_RC with ``channels`` (µs, raw channel order): ``u16`` each."""
    s = _SET_RAW_RC_CACHE.get(len(channels))
    if s is None:
        s = _SET_RAW_RC_CACHE.setdefault(len(channels), struct.Struct(f"<{len(channels)}H"))
    return encode_request(MspCmd.SET_RAW_RC, s.pack(*channels))


# --------------------------------------------------------------------------- payloads

_ATTITUDE = struct.Struct("<hhh")
_ANALOG = struct.Struct("<BHHhH")


@dataclass(frozen=True, slots=True)
class Attitude:
    """MSP_ATTITUDE: roll and pitch in degrees (pitch positive = nose down), yaw a
    compass heading in whole degrees, clockwise, 0..359."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def parse_attitude(p: bytes) -> Attitude:
    """``| roll i16 (0.1 deg) | pitch i16 (0.1 deg) | yaw i16 (deg) |``"""
    r, pt, y = _ATTITUDE.unpack_from(_need(p, _ATTITUDE.size, "MSP_ATTITUDE"))
    return Attitude(r / 10.0, pt / 10.0, float(y))


@dataclass(frozen=True, slots=True)
class Analog:
    """MSP_ANALOG: battery voltage (V), current (A), consumed (mAh), RSSI (0..1023)."""

    voltage_v: float
    current_a: float
    mah_drawn: int
    rssi: int


def parse_analog(p: bytes) -> Analog:
    """``| vbat u8 (0.1 V) | mAh u16 | rssi u16 | current i16 (0.01 A) | vbat u16 (0.01 V) |``
    (the u16 voltage since API 1.41; the legacy u8 otherwise)."""
    legacy, mah, rssi, amps, volts = _ANALOG.unpack_from(_pad(p, _ANALOG.size, 7, "MSP_ANALOG"))
    v = volts / 100.0 if len(p) >= _ANALOG.size else legacy / 10.0
    return Analog(v, amps / 100.0, mah, rssi)


def parse_u16s(p: bytes, what: str) -> tuple[int, ...]:
    if len(p) % 2:
        raise MspPayloadError(f"{what}: odd payload length {len(p)}")
    return struct.unpack(f"<{len(p) // 2}H", p)


@dataclass(frozen=True, slots=True)
class StatusEx:
    """The parts of MSP_STATUS_EX the relay uses.

    Layout::

        | cycle_us u16 | i2c_errors u16 | sensors u16 | mode_flags u32 | pid_profile u8 |
        | cpu_load u16 | profile_count u8 | rate_profile u8 | n u8 | extra mode bytes (n) |
        | arming_flag_count u8 | arming_disable_flags u32 | config_state u8 | ...

    ``mode_flags`` bit *i* (then the extra bytes, bit 32 on) is the *i*-th box of
    MSP_BOXIDS; ``config_state`` bit 0 = reboot required.
    """

    mode_flags: int
    arming_disable_flags: int
    arming_flag_count: int
    reboot_required: bool


def parse_status_ex(p: bytes) -> StatusEx:
    _need(p, 16, "MSP_STATUS_EX")
    modes = int.from_bytes(p[6:10], "little")
    n = p[15]
    off = 16 + n
    _need(p, off + 5, "MSP_STATUS_EX")
    modes |= int.from_bytes(p[16 : 16 + n], "little") << 32
    count = p[off]
    flags = int.from_bytes(p[off + 1 : off + 5], "little")
    reboot = len(p) > off + 5 and bool(p[off + 5] & 1)
    return StatusEx(modes, flags, count, reboot)


def encode_multiple(cmds: tuple[int, ...]) -> bytes:
    """MSP_MULTIPLE_MSP's request payload: the command ids (u8 each, no payloads)."""
    return bytes(cmds)


def parse_multiple(p: bytes, cmds: tuple[int, ...]) -> dict[int, bytes]:
    """MSP_MULTIPLE_MSP's reply, one ``| size u8 | payload (size) |`` per command, in
    request order; Betaflight leaves out the commands that did not fit its reply
    buffer (those are missing from the result)."""
    out: dict[int, bytes] = {}
    off = 0
    for cmd in cmds:
        if off >= len(p):
            break
        n = p[off]
        if off + 1 + n > len(p):
            raise MspPayloadError(f"MSP_MULTIPLE_MSP: reply for {cmd} truncated")
        out[cmd] = p[off + 1 : off + 1 + n]
        off += 1 + n
    return out


def arming_disable_names(flags: int, count: int = len(ARMING_DISABLE_NAMES)) -> list[str]:
    """The names of the set bits; the top bit of ``count`` is ARM_SWITCH in every version."""
    return flag_names(flags, count)


class MspPayloadError(ValueError):
    """A reply payload too short (or otherwise unusable) for its command."""


def _need(p: bytes, n: int, what: str) -> bytes:
    if len(p) < n:
        raise MspPayloadError(f"{what}: {len(p)} bytes, need {n}")
    return p


def _pad(p: bytes, full: int, least: int, what: str) -> bytes:
    _need(p, least, what)
    return p + bytes(max(0, full - len(p)))
