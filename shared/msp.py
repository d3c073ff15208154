"""MSP v1 framing (MultiWii Serial Protocol, as Betaflight speaks it): pure functions over bytes.

A v1 frame (``src/main/msp/msp_serial.c`` in the Betaflight tree)::

    +-----+-----+-----+------+-----+-----------------+----------+
    | '$' | 'M' | dir | size | cmd | payload (size)  | checksum |
    +-----+-----+-----+------+-----+-----------------+----------+
       1     1     1     1      1        size             1

    dir       '<' to the flight controller, '>' a reply, '!' an error reply
              (unknown command or a handler that failed)
    checksum  XOR of size, cmd and every payload byte

A payload of 255 bytes or more goes in a *jumbo* frame: ``size`` is 255 and a
little-endian ``u16`` with the real size follows ``cmd`` (the checksum covers it)::

    '$' 'M' dir 0xFF cmd size_lo size_hi payload checksum

Everything is little-endian. :class:`MspDecoder` resyncs like
:class:`shared.stream.StreamDecoder`: scan for ``$M`` plus a direction byte, and
skip **one** byte past a bad candidate (wrong checksum, bad direction), so a
corrupted frame never swallows the good ones behind it. The decoder never raises on
input; every rejection is counted in :attr:`MspDecoder.rejects`.

Below the framing: the command ids the project uses (:class:`MspCmd`, Betaflight
``msp/msp_protocol.h``) and the payloads of the replies it reads, each parser a pure
function that raises :class:`MspPayloadError` for a payload too short or out of range
(an attitude beyond +-180 deg is not a measurement: the caller counts it as a bad
frame). Used by the relay's Betaflight backend, ``relay fc-setup``, quad-sim's SITL
harness and the tests; :mod:`shared.msp_client` pairs requests with replies.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from shared.bf_arming import ARMING_DISABLE_NAMES, flag_names
from shared.errors import SharedError
from shared.stream import ByteScanner

PREAMBLE = b"$M"
JUMBO_SIZE = 255
"""A v1 ``size`` of 255 announces a jumbo frame (u16 size after ``cmd``)."""
MAX_PAYLOAD = 0xFFFF
V1_OVERHEAD = 6
"""Bytes of a v1 frame besides the payload: ``$ M dir size cmd checksum``."""
MAX_BUFFERED = 4096
"""The decoder holds at most this many bytes waiting for one frame; a longer
candidate is given up (counted TOO_LONG). Betaflight's largest replies are far smaller."""


class MspDirection(enum.IntEnum):
    """The third byte of a frame (not :class:`shared.envelope.Direction`, the datagram's)."""

    TO_FC = ord("<")
    FROM_FC = ord(">")
    ERROR = ord("!")


class Reject(enum.StrEnum):
    """Why the decoder dropped a candidate frame."""

    BAD_DIRECTION = "bad_direction"
    BAD_CHECKSUM = "bad_checksum"
    TOO_LONG = "too_long"
    TRUNCATED = "truncated"
    ECHO = "echo"
    """A ``$M<`` frame read from the controller's side: our own request echoed (a loop
    back on the wire), never an answer (counted by the reader, not the decoder)."""
    BAD_PAYLOAD = "bad_payload"
    """A well-framed reply whose payload is too short or out of range (counted by the
    reader that parsed it, :class:`MspPayloadError`)."""


@dataclass(frozen=True, slots=True)
class MspFrame:
    """One decoded frame."""

    direction: MspDirection
    cmd: int
    """Command id, 0..255 (``shared``'s callers name them; MSP_ATTITUDE = 108 ...)."""
    payload: bytes


def checksum(data: bytes | bytearray | memoryview) -> int:
    """XOR of every byte."""
    c = 0
    for b in data:
        c ^= b
    return c


def encode(cmd: int, payload: bytes = b"", direction: MspDirection = MspDirection.TO_FC) -> bytes:
    """One v1 frame (jumbo when the payload has 255 bytes or more)."""
    if not 0 <= cmd <= 255:
        raise ValueError(f"MSP v1 command id out of range: {cmd}")
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"MSP payload too long: {n} bytes")
    if n >= JUMBO_SIZE:
        body = bytes((JUMBO_SIZE, cmd, n & 0xFF, n >> 8)) + payload
    else:
        body = bytes((n, cmd)) + payload
    return PREAMBLE + bytes((direction,)) + body + bytes((checksum(body),))


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """A request to the flight controller (``$M<``)."""
    return encode(cmd, payload, MspDirection.TO_FC)


_DIRECTIONS = frozenset(int(d) for d in MspDirection)


class MspReject(ValueError):
    """A candidate that is not a frame, with the reason as a kind."""

    def __init__(self, kind: Reject) -> None:
        super().__init__(str(kind))
        self.kind = kind


def _candidate(buf: bytearray, start: int) -> int:
    """Length of the valid frame at ``start``, or 0 (need more bytes); raises
    :class:`MspReject` when it is not a frame."""
    n = len(buf) - start
    if n < 3:
        return 0
    if buf[start + 2] not in _DIRECTIONS:
        raise MspReject(Reject.BAD_DIRECTION)
    if n < 5:
        return 0
    size = buf[start + 3]
    head = 5
    if size == JUMBO_SIZE:
        if n < 7:
            return 0
        size = buf[start + 5] | (buf[start + 6] << 8)
        head = 7
    total = head + size + 1
    if total > MAX_BUFFERED:
        raise MspReject(Reject.TOO_LONG)
    if n < total:
        return 0
    if checksum(memoryview(buf)[start + 3 : start + total - 1]) != buf[start + total - 1]:
        raise MspReject(Reject.BAD_CHECKSUM)
    return total


def _parse(buf: bytearray, start: int, length: int) -> MspFrame:
    head = 7 if buf[start + 3] == JUMBO_SIZE else 5
    return MspFrame(
        MspDirection(buf[start + 2]), buf[start + 4], bytes(buf[start + head : start + length - 1])
    )


class MspDecoder(ByteScanner[MspFrame, Reject]):
    """Incremental decoder: ``feed(bytes) -> list[MspFrame]`` (the resync loop is
    :class:`shared.stream.ByteScanner`'s, shared with the quadlink decoder)."""

    MAGIC = PREAMBLE
    CHUNK = MAX_BUFFERED
    TRUNCATED = Reject.TRUNCATED
    REJECT = MspReject
    _candidate = staticmethod(_candidate)
    _parse = staticmethod(_parse)


# --------------------------------------------------------------------------- command ids


class MspCmd(enum.IntEnum):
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
    ALTITUDE = 109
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


def cmd_name(cmd: int) -> str:
    """``MSP_ATTITUDE`` for a known id, ``MSP 77`` otherwise."""
    try:
        return f"MSP_{MspCmd(cmd).name}"
    except ValueError:
        return f"MSP {cmd}"


BOX_ARM = 0
"""Permanent box ids (MSP_BOXIDS, MSP_MODE_RANGES): ARM, ANGLE, FAILSAFE."""
BOX_ANGLE = 1
BOX_FAILSAFE = 27


# --------------------------------------------------------------------------- errors


class MspFailure(SharedError):
    """Root of what can go wrong in one MSP exchange: an unusable reply payload
    (:class:`MspPayloadError`) or a request that got no answer
    (:class:`shared.msp_client.MspClientError`). One ``except MspFailure`` for both."""


class MspPayloadError(MspFailure):
    """A reply payload too short, or out of range, for its command."""


def _need(p: bytes, n: int, what: str) -> bytes:
    if len(p) < n:
        raise MspPayloadError(f"{what}: {len(p)} bytes, need {n}")
    return p


def _pad(p: bytes, full: int, least: int, what: str) -> bytes:
    _need(p, least, what)
    return p + bytes(max(0, full - len(p)))


# --------------------------------------------------------------------------- requests


_SET_RAW_RC_CACHE: dict[int, struct.Struct] = {}


def encode_rc(channels: tuple[int, ...] | list[int]) -> bytes:
    """MSP_SET_RAW_RC with ``channels`` (µs, raw channel order): ``u16`` each."""
    s = _SET_RAW_RC_CACHE.get(len(channels))
    if s is None:
        s = _SET_RAW_RC_CACHE.setdefault(len(channels), struct.Struct(f"<{len(channels)}H"))
    return encode_request(MspCmd.SET_RAW_RC, s.pack(*channels))


def encode_multiple(cmds: tuple[int, ...]) -> bytes:
    """MSP_MULTIPLE_MSP's request payload: the command ids (u8 each, no payloads)."""
    return bytes(cmds)


# --------------------------------------------------------------------------- replies

_ATTITUDE = struct.Struct("<hhh")
_ANALOG = struct.Struct("<BHHhH")
ROLL_LIMIT_DECIDEG = 1800
"""Betaflight's roll is -180.0..180.0 deg, pitch -90.0..90.0 (``imu.c``), yaw a heading
in whole degrees (0..359; some builds send -180..180): a reply beyond these is not a
measurement (a corrupted or hostile frame)."""
PITCH_LIMIT_DECIDEG = 900
YAW_MAX_DEG = 360


@dataclass(frozen=True, slots=True)
class Attitude:
    """MSP_ATTITUDE: roll and pitch in degrees (pitch positive = nose down), yaw a
    compass heading in whole degrees, clockwise (0..359)."""

    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def parse_attitude(p: bytes) -> Attitude:
    """``| roll i16 (0.1 deg) | pitch i16 (0.1 deg) | yaw i16 (deg) |``; out of range
    (roll beyond +-180 deg, pitch beyond +-90, yaw beyond +-360) is an error."""
    r, pt, y = _ATTITUDE.unpack_from(_need(p, _ATTITUDE.size, "MSP_ATTITUDE"))
    if abs(r) > ROLL_LIMIT_DECIDEG or abs(pt) > PITCH_LIMIT_DECIDEG or abs(y) > YAW_MAX_DEG:
        raise MspPayloadError(f"MSP_ATTITUDE out of range: roll {r / 10} pitch {pt / 10} yaw {y}")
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


def parse_acc(p: bytes) -> tuple[int, int, int]:
    """The accelerometer from MSP_RAW_IMU, raw units (body frame, +Z up at rest; 1 g is
    512 on most boards, 256 in SITL): ``| acc 3 x i16 | gyro 3 x i16 | mag ... |``."""
    a = struct.unpack_from("<3h", _need(p, 6, "MSP_RAW_IMU"), 0)
    return (a[0], a[1], a[2])


ALTITUDE_LIMIT_CM = 1_000_000
"""10 km: an MSP_ALTITUDE beyond it is not a measurement."""


def parse_altitude(p: bytes) -> float:
    """MSP_ALTITUDE's estimated altitude (m above the arming point while armed):
    ``| altitude i32 (cm) | vario i16 (cm/s) |``. The vario is not used (in SITL it read
    about twice the true vertical speed, docs/BETAFLIGHT.md); out of range is an error."""
    (cm,) = struct.unpack_from("<i", _need(p, 6, "MSP_ALTITUDE"), 0)
    if abs(cm) > ALTITUDE_LIMIT_CM:
        raise MspPayloadError(f"MSP_ALTITUDE out of range: {cm} cm")
    return float(cm) / 100.0


def parse_gyro_dps(p: bytes) -> tuple[float, float, float]:
    """Betaflight's gyro rates from MSP_RAW_IMU: roll, pitch, yaw (deg/s, yaw positive
    counter-clockwise as quadlink's heading): ``| acc 3 x i16 | gyro 3 x i16 | mag ... |``."""
    g = struct.unpack_from("<3h", _need(p, 12, "MSP_RAW_IMU"), 6)
    return (float(g[0]), float(g[1]), float(-g[2]))


@dataclass(frozen=True, slots=True)
class StatusEx:
    """The parts of MSP_STATUS_EX the project uses.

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
    sensors: int = 0
    """Detected sensors, bit 0 ACC, 1 BARO, 2 MAG, 3 GPS, 4 RANGEFINDER, 5 GYRO."""

    @property
    def has_baro(self) -> bool:
        return bool(self.sensors & SENSOR_BARO)


SENSOR_BARO = 1 << 1
"""MSP_STATUS_EX ``sensors``: a barometer (the altitude MSP_ALTITUDE reports)."""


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
    sensors = int.from_bytes(p[4:6], "little")
    return StatusEx(modes, flags, count, reboot, sensors)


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


RATES_TYPE_ACTUAL = 3


@dataclass(frozen=True, slots=True)
class Rates:
    """What the RC mapping (``relay/rc_map.py``) needs of the controller's settings
    (MSP_RC_TUNING, MSP_PID_ADVANCED)."""

    angle_limit_deg: float
    rc_rate: tuple[int, int, int]
    """roll, pitch, yaw ``rc_rate`` (centre sensitivity / 10 deg/s)."""
    srate: tuple[int, int, int]
    """roll, pitch, yaw ``srate`` (max rate / 10 deg/s)."""
    expo: tuple[int, int, int] = (0, 0, 0)
    rates_type: int = RATES_TYPE_ACTUAL

    def max_rate(self, axis: int) -> float:
        c = 10.0 * self.rc_rate[axis]
        return max(c, 10.0 * self.srate[axis])


def parse_rates(rc_tuning: bytes, pid_advanced: bytes) -> Rates:
    """Rates from MSP_RC_TUNING (API >= 1.43) and MSP_PID_ADVANCED (angle_limit at 17)."""
    if len(rc_tuning) < 23 or len(pid_advanced) < 18:
        raise MspPayloadError(
            f"MSP_RC_TUNING {len(rc_tuning)} B / MSP_PID_ADVANCED {len(pid_advanced)} B: too short"
        )
    t = rc_tuning
    return Rates(
        angle_limit_deg=float(pid_advanced[17]),
        rc_rate=(t[0], t[12], t[11]),
        srate=(t[2], t[3], t[4]),
        expo=(t[1], t[13], t[10]),
        rates_type=t[22],
    )


ARM_AUX = 0
"""The switches ``relay fc-setup`` sets: ARM on AUX1, ANGLE on AUX2 (0-based aux index)."""
ANGLE_AUX = 1
SWITCH_HIGH_STEP = (2000 - 900) // 25
SWITCH_LOW_STEP = (1000 - 900) // 25


def switches_problem(mode_ranges: bytes) -> str | None:
    """None when ARM is on AUX1 and ANGLE on AUX2 (on at 2000 µs, off at 1000 µs) and no
    other mode uses those channels (MSP_MODE_RANGES: 4 bytes per slot: permanent id,
    aux index, start step, end step; step = (µs - 900) / 25)."""
    found = {BOX_ARM: False, BOX_ANGLE: False}
    want = {BOX_ARM: ARM_AUX, BOX_ANGLE: ANGLE_AUX}
    for i in range(0, len(mode_ranges) - 3, 4):
        perm, aux, start, end = mode_ranges[i : i + 4]
        if start >= end:
            continue
        on_hi = start <= SWITCH_HIGH_STEP < end
        on_lo = start <= SWITCH_LOW_STEP < end
        if perm in want and aux == want[perm] and on_hi and not on_lo:
            found[perm] = True
        elif aux in (ARM_AUX, ANGLE_AUX):
            return f"mode {perm} also uses AUX{aux + 1}"
    missing = [
        n for n, k in (("ARM on AUX1", BOX_ARM), ("ANGLE on AUX2", BOX_ANGLE)) if not found[k]
    ]
    return "no " + " and ".join(missing) + " mode range" if missing else None


def euler_to_quat(roll_deg: float, pitch_deg: float, yaw_bf_deg: float) -> tuple[float, ...]:
    """Betaflight attitude -> quadlink's attitude quaternion (body to world, Z up).

    quadlink angles: angle_x = roll, angle_y = pitch (both agree with Betaflight),
    heading = -yaw; the quaternion is yaw(heading) * pitch(angle_y) * roll(angle_x)
    about Z, Y, X."""
    r = math.radians(roll_deg) / 2
    p = math.radians(pitch_deg) / 2
    y = math.radians(-yaw_bf_deg) / 2
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )
