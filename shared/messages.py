"""Typed messages of wire protocol v2, one frozen dataclass per command form.

A message knows its command id and how to turn its fields into a frame's
``args`` and back; :func:`to_frame` / :func:`encode` / :func:`from_frame`
connect them to :mod:`shared.frame`. Decoding never trusts the sender: every
length, count, string and float is checked, and a bad one raises
:class:`~shared.frame.FrameError` with a :class:`~shared.frame.RejectKind`.

Argument layouts (little-endian; f32 = IEEE-754 binary32)::

    request                     args
    RESET, LIST_ACTIVE,         (none)
    LIST_SUPPORTED,
    LIST_CHECKER
    ENABLE_DEVICE,              | module u8 |
    DISABLE_DEVICE,
    CURR_OUTPUT,
    REQUEST_MEASUREMENT
    SET_CONFIG                  | module u8 | param u8 | value f32|i32 |
    LIST_PARAM                  | module u8 | [first u8, default 0] |
    OUTPUT                      | module u8 | count u8 | f32 x count |
    SETPOINT                    | power f32 | angle_x f32 | angle_y f32 | angle_z f32 | flags u8 |
    SETPOINT_V (v3)             | power f32 | angle_x f32 | angle_y f32 | angle_z f32 | flags u8 |
                                | mode u8 | target f32 |             (decodes to a Setpoint)
    RELAY_STATUS                | state u8 | serial_up u8 | uptime_ms u32 | rx_accepted u32 |
                                | rx_rejected u32 | serial_tx_frames u32 | serial_rx_frames u32 |
                                | failsafe_count u32 |
                                v3 sessions append (PROTOCOL.md 8):
                                | hold_count u32 | hold_ms u32 | hold_timeout_ms u16 |
    HELLO                       | nonce_g 16 B | [version u8] |      (ground station -> relay)
    CHALLENGE                   | nonce_g 16 B | nonce_r 16 B | [version u8] |  (relay -> gs)
    JOIN                        | nonce_g 16 B | nonce_r 16 B |      (ground station -> relay)

    response (cmd | 0x80)       args
    any, status != OK           (none)                       -> ErrorResponse
    RESET, ENABLE_DEVICE,       (none)                       -> Ack
    DISABLE_DEVICE,
    SET_CONFIG, OUTPUT
    LIST_ACTIVE                 | count u8 | module u8 x count |
    LIST_SUPPORTED              | count u8 | { module u8 | name_len u8 | name } x count |
    LIST_PARAM                  | count u8 | { param u8 | type u8 | value 4 |
                                |            name_len u8 | name } x count |
    CURR_OUTPUT                 | count u8 | f32 x count |
    LIST_CHECKER                | count u8 | { time_ms u32 | module u8 | code u16 } x count |
    REQUEST_MEASUREMENT         | module u8 | count u8 | f32 x count |
    JOIN, status OK or BUSY     | nonce_g 16 B | nonce_r 16 B |   -> JoinResponse
                                (the one response that carries args with a non-OK status;
                                 BUSY is valid for JOIN only)
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, Self, TypeVar

from shared.frame import MAX_ARGS_LEN, Frame, FrameError, RejectKind, decode_frame, encode_frame
from shared.ids import (
    PROTOCOL_V2,
    PROTOCOL_VERSION,
    RESPONSE_BIT,
    SETPOINT_FLAGS_MASK,
    Cmd,
    ParamType,
    PlayerState,
    RelayState,
    SetpointFlag,
    Status,
    VerticalMode,
)
from shared.ranges import measurement_problem, output_problem

MAX_FLOATS = (MAX_ARGS_LEN - 2) // 4  # 124 f32 values after module and count
MAX_NAME_BYTES = 255
MAX_TILT_DEG = 90.0
"""Largest |angle_x| / |angle_y| a SETPOINT may carry on the wire at all."""

_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")
_SETPOINT = struct.Struct("<ffffB")
_SETPOINT_V_TAIL = struct.Struct("<Bf")
_RELAY_STATUS = struct.Struct("<BBIIIIII")
_RELAY_STATUS_V3 = struct.Struct("<IIHBH")
_TABLE_CHUNK = struct.Struct("<I")
_TABLE_START = struct.Struct("<HI")
_CHECKER_ENTRY = struct.Struct("<IBH")


# --------------------------------------------------------------------------- helpers


def _bad(kind: RejectKind, msg: str) -> FrameError:
    return FrameError(kind, msg)


def _expect_len(args: bytes, n: int, what: str) -> None:
    if len(args) < n:
        raise _bad(RejectKind.SHORT_ARGS, f"{what}: {len(args)} bytes of args, need {n}")
    if len(args) > n:
        raise _bad(RejectKind.LONG_ARGS, f"{what}: {len(args)} bytes of args, expected {n}")


def _u8(v: int, what: str) -> int:
    if not 0 <= v <= 0xFF:
        raise ValueError(f"{what} {v} does not fit in u8")
    return v


def _u32(v: int, what: str) -> int:
    if not 0 <= v <= 0xFFFFFFFF:
        raise ValueError(f"{what} {v} does not fit in u32")
    return v


def f32(value: float) -> float:
    """``value`` rounded to the nearest IEEE-754 binary32, as the wire carries it."""
    return float(_F32.unpack(_F32.pack(value))[0])


def _name_bytes(name: str) -> bytes:
    raw = name.encode("utf-8")
    if len(raw) > MAX_NAME_BYTES:
        raise ValueError(f"name {name!r} longer than {MAX_NAME_BYTES} bytes")
    return bytes([len(raw)]) + raw


def _take_name(args: bytes, off: int, what: str) -> tuple[str, int]:
    if off >= len(args):
        raise _bad(RejectKind.SHORT_ARGS, f"{what}: missing name length")
    n = args[off]
    end = off + 1 + n
    if end > len(args):
        raise _bad(RejectKind.SHORT_ARGS, f"{what}: name cut short")
    try:
        return args[off + 1 : end].decode("utf-8"), end
    except UnicodeDecodeError:
        raise _bad(RejectKind.BAD_VALUE, f"{what}: name is not UTF-8") from None


T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Counted(Generic[T]):
    """The protocol's one list layout, ``| count u8 | item x count |``, declared per list.

    An item is a fixed ``head`` (a :class:`struct.Struct`), followed by a
    ``| name_len u8 | name |`` when ``named``. ``make`` builds an item from the head's
    values (and the name, last); ``fields`` gives them back in the same order. A list of
    plain numbers (``scalar``: a one-value head, the item is the value) packs and unpacks
    in one call. Decoding checks the count against the bytes (``short_args``,
    ``long_args``) and every name (``bad_value`` for bad UTF-8).
    """

    head: struct.Struct
    make: Callable[..., T]
    fields: Callable[[T], tuple[Any, ...]]
    named: bool = False
    scalar: bool = False
    max_count: int = 255

    def check(self, items: Sequence[T]) -> None:
        if len(items) > self.max_count:
            raise ValueError(f"at most {self.max_count} items")

    def encode(self, items: Sequence[T]) -> bytes:
        if self.scalar:
            code = self.head.format[-1]
            return bytes([len(items)]) + struct.pack(f"<{len(items)}{code}", *items)
        out = bytearray([len(items)])
        for item in items:
            values = self.fields(item)
            if self.named:
                out += self.head.pack(*values[:-1])
                out += _name_bytes(values[-1])
            else:
                out += self.head.pack(*values)
        return bytes(out)

    def decode(self, args: bytes, off: int, what: str) -> tuple[T, ...]:
        """The items of the list that starts at ``args[off]`` and runs to the end of args."""
        if len(args) <= off:
            raise _bad(RejectKind.SHORT_ARGS, f"{what}: missing count")
        count = args[off]
        off += 1
        size = self.head.size
        if not self.named:
            _expect_len(args, off + count * size, what)
            if self.scalar:
                code = self.head.format[-1]
                return struct.unpack_from(f"<{count}{code}", args, off)
            return tuple(self.make(*v) for v in self.head.iter_unpack(args[off:]))
        items: list[T] = []
        for _ in range(count):
            if off + size > len(args):
                raise _bad(RejectKind.SHORT_ARGS, f"{what}: entry cut short")
            head = self.head.unpack_from(args, off)
            name, off = _take_name(args, off + size, what)
            items.append(self.make(*head, name))
        if off != len(args):
            raise _bad(RejectKind.LONG_ARGS, f"{what}: {len(args) - off} bytes left over")
        return tuple(items)


def _same(value: T) -> T:
    return value


def _one(value: Any) -> tuple[Any, ...]:
    return (value,)


F32_LIST: Counted[float] = Counted(struct.Struct("<f"), _same, _one, scalar=True)
"""``| count u8 | f32 x count |``: OUTPUT, CURR_OUTPUT and measurement values."""
U8_LIST: Counted[int] = Counted(struct.Struct("<B"), _same, _one, scalar=True)
"""``| count u8 | u8 x count |``: LIST_ACTIVE's modules."""


# --------------------------------------------------------------------------- base


@dataclass(frozen=True, slots=True)
class Message:
    """Base of every message. ``CMD`` is the cmd byte, response bit included."""

    CMD: ClassVar[int]

    @property
    def cmd(self) -> int:
        return self.CMD

    @property
    def status(self) -> int:
        return int(Status.OK)

    def encode_args(self) -> bytes:
        return b""

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, 0, cls.__name__)
        return cls()


@dataclass(frozen=True, slots=True)
class _ModuleArg(Message):
    """A request whose only argument is ``| module u8 |``."""

    module: int

    def __post_init__(self) -> None:
        _u8(self.module, "module")

    def encode_args(self) -> bytes:
        return bytes([self.module])

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, 1, cls.__name__)
        return cls(args[0])


# --------------------------------------------------------------------------- requests


@dataclass(frozen=True, slots=True)
class Reset(Message):
    CMD = Cmd.RESET


@dataclass(frozen=True, slots=True)
class EnableDevice(_ModuleArg):
    CMD = Cmd.ENABLE_DEVICE


@dataclass(frozen=True, slots=True)
class DisableDevice(_ModuleArg):
    CMD = Cmd.DISABLE_DEVICE


@dataclass(frozen=True, slots=True)
class SetConfig(Message):
    """``| module u8 | param u8 | value 4 bytes |``; the value's type is the parameter's."""

    CMD = Cmd.SET_CONFIG
    module: int
    param: int
    raw: bytes

    def __post_init__(self) -> None:
        _u8(self.module, "module")
        _u8(self.param, "param")
        if len(self.raw) != 4:
            raise ValueError("SET_CONFIG value must be 4 bytes")

    @classmethod
    def f32(cls, module: int, param: int, value: float) -> SetConfig:
        return cls(module, param, _F32.pack(value))

    @classmethod
    def i32(cls, module: int, param: int, value: int) -> SetConfig:
        return cls(module, param, _I32.pack(value))

    def value_as(self, ptype: ParamType) -> float | int:
        """The value read as the given parameter type."""
        if ptype == ParamType.F32:
            return self.as_f32()
        return self.as_i32()

    def as_f32(self) -> float:
        return float(_F32.unpack(self.raw)[0])

    def as_i32(self) -> int:
        return int(_I32.unpack(self.raw)[0])

    def encode_args(self) -> bytes:
        return bytes([self.module, self.param]) + self.raw

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, 6, "SET_CONFIG")
        return cls(args[0], args[1], bytes(args[2:6]))


@dataclass(frozen=True, slots=True)
class ListActive(Message):
    CMD = Cmd.LIST_ACTIVE


@dataclass(frozen=True, slots=True)
class ListSupported(Message):
    CMD = Cmd.LIST_SUPPORTED


@dataclass(frozen=True, slots=True)
class ListParam(Message):
    """``| module u8 | [first u8] |``: list parameters from id ``first`` on."""

    CMD = Cmd.LIST_PARAM
    module: int
    first: int = 0

    def __post_init__(self) -> None:
        _u8(self.module, "module")
        _u8(self.first, "first")

    def encode_args(self) -> bytes:
        return bytes([self.module, self.first]) if self.first else bytes([self.module])

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        if len(args) == 1:
            return cls(args[0])
        _expect_len(args, 2, "LIST_PARAM")
        return cls(args[0], args[1])


@dataclass(frozen=True, slots=True)
class Output(Message):
    """``| module u8 | count u8 | f32 x count |``: drive a module's outputs (bench tests)."""

    CMD = Cmd.OUTPUT
    module: int
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        _u8(self.module, "module")
        if len(self.values) > MAX_FLOATS:
            raise ValueError(f"at most {MAX_FLOATS} output values")
        if not all(math.isfinite(v) for v in self.values):
            raise ValueError("output values must be finite")

    def encode_args(self) -> bytes:
        return bytes([self.module]) + F32_LIST.encode(self.values)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        if not args:
            raise _bad(RejectKind.SHORT_ARGS, "OUTPUT: missing module")
        values = F32_LIST.decode(args, 1, "OUTPUT")
        try:
            return cls(args[0], values)
        except ValueError as exc:
            raise _bad(RejectKind.BAD_VALUE, f"OUTPUT: {exc}") from None


@dataclass(frozen=True, slots=True)
class CurrOutput(_ModuleArg):
    CMD = Cmd.CURR_OUTPUT


@dataclass(frozen=True, slots=True)
class ListChecker(Message):
    CMD = Cmd.LIST_CHECKER


@dataclass(frozen=True, slots=True)
class RequestMeasurement(_ModuleArg):
    CMD = Cmd.REQUEST_MEASUREMENT


ARM_MAX_POWER = 0.05
"""Arming threshold (power, 0..1): a controller arms only on an ARM setpoint with power below
this (PROTOCOL.md 2); at or below it the vehicle counts as idle on the ground (an abort
disarms at once, the disarm button works, the land detector counts it as at rest)."""


MAX_CLIMB_MPS = 10.0
"""Largest |climb rate| a SETPOINT_V may carry (m/s); the controller limits it further."""
MAX_HEIGHT_M = 500.0
"""Largest height a SETPOINT_V may carry (m above the take-off point; 0 = the take-off
point itself: a SETPOINT_V height is never below it)."""


_ARM_BIT = int(SetpointFlag.ARM)
_FAILSAFE_BIT = int(SetpointFlag.FAILSAFE)
_HOLD_BIT = int(SetpointFlag.HOLD)


@dataclass(frozen=True, slots=True)
class Setpoint(Message):
    """A setpoint; its vertical ``mode`` decides the frame (PROTOCOL.md sections 2 and 8).

    Power mode (the default), SETPOINT 0x10, v2::

        | power f32 | angle_x f32 | angle_y f32 | angle_z f32 | flags u8 |          (17 bytes)

    Climb or height mode, SETPOINT_V 0x11, v3::

        | power f32 | angle_x f32 | angle_y f32 | angle_z f32 | flags u8 | mode u8 | target f32 |
                                                                                   (22 bytes)

    power in 0..1, angles in degrees (|angle_x|, |angle_y| <= 90, angle_z in
    -180..180), flags = :class:`~shared.ids.SetpointFlag`. In a SETPOINT_V ``power`` is
    the ceiling of the collective the controller's vertical loop may command, ``mode``
    a :class:`~shared.ids.VerticalMode` other than POWER and ``target`` the climb rate
    (m/s, up, ``|target| <= MAX_CLIMB_MPS``) or the height (m above the take-off point,
    0..MAX_HEIGHT_M). A power-mode setpoint has ``target`` 0 and encodes as the v2 frame
    byte for byte. Constructing or decoding one with a non-finite or out-of-range value
    fails: a bad setpoint never reaches a motor. A setpoint is never answered.
    """

    CMD = Cmd.SETPOINT
    power: float
    angle_x: float = 0.0
    angle_y: float = 0.0
    angle_z: float = 0.0
    flags: int = 0
    mode: VerticalMode = VerticalMode.POWER
    target: float = 0.0

    def __post_init__(self) -> None:
        # the relay's hot path: an ordinary power-mode setpoint passes one chained test
        # (a NaN fails every comparison, an infinity the ranges); anything else is checked
        # field by field below, for the message
        if (
            0.0 <= self.power <= 1.0
            and -MAX_TILT_DEG <= self.angle_x <= MAX_TILT_DEG
            and -MAX_TILT_DEG <= self.angle_y <= MAX_TILT_DEG
            and -180.0 <= self.angle_z <= 180.0
            and self.flags >= 0
            and not self.flags & ~SETPOINT_FLAGS_MASK
            and self.mode is VerticalMode.POWER
            and self.target == 0.0
        ):
            return
        for name in ("power", "angle_x", "angle_y", "angle_z", "target"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"setpoint {name} is not a finite number")
        if not 0.0 <= self.power <= 1.0:
            raise ValueError(f"setpoint power {self.power} outside 0..1")
        for name in ("angle_x", "angle_y"):
            if abs(getattr(self, name)) > MAX_TILT_DEG:
                raise ValueError(f"setpoint {name} {getattr(self, name)} beyond ±{MAX_TILT_DEG}")
        if not -180.0 <= self.angle_z <= 180.0:
            raise ValueError(f"setpoint angle_z {self.angle_z} outside -180..180")
        if self.flags & ~SETPOINT_FLAGS_MASK or self.flags < 0:
            raise ValueError(f"setpoint flags {self.flags:#x} has reserved bits set")
        mode = self.mode
        if mode not in VerticalMode._value2member_map_:
            raise ValueError(f"setpoint vertical mode {mode} unknown")
        if type(mode) is not VerticalMode:
            object.__setattr__(self, "mode", VerticalMode(mode))  # a plain int given
        if mode == VerticalMode.POWER:
            if self.target != 0.0:
                raise ValueError("a power-mode setpoint has no target")
        elif mode == VerticalMode.CLIMB:
            if abs(self.target) > MAX_CLIMB_MPS:
                raise ValueError(f"setpoint climb {self.target} m/s beyond ±{MAX_CLIMB_MPS:g}")
        elif not 0.0 <= self.target <= MAX_HEIGHT_M:
            raise ValueError(f"setpoint height {self.target} m outside 0..{MAX_HEIGHT_M:g}")

    @property
    def cmd(self) -> int:
        return int(Cmd.SETPOINT if self.mode == VerticalMode.POWER else Cmd.SETPOINT_V)

    # plain ints: an IntFlag's ``&`` costs a microsecond, on the relay's hot path
    @property
    def armed(self) -> bool:
        return bool(self.flags & _ARM_BIT)

    @property
    def failsafe(self) -> bool:
        return bool(self.flags & _FAILSAFE_BIT)

    @property
    def hold(self) -> bool:
        return bool(self.flags & _HOLD_BIT)

    @property
    def vertical(self) -> bool:
        """True for a climb or height setpoint (SETPOINT_V)."""
        return self.mode != VerticalMode.POWER

    def encode_args(self) -> bytes:
        base = _SETPOINT.pack(self.power, self.angle_x, self.angle_y, self.angle_z, self.flags)
        if self.mode == VerticalMode.POWER:
            return base
        return base + _SETPOINT_V_TAIL.pack(int(self.mode), self.target)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, _SETPOINT.size, "SETPOINT")
        try:
            return cls(*_SETPOINT.unpack(args))
        except ValueError as exc:
            raise _bad(RejectKind.BAD_VALUE, str(exc)) from None

    @classmethod
    def decode_v_args(cls, args: bytes) -> Self:
        """The args of a SETPOINT_V frame (0x11): mode POWER there is a bad value."""
        _expect_len(args, _SETPOINT.size + _SETPOINT_V_TAIL.size, "SETPOINT_V")
        mode, target = _SETPOINT_V_TAIL.unpack_from(args, _SETPOINT.size)
        if mode == VerticalMode.POWER or mode not in VerticalMode._value2member_map_:
            raise _bad(RejectKind.BAD_VALUE, f"SETPOINT_V: vertical mode {mode}")
        try:
            power, ax, ay, az, flags = _SETPOINT.unpack_from(args)
            return cls(power, ax, ay, az, flags, VerticalMode(mode), target)
        except ValueError as exc:
            raise _bad(RejectKind.BAD_VALUE, str(exc)) from None


def failsafe_setpoint(last: Setpoint, power: float) -> Setpoint:
    """The failsafe setpoint after ``last``: level, heading kept, ARM|FAILSAFE, ``power``.

    The one rule for the relay's watchdog and the ground station's abort (PROTOCOL.md 7):
    the controller levels and lands itself; ``power`` is its hover hint.
    """
    flags = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)
    return Setpoint(power, 0.0, 0.0, last.angle_z, flags)


def hold_setpoint(last: Setpoint) -> Setpoint:
    """The link-hold setpoint after ``last`` (v3 stage 1, PROTOCOL.md 8): level, heading
    kept, ARM|HOLD, power = the last commanded power (the controller holds its height;
    the power is the fallback of one without a height estimate)."""
    return Setpoint(last.power, 0.0, 0.0, last.angle_z, int(SetpointFlag.ARM | SetpointFlag.HOLD))


@dataclass(frozen=True, slots=True)
class StatusV3:
    """RELAY_STATUS's v3 extension (PROTOCOL.md 8): link holds and the table player. 13 bytes.

    ``hold_count``: holds (stage 1) entered since the relay started; ``hold_ms``: how long
    the current hold has lasted, or the last one lasted once it ended (0: none yet);
    ``hold_timeout_ms``: the relay's hold_timeout, after which a hold becomes FAILSAFE;
    ``player``: :class:`~shared.ids.PlayerState`; ``row``: the row the player is on (or
    ended on), :data:`NO_ROW` for none.
    """

    hold_count: int = 0
    hold_ms: int = 0
    hold_timeout_ms: int = 0
    player: int = 0
    row: int = 0xFFFF

    def __post_init__(self) -> None:
        _u32(self.hold_count, "hold_count")
        _u32(self.hold_ms, "hold_ms")
        for name in ("hold_timeout_ms", "row"):
            if not 0 <= getattr(self, name) <= 0xFFFF:
                raise ValueError(f"{name} {getattr(self, name)} does not fit in u16")
        if self.player not in _PLAYER_STATES:
            raise ValueError(f"player state {self.player}")

    @property
    def row_index(self) -> int | None:
        return None if self.row == NO_ROW else self.row


NO_ROW = 0xFFFF
"""StatusV3.row when the player is on no row."""
_PLAYER_STATES = frozenset(int(s) for s in PlayerState)


@dataclass(frozen=True, slots=True)
class RelayStatus(Message):
    """Relay -> ground station, twice a second (PROTOCOL.md section 6). 26 bytes; in a v3
    session 39, with :class:`StatusV3` appended (``hold``; None = the v2 form)."""

    CMD = Cmd.RELAY_STATUS
    state: RelayState
    serial_up: bool
    uptime_ms: int = 0
    rx_accepted: int = 0
    rx_rejected: int = 0
    serial_tx_frames: int = 0
    serial_rx_frames: int = 0
    failsafe_count: int = 0
    hold: StatusV3 | None = None

    def __post_init__(self) -> None:
        if self.hold is None and self.state == RelayState.HOLD:
            raise ValueError("state HOLD exists in v3 statuses only")
        for name in (
            "uptime_ms",
            "rx_accepted",
            "rx_rejected",
            "serial_tx_frames",
            "serial_rx_frames",
            "failsafe_count",
        ):
            _u32(getattr(self, name), name)

    def encode_args(self) -> bytes:
        v2 = _RELAY_STATUS.pack(
            int(self.state),
            int(self.serial_up),
            self.uptime_ms,
            self.rx_accepted,
            self.rx_rejected,
            self.serial_tx_frames,
            self.serial_rx_frames,
            self.failsafe_count,
        )
        h = self.hold
        if h is None:
            return v2
        return v2 + _RELAY_STATUS_V3.pack(
            h.hold_count, h.hold_ms, h.hold_timeout_ms, h.player, h.row
        )

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        hold: StatusV3 | None = None
        if len(args) > _RELAY_STATUS.size:
            _expect_len(args, _RELAY_STATUS.size + _RELAY_STATUS_V3.size, "RELAY_STATUS v3")
            try:
                hold = StatusV3(*_RELAY_STATUS_V3.unpack_from(args, _RELAY_STATUS.size))
            except ValueError as exc:
                raise _bad(RejectKind.BAD_VALUE, f"RELAY_STATUS v3: {exc}") from None
            args = args[: _RELAY_STATUS.size]
        _expect_len(args, _RELAY_STATUS.size, "RELAY_STATUS")
        state, up, uptime, accepted, rejected, tx, rx, failsafes = _RELAY_STATUS.unpack(args)
        valid = state in _RELAY_STATES and (hold is not None or state != RelayState.HOLD)
        if not valid or up > 1:
            raise _bad(RejectKind.BAD_VALUE, f"RELAY_STATUS: state {state} / serial_up {up}")
        return cls(RelayState(state), bool(up), uptime, accepted, rejected, tx, rx, failsafes, hold)


_RELAY_STATES = frozenset(int(s) for s in RelayState)


NONCE_BYTES = 16
"""Length of the handshake nonces nonce_g and nonce_r (PROTOCOL.md section 5)."""


def _nonce(v: bytes, what: str) -> None:
    if not isinstance(v, bytes) or len(v) != NONCE_BYTES:
        raise ValueError(f"{what} must be {NONCE_BYTES} bytes")


def _version(v: int | None) -> None:
    if v is not None and not PROTOCOL_V2 <= v <= 0xFF:
        raise ValueError(f"protocol version {v}: below {PROTOCOL_V2} or not a u8")


def _take_version(args: bytes, n: int, what: str) -> int | None:
    """The optional version byte after ``n`` bytes of ``args`` (None when absent)."""
    if len(args) <= n:
        _expect_len(args, n, what)
        return None
    _expect_len(args, n + 1, what)
    if args[n] < PROTOCOL_V2:
        raise _bad(RejectKind.BAD_VALUE, f"{what}: protocol version {args[n]}")
    return args[n]


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """``| nonce_g 16 B | [version u8] |``: ground station -> relay, the first step of the
    handshake.

    Sealed with the long-term key K and counter 0; answered with a CHALLENGE. A v2
    ground station sends no version byte (``version`` None); a v3 one asks for its
    highest version (PROTOCOL.md 8).
    """

    CMD = Cmd.HELLO
    nonce_g: bytes
    version: int | None = None

    def __post_init__(self) -> None:
        _nonce(self.nonce_g, "nonce_g")
        _version(self.version)

    def encode_args(self) -> bytes:
        return self.nonce_g if self.version is None else self.nonce_g + bytes([self.version])

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        return cls(bytes(args[:NONCE_BYTES]), _take_version(args, NONCE_BYTES, "HELLO"))

    def session_version(self, ours: int = PROTOCOL_VERSION) -> int:
        """The version of the session this HELLO opens with a peer that speaks ``ours``."""
        return PROTOCOL_V2 if self.version is None else min(ours, self.version)


@dataclass(frozen=True, slots=True)
class _Nonces(Message):
    """``| nonce_g 16 B | nonce_r 16 B |`` (32 bytes)."""

    nonce_g: bytes
    nonce_r: bytes

    def __post_init__(self) -> None:
        _nonce(self.nonce_g, "nonce_g")
        _nonce(self.nonce_r, "nonce_r")

    def encode_args(self) -> bytes:
        return self.nonce_g + self.nonce_r

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, 2 * NONCE_BYTES, cls.__name__)
        return cls(bytes(args[:NONCE_BYTES]), bytes(args[NONCE_BYTES:]))


@dataclass(frozen=True, slots=True)
class Challenge(Message):
    """``| nonce_g 16 B | nonce_r 16 B | [version u8] |``: relay -> ground station, the
    answer to HELLO, with the relay's fresh nonce_r.

    Sealed with K, counter 0. Single use, valid for 2 s. ``version`` (the session's) is
    there only when the HELLO carried one: a v2 ground station sees v2 bytes.
    """

    CMD = Cmd.CHALLENGE
    nonce_g: bytes
    nonce_r: bytes
    version: int | None = None

    def __post_init__(self) -> None:
        _nonce(self.nonce_g, "nonce_g")
        _nonce(self.nonce_r, "nonce_r")
        _version(self.version)

    def encode_args(self) -> bytes:
        v = b"" if self.version is None else bytes([self.version])
        return self.nonce_g + self.nonce_r + v

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        n = 2 * NONCE_BYTES
        version = _take_version(args, n, "CHALLENGE")
        return cls(bytes(args[:NONCE_BYTES]), bytes(args[NONCE_BYTES:n]), version)

    @property
    def session_version(self) -> int:
        return PROTOCOL_V2 if self.version is None else self.version


@dataclass(frozen=True, slots=True)
class Join(_Nonces):
    """Ground station -> relay: take the challenge (sealed with K, counter 0)."""

    CMD = Cmd.JOIN


# --------------------------------------------------------------------------- responses


@dataclass(frozen=True, slots=True)
class Ack(Message):
    """An OK response without arguments (RESET, ENABLE/DISABLE, SET_CONFIG, OUTPUT)."""

    CMD = RESPONSE_BIT
    request: Cmd

    @property
    def cmd(self) -> int:
        return int(self.request) | RESPONSE_BIT


@dataclass(frozen=True, slots=True)
class ErrorResponse(Message):
    """A response with a non-OK status; error responses carry no arguments."""

    CMD = RESPONSE_BIT
    request: int
    error: Status

    def __post_init__(self) -> None:
        _u8(self.request, "request")
        if self.error == Status.OK:
            raise ValueError("an ErrorResponse needs a non-OK status")
        if self.error == Status.BUSY:
            raise ValueError("BUSY answers JOIN only (JoinResponse)")

    @property
    def cmd(self) -> int:
        return (self.request | RESPONSE_BIT) & 0xFF

    @property
    def status(self) -> int:
        return int(self.error)


@dataclass(frozen=True, slots=True)
class ListActiveResponse(Message):
    CMD = Cmd.LIST_ACTIVE | RESPONSE_BIT
    modules: tuple[int, ...]

    def __post_init__(self) -> None:
        for m in self.modules:
            _u8(m, "module")
        U8_LIST.check(self.modules)

    def encode_args(self) -> bytes:
        return U8_LIST.encode(self.modules)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        return cls(U8_LIST.decode(args, 0, "LIST_ACTIVE response"))


@dataclass(frozen=True, slots=True)
class ModuleInfo:
    module: int
    name: str


def _module_info_fields(m: ModuleInfo) -> tuple[Any, ...]:
    return (_u8(m.module, "module"), m.name)


MODULE_LIST: Counted[ModuleInfo] = Counted(
    struct.Struct("<B"), ModuleInfo, _module_info_fields, named=True
)
"""``| count u8 | { module u8 | name_len u8 | name } x count |`` (LIST_SUPPORTED)."""


@dataclass(frozen=True, slots=True)
class ListSupportedResponse(Message):
    CMD = Cmd.LIST_SUPPORTED | RESPONSE_BIT
    modules: tuple[ModuleInfo, ...]

    def encode_args(self) -> bytes:
        return MODULE_LIST.encode(self.modules)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        return cls(MODULE_LIST.decode(args, 0, "LIST_SUPPORTED response"))


@dataclass(frozen=True, slots=True)
class ParamInfo:
    """One parameter as LIST_PARAM reports it."""

    param: int
    type: ParamType
    value: float | int
    name: str

    def raw_value(self) -> bytes:
        """The value's 4 wire bytes, f32 or i32 by the parameter's type."""
        return _F32.pack(self.value) if self.type == ParamType.F32 else _I32.pack(int(self.value))

    def encode(self) -> bytes:
        return PARAM_LIST.encode((self,))[1:]


def _param_info(param: int, ptype: int, raw: bytes, name: str) -> ParamInfo:
    if ptype not in ParamType._value2member_map_:
        raise _bad(RejectKind.BAD_VALUE, f"LIST_PARAM response: unknown parameter type {ptype}")
    t = ParamType(ptype)
    value: float | int = (
        float(_F32.unpack(raw)[0]) if t == ParamType.F32 else int(_I32.unpack(raw)[0])
    )
    return ParamInfo(param, t, value, name)


def _param_info_fields(p: ParamInfo) -> tuple[Any, ...]:
    return (_u8(p.param, "param"), int(p.type), p.raw_value(), p.name)


PARAM_LIST: Counted[ParamInfo] = Counted(
    struct.Struct("<BB4s"), _param_info, _param_info_fields, named=True
)
"""``| count u8 | { param u8 | type u8 | value 4 | name_len u8 | name } x count |``."""


@dataclass(frozen=True, slots=True)
class ListParamResponse(Message):
    CMD = Cmd.LIST_PARAM | RESPONSE_BIT
    params: tuple[ParamInfo, ...]

    @classmethod
    def fill(cls, params: Iterable[ParamInfo]) -> ListParamResponse:
        """As many of ``params`` (in order) as fit in one frame."""
        taken: list[ParamInfo] = []
        size = 1
        for p in params:
            n = len(p.encode())
            if size + n > MAX_ARGS_LEN or len(taken) == 255:
                break
            taken.append(p)
            size += n
        return cls(tuple(taken))

    def encode_args(self) -> bytes:
        return PARAM_LIST.encode(self.params)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        return cls(PARAM_LIST.decode(args, 0, "LIST_PARAM response"))


@dataclass(frozen=True, slots=True)
class CurrOutputResponse(Message):
    CMD = Cmd.CURR_OUTPUT | RESPONSE_BIT
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.values) > MAX_FLOATS:
            raise ValueError(f"at most {MAX_FLOATS} values")

    def encode_args(self) -> bytes:
        return F32_LIST.encode(self.values)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        values = F32_LIST.decode(args, 0, "CURR_OUTPUT response")
        problem = output_problem(values)
        if problem is not None:
            raise _bad(RejectKind.BAD_VALUE, f"CURR_OUTPUT response: {problem}")
        return cls(values)


@dataclass(frozen=True, slots=True)
class CheckerEntry:
    """One LIST_CHECKER log entry: when (ms since controller start), which module, what."""

    time_ms: int
    module: int
    code: int


MAX_CHECKER_ENTRIES = (MAX_ARGS_LEN - 1) // _CHECKER_ENTRY.size  # 71


def _checker_fields(e: CheckerEntry) -> tuple[Any, ...]:
    return (e.time_ms, e.module, e.code)


CHECKER_LIST: Counted[CheckerEntry] = Counted(
    _CHECKER_ENTRY, CheckerEntry, _checker_fields, max_count=MAX_CHECKER_ENTRIES
)
"""``| count u8 | { time_ms u32 | module u8 | code u16 } x count |`` (LIST_CHECKER)."""


@dataclass(frozen=True, slots=True)
class ListCheckerResponse(Message):
    CMD = Cmd.LIST_CHECKER | RESPONSE_BIT
    entries: tuple[CheckerEntry, ...]

    def __post_init__(self) -> None:
        CHECKER_LIST.check(self.entries)

    def encode_args(self) -> bytes:
        return CHECKER_LIST.encode(self.entries)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        return cls(CHECKER_LIST.decode(args, 0, "LIST_CHECKER response"))


@dataclass(frozen=True, slots=True)
class MeasurementResponse(Message):
    CMD = Cmd.REQUEST_MEASUREMENT | RESPONSE_BIT
    module: int
    values: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        _u8(self.module, "module")
        if len(self.values) > MAX_FLOATS:
            raise ValueError(f"at most {MAX_FLOATS} values")

    def encode_args(self) -> bytes:
        return bytes([self.module]) + F32_LIST.encode(self.values)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        if not args:
            raise _bad(RejectKind.SHORT_ARGS, "REQUEST_MEASUREMENT response: missing module")
        values = F32_LIST.decode(args, 1, "REQUEST_MEASUREMENT response")
        problem = measurement_problem(args[0], values)  # shared.ranges: what can be measured
        if problem is not None:
            raise _bad(RejectKind.BAD_VALUE, f"REQUEST_MEASUREMENT response: {problem}")
        return cls(args[0], values)


@dataclass(frozen=True, slots=True)
class JoinResponse(Message):
    """The relay's answer to JOIN: both nonces echoed, status OK (session starts) or BUSY.

    ``| nonce_g 16 B | nonce_r 16 B |`` with status OK or BUSY: unlike every other
    non-OK response, a BUSY one carries its arguments (so the ground station can tell
    that the answer is to its own JOIN).
    """

    CMD = Cmd.JOIN | RESPONSE_BIT
    nonce_g: bytes
    nonce_r: bytes
    busy: bool = False

    def __post_init__(self) -> None:
        _nonce(self.nonce_g, "nonce_g")
        _nonce(self.nonce_r, "nonce_r")

    @property
    def status(self) -> int:
        return int(Status.BUSY if self.busy else Status.OK)

    def encode_args(self) -> bytes:
        return self.nonce_g + self.nonce_r

    @classmethod
    def decode_with_status(cls, status: int, args: bytes) -> JoinResponse:
        if status not in (Status.OK, Status.BUSY):
            raise _bad(RejectKind.BAD_STATUS, f"JOIN response with status {status}")
        _expect_len(args, 2 * NONCE_BYTES, "JOIN response")
        return cls(bytes(args[:NONCE_BYTES]), bytes(args[NONCE_BYTES:]), status == Status.BUSY)


# --------------------------------------------------------------------------- v3 tables

TABLE_DIGEST_BYTES = 32
"""A table's hash: SHA-256 of its bytes (PROTOCOL.md 8)."""
MAX_CHUNK_BYTES = MAX_ARGS_LEN - _TABLE_CHUNK.size
"""Bytes of table data in one TABLE_CHUNK (496)."""


def _digest(v: bytes) -> None:
    if not isinstance(v, bytes) or len(v) != TABLE_DIGEST_BYTES:
        raise ValueError(f"digest must be {TABLE_DIGEST_BYTES} bytes")


@dataclass(frozen=True, slots=True)
class TableLoad(Message):
    """``| size u32 | digest 32 B |``: v3, begin uploading a table of ``size`` bytes whose
    SHA-256 is ``digest`` (any earlier upload is dropped). Answered by the relay (Ack)."""

    CMD = Cmd.TABLE_LOAD
    size: int
    digest: bytes

    def __post_init__(self) -> None:
        _u32(self.size, "size")
        _digest(self.digest)

    def encode_args(self) -> bytes:
        return _TABLE_CHUNK.pack(self.size) + self.digest

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, 4 + TABLE_DIGEST_BYTES, "TABLE_LOAD")
        return cls(_TABLE_CHUNK.unpack_from(args)[0], bytes(args[4:]))


@dataclass(frozen=True, slots=True)
class TableChunk(Message):
    """``| offset u32 | data 1..496 B |``: v3, table bytes at ``offset``. Answered with the
    bytes the relay holds in one piece from 0 (:class:`TableChunkResponse`)."""

    CMD = Cmd.TABLE_CHUNK
    offset: int
    data: bytes

    def __post_init__(self) -> None:
        _u32(self.offset, "offset")
        if not 1 <= len(self.data) <= MAX_CHUNK_BYTES:
            raise ValueError(f"a chunk holds 1..{MAX_CHUNK_BYTES} bytes")

    def encode_args(self) -> bytes:
        return _TABLE_CHUNK.pack(self.offset) + self.data

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        if len(args) <= _TABLE_CHUNK.size:
            raise _bad(RejectKind.SHORT_ARGS, "TABLE_CHUNK: no data")
        return cls(_TABLE_CHUNK.unpack_from(args)[0], bytes(args[_TABLE_CHUNK.size :]))


@dataclass(frozen=True, slots=True)
class TableStart(Message):
    """``| digest 32 B |``: v3, play the uploaded table now, if its bytes hash to
    ``digest`` and its rows are valid (:class:`TableStartResponse`)."""

    CMD = Cmd.TABLE_START
    digest: bytes

    def __post_init__(self) -> None:
        _digest(self.digest)

    def encode_args(self) -> bytes:
        return self.digest

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, TABLE_DIGEST_BYTES, "TABLE_START")
        return cls(bytes(args))


@dataclass(frozen=True, slots=True)
class Heartbeat(Message):
    """v3, no args, never answered: the ground station supervises an onboard table."""

    CMD = Cmd.HEARTBEAT


@dataclass(frozen=True, slots=True)
class TableChunkResponse(Message):
    """``| received u32 |``: the table bytes the relay holds, contiguous from offset 0."""

    CMD = Cmd.TABLE_CHUNK | RESPONSE_BIT
    received: int

    def __post_init__(self) -> None:
        _u32(self.received, "received")

    def encode_args(self) -> bytes:
        return _TABLE_CHUNK.pack(self.received)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, _TABLE_CHUNK.size, "TABLE_CHUNK response")
        return cls(_TABLE_CHUNK.unpack(args)[0])


@dataclass(frozen=True, slots=True)
class TableStartResponse(Message):
    """``| rows u16 | duration_ms u32 |``: the table the relay now plays."""

    CMD = Cmd.TABLE_START | RESPONSE_BIT
    rows: int
    duration_ms: int

    def __post_init__(self) -> None:
        if not 0 <= self.rows <= 0xFFFF:
            raise ValueError("rows does not fit in u16")
        _u32(self.duration_ms, "duration_ms")

    def encode_args(self) -> bytes:
        return _TABLE_START.pack(self.rows, self.duration_ms)

    @classmethod
    def decode_args(cls, args: bytes) -> Self:
        _expect_len(args, _TABLE_START.size, "TABLE_START response")
        return cls(*_TABLE_START.unpack(args))


# --------------------------------------------------------------------------- registry

REQUESTS: dict[int, type[Message]] = {
    cls.CMD: cls
    for cls in (
        Reset,
        EnableDevice,
        DisableDevice,
        SetConfig,
        ListActive,
        ListSupported,
        ListParam,
        Output,
        CurrOutput,
        ListChecker,
        RequestMeasurement,
        Setpoint,
        RelayStatus,
        Hello,
        Challenge,
        Join,
        TableLoad,
        TableChunk,
        TableStart,
        Heartbeat,
    )
}
REQUESTS[Cmd.SETPOINT_V] = Setpoint
"""Request classes by command id (SETPOINT_V, v3, decodes to a :class:`Setpoint` too)."""

RESPONSE_TYPES: dict[int, type[Message]] = {
    Cmd.RESET: Ack,
    Cmd.ENABLE_DEVICE: Ack,
    Cmd.DISABLE_DEVICE: Ack,
    Cmd.SET_CONFIG: Ack,
    Cmd.OUTPUT: Ack,
    Cmd.LIST_ACTIVE: ListActiveResponse,
    Cmd.LIST_SUPPORTED: ListSupportedResponse,
    Cmd.LIST_PARAM: ListParamResponse,
    Cmd.CURR_OUTPUT: CurrOutputResponse,
    Cmd.LIST_CHECKER: ListCheckerResponse,
    Cmd.REQUEST_MEASUREMENT: MeasurementResponse,
}
"""Each answered request (by command id) -> the class of its OK response: the one
declaration of the request/response pairing (a non-OK answer is an :class:`ErrorResponse`).
SETPOINT and the relay-level commands have none."""


RELAY_RESPONSE_TYPES: dict[int, type[Message]] = {
    Cmd.TABLE_LOAD: Ack,
    Cmd.TABLE_CHUNK: TableChunkResponse,
    Cmd.TABLE_START: TableStartResponse,
}
"""The v3 relay-level requests the relay itself answers (PROTOCOL.md 8), the same way."""


def response_type(request: Message) -> type[Message] | None:
    """The class of ``request``'s OK response (:data:`RESPONSE_TYPES`,
    :data:`RELAY_RESPONSE_TYPES`), None if unanswered."""
    return RESPONSE_TYPES.get(request.cmd) or RELAY_RESPONSE_TYPES.get(request.cmd)


RESPONSES: dict[int, type[Message]] = {
    cls.CMD: cls
    for cls in (*RESPONSE_TYPES.values(), *RELAY_RESPONSE_TYPES.values())
    if cls is not Ack
}
"""OK-response classes with arguments, by response cmd byte."""

ACK_COMMANDS = frozenset(Cmd(c) for c, cls in RESPONSE_TYPES.items() if cls is Ack)
"""Commands whose OK response has no arguments."""

ANSWERED_COMMANDS = frozenset(
    ACK_COMMANDS | {c for c, cls in RESPONSE_TYPES.items() if cls is not Ack}
)
"""Commands that the controller answers (everything but SETPOINT and relay-level ones)."""
RELAY_ANSWERED = frozenset(Cmd(c) for c in RELAY_RESPONSE_TYPES)
"""v3 relay-level commands that the relay answers."""


def to_frame(msg: Message, seq: int = 0) -> Frame:
    return Frame(cmd=msg.cmd, seq=seq, status=msg.status, args=msg.encode_args())


def encode(msg: Message, seq: int = 0) -> bytes:
    """The wire bytes of ``msg`` as a frame with sequence number ``seq``."""
    return encode_frame(to_frame(msg, seq))


def from_frame(frame: Frame) -> Message:
    """The typed message in ``frame``. Raises :class:`FrameError` with its kind."""
    if not frame.is_response:
        req = REQUESTS.get(frame.cmd)
        if req is None:
            raise _bad(RejectKind.UNKNOWN_CMD, f"unknown command {frame.cmd:#04x}")
        if frame.status != 0:
            raise _bad(
                RejectKind.BAD_STATUS, f"request {frame.cmd:#04x} with status {frame.status}"
            )
        if frame.cmd == Cmd.SETPOINT_V:
            return Setpoint.decode_v_args(frame.args)
        return req.decode_args(frame.args)
    base = frame.base_cmd
    if base == Cmd.JOIN:
        return JoinResponse.decode_with_status(frame.status, frame.args)
    if base not in ANSWERED_COMMANDS and base not in RELAY_ANSWERED:
        raise _bad(RejectKind.UNKNOWN_CMD, f"unknown response {frame.cmd:#04x}")
    if frame.status != Status.OK:
        if frame.status not in Status._value2member_map_ or frame.status == Status.BUSY:
            raise _bad(RejectKind.BAD_STATUS, f"unknown status {frame.status}")
        _expect_len(frame.args, 0, "error response")
        return ErrorResponse(base, Status(frame.status))
    if base in ACK_COMMANDS or RELAY_RESPONSE_TYPES.get(base) is Ack:
        _expect_len(frame.args, 0, f"{Cmd(base).name} response")
        return Ack(Cmd(base))
    return RESPONSES[frame.cmd].decode_args(frame.args)


def decode(data: bytes) -> Message:
    """Decode one frame's bytes straight to a message (UDP payloads, tests)."""
    return from_frame(decode_frame(data))
