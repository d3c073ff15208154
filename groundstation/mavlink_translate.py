"""quadlink <-> MAVLink 2, pure: flight-log records in, MAVLink messages out, and back.

No sockets, no tasks, no clock of its own (``clock`` is injected): the asyncio wiring is
:mod:`groundstation.mavlink`. pymavlink (common dialect) is used as the codec only
(:class:`MavCodec`: ``MAVLink.send`` into a byte collector, ``parse_buffer``).

Out (:class:`Translator`), from the same records the flight log and the dashboard get:

* ``quat`` (the controller's attitude quaternion, 10 Hz) -> ATTITUDE, ATTITUDE_QUATERNION
  and VFR_HUD (height and climb from the last ``vertical``, throttle from the last
  ``setpoint``; NaN height/climb for a controller that reports none);
* ``event`` / ``error`` -> STATUSTEXT with a MAVLink severity (:data:`EVENT_SEVERITY`),
  chunked (MAVLink 2 ``id``/``chunk_seq``) past 50 bytes;
* :meth:`Translator.heartbeat` (1 Hz) -> HEARTBEAT (MAV_TYPE_QUADROTOR,
  MAV_AUTOPILOT_GENERIC, the armed bit, :meth:`Translator.system_status`) and SYS_STATUS
  (link loss as drop_rate_comm).

Frames: quadlink's world is Z up with the heading from world X towards world Y, its body
X forward, Y left, Z up (docs/DESIGN.md: angle_x > 0 rolls right, angle_y > 0 pitches
forward); MAVLink's are NED / FRD. The same rotation in MAVLink's frames is
``(w, x, -y, -z)`` (a half turn about X on both sides), so roll is angle_x, pitch is
-angle_y and yaw is minus the heading.

In (:meth:`Translator.incoming`): each MAVLink message for this system becomes one
:data:`Intent` (arm, disarm, sticks, parameter requests, a command we do not support);
the wiring decides and answers.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from groundstation.mavlink_params import MavParam
from shared.extras import require
from shared.ids import SetpointFlag

MAV_CMD_COMPONENT_ARM_DISARM = 400
"""MAVLink's command id (common.xml), here once for the endpoint and its tests."""
FORCE_MAGIC = 21196
"""param2 of ARM_DISARM that asks to skip checks: never honoured here."""
STATUSTEXT_CHUNK = 50
STATUSTEXT_MAX_CHUNKS = 4
HEARTBEAT_PERIOD_S = 1.0
COMPONENT_ID = 1
"""MAV_COMP_ID_AUTOPILOT1: the vehicle is one system with one component."""
DEFAULT_SYSID = 1

# MAV_SEVERITY
EMERGENCY, ALERT, CRITICAL, ERROR, WARNING, NOTICE, INFO, DEBUG = range(8)

EVENT_SEVERITY: dict[str, int] = {
    "arm_requested": INFO,
    "armed": NOTICE,
    "arm_failed": WARNING,
    "mavlink_arm_refused": WARNING,
    "disarmed": NOTICE,
    "kill": WARNING,
    "abort": ALERT,
    "abort_disarm": WARNING,
    "abort_timeout": CRITICAL,
    "failsafe": ALERT,
    "landed": WARNING,
    "control_back": NOTICE,
    "controller_failsafe": ALERT,
    "controller_disarmed": WARNING,
    "link_lost": CRITICAL,
    "link_back": NOTICE,
    "serial_down": CRITICAL,
    "serial_back": NOTICE,
    "hold": CRITICAL,  # protocol v3: the relay holds (its RELAY_STATUS state HOLD)
    "hold_end": NOTICE,
    "mavlink_hold": CRITICAL,
    "mavlink_land": ALERT,
    "mavlink_control_back": NOTICE,
    "mavlink_lost": WARNING,
    "device_removed": WARNING,
}
"""Event name (flight-log ``event`` records) -> MAV_SEVERITY; any other event is INFO."""

SETPOINT_ARM = int(SetpointFlag.ARM)
SETPOINT_FAILSAFE = int(SetpointFlag.FAILSAFE)
EVENT_TEXT: dict[str, str] = {
    "arm_requested": "arming: power held at 0 until the controller confirms",
    "disarmed": "disarmed",
}
"""Events whose ``detail`` is only a setpoint source name: the text a GCS shows instead."""

_DISARMING_EVENTS = frozenset({"disarmed", "controller_disarmed", "arm_failed", "kill"})


def mavlink_module() -> Any:
    """pymavlink's common dialect, MAVLink 2 (the ``[mavlink]`` extra)."""
    return require("pymavlink.dialects.v20.common", "mavlink")


def flu_to_ned(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    """quadlink's attitude quaternion (body FLU -> world, Z up) in MAVLink's FRD -> NED."""
    w, x, y, z = q
    return (w, x, -y, -z)


def euler_ned(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians of an FRD -> NED quaternion (Z-Y-X, MAVLink's ATTITUDE)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class _Collector:
    """The file pymavlink's MAVLink.send writes a packed message to."""

    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, b: bytes) -> None:
        self.data += b


class MavCodec:
    """pymavlink as the codec only: messages <-> MAVLink 2 bytes; no I/O."""

    def __init__(self, sysid: int, compid: int = COMPONENT_ID) -> None:
        self.m = mavlink_module()
        self._out = _Collector()
        self.mav = self.m.MAVLink(self._out, srcSystem=sysid, srcComponent=compid)
        self._in = self.m.MAVLink(None)
        self._in.robust_parsing = True
        self.bad = 0
        """Bytes pymavlink could not parse (bad CRC, junk), counted and dropped."""

    def encode(self, msg: Any) -> bytes:
        self.mav.send(msg)
        data = bytes(self._out.data)
        self._out.data.clear()
        return data

    def decode(self, data: bytes) -> list[Any]:
        try:
            msgs = self._in.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input even when robust
            self.bad += 1
            return []
        good = [m for m in msgs if m.get_type() != "BAD_DATA"]
        self.bad += len(msgs) - len(good)
        return good


# ---------------------------------------------------------------------- intents


@dataclass(frozen=True, slots=True)
class Source:
    """Who sent a message: MAVLink system and component."""

    system: int
    component: int


@dataclass(frozen=True, slots=True)
class Arm:
    source: Source
    forced: bool


@dataclass(frozen=True, slots=True)
class Disarm:
    source: Source


@dataclass(frozen=True, slots=True)
class Unsupported:
    source: Source
    command: int


@dataclass(frozen=True, slots=True)
class Sticks:
    """MANUAL_CONTROL, each axis -1..1 (x forward, y right, r yaw right, z thrust)."""

    source: Source
    x: float
    y: float
    z: float
    r: float


@dataclass(frozen=True, slots=True)
class ParamList:
    source: Source


@dataclass(frozen=True, slots=True)
class ParamRead:
    source: Source
    name: str
    index: int


@dataclass(frozen=True, slots=True)
class ParamSet:
    source: Source
    name: str
    value: float


@dataclass(frozen=True, slots=True)
class MissionList:
    source: Source
    mission_type: int


Intent = Arm | Disarm | Unsupported | Sticks | ParamList | ParamRead | ParamSet | MissionList

MANUAL_SCALE = 1000.0
"""MANUAL_CONTROL axes are -1000..1000 (thrust 0..1000)."""


def _text(v: Any) -> str:
    if isinstance(v, bytes):
        v = v.decode("ascii", "replace")
    return str(v).split("\x00", 1)[0].strip()


def _axis(v: Any) -> float:
    try:
        f = float(v) / MANUAL_SCALE
    except (TypeError, ValueError):
        return 0.0
    return max(-1.0, min(1.0, f)) if math.isfinite(f) else 0.0


# ---------------------------------------------------------------------- translator


@dataclass
class VehicleView:
    """What the records said last: the state the MAVLink side reports."""

    armed: bool = False
    relay_state: str | None = None
    aborting: bool = False
    hold: bool = False
    quat: tuple[float, float, float, float] | None = None
    rates_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    height_m: float | None = None
    vz_mps: float | None = None
    power: float = 0.0
    loss_pct: float = 0.0
    timeouts: int = 0


class Translator:
    """Records -> MAVLink messages, MAVLink messages -> intents, for system ``sysid``."""

    def __init__(self, sysid: int, clock: Callable[[], float], compid: int = COMPONENT_ID) -> None:
        self.m = mavlink_module()
        self.sysid = sysid
        self.compid = compid
        self._clock = clock
        self._t0 = clock()
        self.view = VehicleView()
        self._text_id = 0
        self._last_error = ""

    def boot(self) -> None:
        """``time_boot_ms`` counts from now (the session's start: a simulator may take
        minutes to start before it, Betaflight SITL waiting for its lock)."""
        self._t0 = self._clock()

    def _boot_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000.0) & 0xFFFFFFFF

    # ------------------------------------------------------------------ out

    def system_status(self) -> int:
        v, m = self.view, self.m
        if v.relay_state == "FAILSAFE" or v.aborting:
            return int(m.MAV_STATE_EMERGENCY)
        if v.relay_state == "HOLD" or v.hold:
            return int(m.MAV_STATE_CRITICAL)
        return int(m.MAV_STATE_ACTIVE if v.armed else m.MAV_STATE_STANDBY)

    def heartbeat(self) -> list[Any]:
        m, v = self.m, self.view
        mode = m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
        if v.armed:
            mode |= m.MAV_MODE_FLAG_SAFETY_ARMED
        sensors = (
            m.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | m.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | m.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        )
        drop = max(0, min(10000, round(v.loss_pct * 100.0)))  # centi-percent
        return [
            m.MAVLink_heartbeat_message(
                m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_GENERIC, mode, 0, self.system_status(), 3
            ),
            m.MAVLink_sys_status_message(
                *(sensors, sensors, sensors, 0),
                *(0xFFFF, -1, -1),  # battery: unknown
                *(drop, min(v.timeouts, 0xFFFF), 0, 0, 0, 0),
            ),
        ]

    def statustext(self, severity: int, text: str) -> list[Any]:
        """``text`` as STATUSTEXT, in 50-byte chunks (one id per text) when it is longer."""
        chunks: list[bytes] = []
        cur = b""
        for ch in text:
            b = ch.encode("utf-8")
            if len(cur) + len(b) > STATUSTEXT_CHUNK:
                chunks.append(cur)
                cur = b""
            cur += b
        chunks.append(cur)
        if len(chunks) > STATUSTEXT_MAX_CHUNKS:
            chunks = chunks[:STATUSTEXT_MAX_CHUNKS]
            chunks[-1] = chunks[-1][: STATUSTEXT_CHUNK - 3] + b"..."
        if len(chunks) == 1:
            return [self.m.MAVLink_statustext_message(severity, chunks[0], 0, 0)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")  # the receiver needs a short last chunk to know it is the last
        self._text_id = self._text_id % 0xFFFF + 1
        return [
            self.m.MAVLink_statustext_message(severity, c, self._text_id, i)
            for i, c in enumerate(chunks)
        ]

    def event_text(self, name: str, detail: str) -> list[Any]:
        text = EVENT_TEXT.get(name) or (f"{name}: {detail}" if detail else name)
        return self.statustext(EVENT_SEVERITY.get(name, INFO), text)

    def on_record(self, rec: Mapping[str, Any]) -> list[Any]:
        """One flight-log record; the MAVLink messages it makes (often none)."""
        kind = rec.get("type")
        v = self.view
        if kind == "quat":
            v.quat = (float(rec["w"]), float(rec["x"]), float(rec["y"]), float(rec["z"]))
            return self._attitude()
        if kind == "attitude":
            v.rates_dps = (float(rec["rate_x"]), float(rec["rate_y"]), float(rec["rate_z"]))
        elif kind == "vertical":
            v.height_m, v.vz_mps = float(rec["height"]), float(rec["vz"])
        elif kind == "setpoint":
            v.power = float(rec["power"])
            flags = int(rec["flags"])
            if not flags & SETPOINT_ARM:
                v.armed = v.aborting = v.hold = False
            elif flags & SETPOINT_FAILSAFE:
                v.aborting = True  # the controller levels and lands itself
        elif kind == "relay_status":
            v.relay_state = str(rec.get("state"))
        elif kind == "link":
            v.loss_pct = float(rec.get("loss_pct") or 0.0)
            v.timeouts = int(rec.get("timeouts") or 0)
        elif kind == "event":
            return self._event(str(rec.get("name", "")), str(rec.get("detail", "")))
        elif kind == "error":
            self._last_error = str(rec.get("message", ""))
            return self.statustext(ERROR, self._last_error)
        return []

    def _event(self, name: str, detail: str) -> list[Any]:
        v = self.view
        if name == "armed":
            v.armed = True
        elif name in _DISARMING_EVENTS:
            v.armed = v.aborting = v.hold = False
        elif name in ("abort", "mavlink_land", "controller_failsafe"):
            v.aborting, v.hold = True, False
        elif name == "mavlink_hold":
            v.hold = True
        elif name == "mavlink_control_back":
            v.hold = False
        if detail and detail == self._last_error:
            return []  # the error record just before said it (arm_failed repeats it)
        return self.event_text(name, detail)

    def _attitude(self) -> list[Any]:
        v, m = self.view, self.m
        assert v.quat is not None
        q = flu_to_ned(v.quat)
        roll, pitch, yaw = euler_ned(q)
        rx, ry, rz = (math.radians(r) for r in v.rates_dps)
        t = self._boot_ms()
        heading = round(math.degrees(yaw)) % 360
        alt = math.nan if v.height_m is None else v.height_m
        climb = math.nan if v.vz_mps is None else v.vz_mps
        throttle = max(0, min(100, round(v.power * 100.0)))
        return [
            m.MAVLink_attitude_message(t, roll, pitch, yaw, rx, -ry, -rz),
            m.MAVLink_attitude_quaternion_message(t, *q, rx, -ry, -rz, (0.0, 0.0, 0.0, 0.0)),
            m.MAVLink_vfr_hud_message(0.0, 0.0, heading, throttle, alt, climb),
        ]

    def param_value(self, row: MavParam, count: int) -> Any:
        return self.m.MAVLink_param_value_message(
            row.name.encode("ascii"), row.value, self.m.MAV_PARAM_TYPE_REAL32, count, row.index
        )

    def command_ack(self, command: int, result: int, to: Source) -> Any:
        return self.m.MAVLink_command_ack_message(command, result, 0, 0, to.system, to.component)

    def mission_count(self, to: Source, mission_type: int) -> Any:
        return self.m.MAVLink_mission_count_message(to.system, to.component, 0, mission_type, 0)

    # ------------------------------------------------------------------ in

    def _for_us(self, msg: Any) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.sysid)

    def incoming(self, msg: Any) -> Intent | None:
        """One received MAVLink message as an intent; None for what is not for us."""
        kind = msg.get_type()
        if kind == "HEARTBEAT" or not self._for_us(msg):
            return None
        src = Source(msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "MANUAL_CONTROL":
            return Sticks(src, _axis(msg.x), _axis(msg.y), _axis(msg.z), _axis(msg.r))
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if kind == "COMMAND_LONG" and msg.command == MAV_CMD_COMPONENT_ARM_DISARM:
                if round(msg.param1) == 1:
                    return Arm(src, round(msg.param2) == FORCE_MAGIC)
                return Disarm(src)
            return Unsupported(src, int(msg.command))
        if kind == "PARAM_REQUEST_LIST":
            return ParamList(src)
        if kind == "PARAM_REQUEST_READ":
            return ParamRead(src, _text(msg.param_id), int(msg.param_index))
        if kind == "PARAM_SET":
            return ParamSet(src, _text(msg.param_id), float(msg.param_value))
        if kind == "MISSION_REQUEST_LIST":
            return MissionList(src, int(getattr(msg, "mission_type", 0)))
        return None
