"""Joystick flight logic, pure: mapping files, stick shaping, arming rules, slew, heading.

Nothing here touches pygame: :class:`StickPilot` is fed events (``axis``, ``button``,
``added``, ``removed``) by the thin pygame layer in :mod:`groundstation.joystick_flight`
(or by a test) and asked for a setpoint at every 10 Hz tick. Event handlers return an
:class:`Action` telling the caller what happened (armed, refused, kill, abort...).

Mapping file (TOML), one per device layout; see ``groundstation/mappings/*.toml``::

    name = "Xbox-style gamepad"
    match = ["xbox", "x-box", "xinput"]      # substrings of the SDL device name
    [axes.angle_x]  id = 3  invert = false  deadzone = 0.08  expo = 0.3
    [axes.angle_y]  id = 4  invert = true   deadzone = 0.08  expo = 0.3
    [axes.yaw]      id = 0  deadzone = 0.1  expo = 0.2
    [axes.power]    id = 5  range = "full"  # trigger: -1 (released) .. +1 -> 0 .. 1
    [buttons]       arm = 0  disarm = 1  kill = 3
    [limits]        max_tilt_deg = 20  max_yaw_rate_dps = 90  power_max = 0.8
                    power_rise_per_s = 0.5  power_fall_per_s = 1.0
    [climb]         enabled = false  max_climb_mps = 1.0  max_sink_mps = 0.7  deadzone = 0.1

``[climb] enabled = true`` (off by default, in no shipped mapping) makes the power axis a
climb-rate stick for a controller that holds height (docs/GROUNDSTATION.md "Joystick"):
its whole travel -1..+1 is -max_sink_mps..+max_climb_mps, the centre (± deadzone) holds
the height; the setpoints are SETPOINT_V climb setpoints with ``power_max`` as the
ceiling. Arming needs the stick at or below the centre, the disarm button the stick
fully down (a descent: on the ground it idles the motors) and the controller's land
detector saying the vehicle is on the ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from groundstation.errors import GroundStationError
from shared.ids import SetpointFlag, VerticalMode
from shared.messages import ARM_MAX_POWER, Setpoint
from shared.quaternion import wrap_deg
from shared.settings import read_toml

POWER_ZERO = 0.02
"""Arming needs the power stick at or below this (0..1)."""
ARM_HOLD_S = 0.5
"""After arming, power is held at 0 this long: the controller arms only on an ARM setpoint
with power < ARM_MAX_POWER, so the first ones must go out at zero whatever the stick does."""
DISARM_POWER_MAX = ARM_MAX_POWER
"""The disarm button works only with the power this low (landed); kill always works."""


MIN_POWER_FALL_PER_S = 0.5
"""Releasing the power control brings full power to zero within 2 s at most: below this the
power stays up after the release and the disarm button (power at zero only) is refused."""
MAX_POWER_FALL_PER_S = 20.0
MIN_POWER_RISE_PER_S = 0.05
MAX_POWER_RISE_PER_S = 5.0
"""Power may rise from 0 to 1 in 0.2 s at the fastest (a bump on the trigger is not a jump)."""


class MappingError(GroundStationError):
    """A mapping file that cannot be used; one line naming the file and field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class AxisMap(_Model):
    id: Annotated[int, Field(ge=0, le=63)]
    invert: bool = False
    deadzone: Annotated[float, Field(ge=0.0, le=0.5)] = 0.08
    expo: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0


class PowerMap(_Model):
    id: Annotated[int, Field(ge=0, le=63)]
    invert: bool = False
    deadzone: Annotated[float, Field(ge=0.0, le=0.5)] = 0.03
    range: Literal["full", "half"] = "full"
    """full: the whole travel -1..+1 is 0..1 (triggers, throttle sticks);
    half: only the upper half 0..+1 (a spring-centred stick; centre = 0)."""


class Axes(_Model):
    angle_x: AxisMap
    angle_y: AxisMap
    yaw: AxisMap
    power: PowerMap


class Buttons(_Model):
    arm: Annotated[int, Field(ge=0, le=127)]
    disarm: Annotated[int, Field(ge=0, le=127)]
    kill: Annotated[int, Field(ge=0, le=127)]


class Limits(_Model):
    max_tilt_deg: Annotated[float, Field(gt=0.0, le=90.0)] = 20.0
    max_yaw_rate_dps: Annotated[float, Field(gt=0.0, le=720.0)] = 90.0
    power_max: Annotated[float, Field(gt=0.0, le=1.0)] = 0.8
    power_rise_per_s: Annotated[float, Field(gt=0.0)] = 0.5
    power_fall_per_s: Annotated[float, Field(gt=0.0)] = 1.0


class Climb(_Model):
    """The optional climb-rate mode of the power axis (off by default)."""

    enabled: bool = False
    max_climb_mps: Annotated[float, Field(gt=0.0, le=5.0)] = 1.0
    max_sink_mps: Annotated[float, Field(gt=0.0, le=5.0)] = 0.7
    deadzone: Annotated[float, Field(ge=0.0, le=0.5)] = 0.1
    """Around the centre: hold the height."""


CLIMB_DISARM_STICK = -0.9
"""Climb mode: the disarm button needs the power stick at least this far down (-1..+1)."""


class Mapping(_Model):
    name: str
    match: list[str] = []
    axes: Axes
    buttons: Buttons
    limits: Limits = Limits()
    climb: Climb = Climb()

    def matches(self, device_name: str) -> bool:
        low = device_name.lower()
        return any(m.lower() in low for m in self.match)


def load_mapping(path: Path, max_tilt: float | None = None) -> Mapping:
    """Read a mapping file; ``max_tilt`` (the --max-tilt option) caps its tilt limit."""
    data = read_toml(path, MappingError)
    return mapping_from_dict(data, str(path), max_tilt)


def mapping_from_dict(data: dict[str, object], where: str, max_tilt: float | None) -> Mapping:
    try:
        m = Mapping.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(x) for x in e["loc"]) or "file"
        more = f" (+{len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise MappingError(f"{where}: {loc}: {e['msg']}{more}") from None
    b = m.buttons
    if len({b.arm, b.disarm, b.kill}) != 3:
        raise MappingError(f"{where}: buttons: arm, disarm and kill must be different buttons")
    _check_axes_and_rates(m, where)
    if max_tilt is not None and m.limits.max_tilt_deg > max_tilt:
        m = m.model_copy(update={"limits": m.limits.model_copy(update={"max_tilt_deg": max_tilt})})
    return m


def _check_axes_and_rates(m: Mapping, where: str) -> None:
    """What the types cannot say: one axis per function, rates that keep the kill path."""
    seen: dict[int, str] = {}
    for name in ("angle_x", "angle_y", "yaw", "power"):
        axis = getattr(m.axes, name).id
        if axis in seen:
            raise MappingError(
                f"{where}: axes.{name}.id: axis {axis} is already axes.{seen[axis]}.id; "
                "every function needs its own axis"
            )
        seen[axis] = name
    lim = m.limits
    fall, rise = lim.power_fall_per_s, lim.power_rise_per_s
    if not MIN_POWER_FALL_PER_S <= fall <= MAX_POWER_FALL_PER_S:
        raise MappingError(
            f"{where}: limits.power_fall_per_s: {fall:g} /s outside "
            f"{MIN_POWER_FALL_PER_S:g} .. {MAX_POWER_FALL_PER_S:g} (releasing the power "
            "control must bring power to zero within 2 s, so that disarm works)"
        )
    if not MIN_POWER_RISE_PER_S <= rise <= MAX_POWER_RISE_PER_S:
        raise MappingError(
            f"{where}: limits.power_rise_per_s: {rise:g} /s outside "
            f"{MIN_POWER_RISE_PER_S:g} .. {MAX_POWER_RISE_PER_S:g}"
        )
    if fall < rise:
        raise MappingError(
            f"{where}: limits.power_fall_per_s: {fall:g} /s is slower than power_rise_per_s "
            f"{rise:g} /s; power must come down at least as fast as it goes up"
        )


def device_problem(m: Mapping, axes: int, buttons: int) -> str | None:
    """Why a device with ``axes`` axes and ``buttons`` buttons cannot be flown with ``m``
    (a control it lacks, the kill button above all), or None."""
    for name in ("kill", "disarm", "arm"):
        button = getattr(m.buttons, name)
        if button >= buttons:
            return f"mapping {m.name!r} needs button {button} for {name}; it has {buttons}"
    for name in ("power", "angle_x", "angle_y", "yaw"):
        axis = getattr(m.axes, name).id
        if axis >= axes:
            return f"mapping {m.name!r} needs axis {axis} for {name}; it has {axes}"
    return None


def shipped_mappings() -> dict[str, Path]:
    """The mappings shipped inside the package, by file stem."""
    base = resources.files("groundstation") / "mappings"
    out: dict[str, Path] = {}
    for entry in base.iterdir():
        if entry.name.endswith(".toml"):
            out[entry.name[:-5]] = Path(str(entry))
    return dict(sorted(out.items()))


DEFAULT_MAPPING = "xbox"


def mapping_for(device_name: str, max_tilt: float | None = None) -> Mapping:
    """The shipped mapping whose ``match`` fits ``device_name`` (else the Xbox layout)."""
    ship = shipped_mappings()
    loaded = {k: load_mapping(p, max_tilt) for k, p in ship.items()}
    for m in loaded.values():
        if m.matches(device_name):
            return m
    return loaded[DEFAULT_MAPPING]


# ---------------------------------------------------------------------- shaping


def shape(x: float, deadzone: float, expo: float) -> float:
    """Deadzone (rescaled so the output still reaches ±1), then expo; -1..1 in and out."""
    if not math.isfinite(x):
        return 0.0
    x = max(-1.0, min(1.0, x))
    a = abs(x)
    if a <= deadzone:
        return 0.0
    y = (a - deadzone) / (1.0 - deadzone)
    y = (1.0 - expo) * y + expo * y**3
    return math.copysign(y, x)


def power_of(raw: float, pm: PowerMap) -> float:
    """Power 0..1 from the raw axis value."""
    if not math.isfinite(raw):
        return 0.0
    v = max(-1.0, min(1.0, -raw if pm.invert else raw))
    p = (v + 1.0) / 2.0 if pm.range == "full" else max(0.0, v)
    if p <= pm.deadzone:
        return 0.0
    return (p - pm.deadzone) / (1.0 - pm.deadzone)


def slew(current: float, target: float, dt: float, rise: float, fall: float) -> float:
    if target > current:
        return min(target, current + rise * dt)
    return max(target, current - fall * dt)


# ---------------------------------------------------------------------- the pilot


class Action(Enum):
    NONE = "none"
    ARMED = "armed"
    ARM_REFUSED = "arm_refused"
    DISARMED = "disarmed"
    DISARM_REFUSED = "disarm_refused"
    KILL = "kill"
    DEVICE_ADDED = "device_added"
    DEVICE_IGNORED = "device_ignored"
    DEVICE_REMOVED = "device_removed"
    ABORT = "abort"


@dataclass(frozen=True, slots=True)
class Outcome:
    action: Action
    detail: str = ""


@dataclass(frozen=True, slots=True)
class Sticks:
    """The shaped pilot input at one tick (the ``sticks`` log record)."""

    power: float
    angle_x: float
    angle_y: float
    yaw_rate: float
    angle_z: float
    armed: bool


class StickPilot:
    """Pilot state from device events; one active device at a time."""

    def __init__(self, mapping: Mapping) -> None:
        self.mapping = mapping
        self.device: int | None = None
        self.device_name = ""
        self.raw: dict[int, float] = {}
        self.armed = False
        self.power = 0.0
        self.heading = 0.0
        self.lost = False
        """The active device disappeared: never take its (recentred) values again."""
        self._last_t: float | None = None
        self._armed_t: float | None = None
        self.climb: float | None = None
        """Climb mode: the climb rate of the last :meth:`sticks` (m/s; None in power mode or
        while the first setpoints after arming still go out at power 0)."""
        self.airborne: bool | None = None
        """The controller's land detector (telemetry; None: not known yet). Climb mode's
        disarm button needs it False: the stick alone cannot tell the ground."""

    # -------------------------------------------------------------- events

    def added(
        self, instance: int, name: str, axes: dict[int, float], buttons: int | None = None
    ) -> Outcome:
        """A device appeared (``buttons``: how many it has, when known)."""
        if self.device is not None or self.lost:
            why = "abort in progress" if self.lost else f"already flying with {self.device_name}"
            return Outcome(Action.DEVICE_IGNORED, f"{name}: not used ({why})")
        if buttons is not None:
            problem = device_problem(self.mapping, len(axes), buttons)
            if problem is not None:  # e.g. no kill button on this device: never fly it
                return Outcome(Action.DEVICE_IGNORED, f"{name}: not used ({problem})")
        self.device, self.device_name = instance, name
        self.raw = dict(axes)
        return Outcome(Action.DEVICE_ADDED, name)

    def removed(self, instance: int) -> Outcome:
        if instance != self.device:
            return Outcome(Action.NONE)
        name = self.device_name
        self.device = None
        self.raw = {}  # whatever arrives for it now is SDL's recentred 0.0, not the pilot
        if self.armed:
            self.lost = True
            self.armed = False  # the session's abort procedure flies from here on
            return Outcome(Action.ABORT, f"{name} disappeared while armed")
        return Outcome(Action.DEVICE_REMOVED, name)

    def axis(self, instance: int, axis: int, value: float) -> None:
        if instance == self.device:
            self.raw[axis] = value

    def button(self, instance: int, button: int) -> Outcome:
        if instance != self.device:
            return Outcome(Action.NONE)
        b = self.mapping.buttons
        if button == b.kill:
            was = self.armed
            self.armed = False
            self.power = 0.0
            return Outcome(Action.KILL, "kill button" + ("" if was else " (was not armed)"))
        if button == b.arm:
            return self.try_arm()
        if button == b.disarm:
            if not self.armed:
                return Outcome(Action.NONE)
            if self.mapping.climb.enabled:
                if self.stick() > CLIMB_DISARM_STICK:
                    return Outcome(
                        Action.DISARM_REFUSED, "climb mode: hold the stick fully down (or use kill)"
                    )
                if self.airborne is not False:
                    return Outcome(
                        Action.DISARM_REFUSED,
                        "climb mode: the controller does not report the vehicle on the ground "
                        "yet (or use kill)",
                    )
                self.armed = False
                self.power = 0.0
                return Outcome(Action.DISARMED, "disarm button")
            if self.power > DISARM_POWER_MAX or self.target_power() > DISARM_POWER_MAX:
                return Outcome(Action.DISARM_REFUSED, "lower the power to zero first (or use kill)")
            self.armed = False
            self.power = 0.0
            return Outcome(Action.DISARMED, "disarm button")
        return Outcome(Action.NONE)

    def controller_armed(self) -> None:
        """The controller confirmed arming: the hold at zero power starts (again) now."""
        if self.armed:
            self.power = 0.0
            self._armed_t = None

    def controller_not_armed(self) -> None:
        """The controller did not arm: disarmed here too; the pilot may arm again."""
        self.armed = False
        self.power = 0.0

    def relay_landed(self) -> None:
        """The relay landed and disarmed the vehicle: the pilot must arm again."""
        self.armed = False
        self.power = 0.0

    # -------------------------------------------------------------- sticks

    def _shaped(self, name: str) -> float:
        am: AxisMap = getattr(self.mapping.axes, name)
        v = self.raw.get(am.id, 0.0)
        return shape(-v if am.invert else v, am.deadzone, am.expo)

    def target_power(self) -> float:
        pm = self.mapping.axes.power
        if self.device is None or pm.id not in self.raw:
            return 0.0
        if self.mapping.climb.enabled:
            return 0.0 if self.climb_target() <= 0.0 else self.mapping.limits.power_max
        return power_of(self.raw[pm.id], pm) * self.mapping.limits.power_max

    def stick(self) -> float:
        """The power axis, -1..+1 (inverted as mapped; 0 when unseen or no device)."""
        pm = self.mapping.axes.power
        if self.device is None or pm.id not in self.raw:
            return 0.0
        v = self.raw[pm.id]
        if not math.isfinite(v):
            return 0.0
        return max(-1.0, min(1.0, -v if pm.invert else v))

    def climb_target(self) -> float:
        """Climb mode: the climb rate the power stick asks for (m/s, up; centre = 0)."""
        c = self.mapping.climb
        v = shape(self.stick(), c.deadzone, 0.0)
        return v * (c.max_climb_mps if v > 0.0 else c.max_sink_mps)

    def centred(self) -> bool:
        return all(self._shaped(n) == 0.0 for n in ("angle_x", "angle_y", "yaw"))

    def try_arm(self) -> Outcome:
        if self.armed:
            return Outcome(Action.NONE)
        if self.lost or self.device is None:
            return Outcome(Action.ARM_REFUSED, "no device")
        if self.mapping.axes.power.id not in self.raw:
            return Outcome(Action.ARM_REFUSED, "power axis not seen yet: move it once")
        if self.target_power() > POWER_ZERO:
            return Outcome(Action.ARM_REFUSED, "power is not at zero")
        if not self.centred():
            return Outcome(Action.ARM_REFUSED, "sticks are not centred")
        self.armed = True
        self.power = 0.0
        self._armed_t = None  # set at the next tick: the hold at zero power starts there
        return Outcome(Action.ARMED, self.device_name)

    def sticks(self, t: float) -> Sticks:
        """Advance to time ``t`` (s): slew the power, integrate the heading."""
        dt = 0.0 if self._last_t is None else max(0.0, min(0.5, t - self._last_t))
        self._last_t = t
        lim = self.mapping.limits
        if self.device is None:
            ax = ay = yaw = 0.0
            target = 0.0
        else:
            ax = self._shaped("angle_x") * lim.max_tilt_deg
            ay = self._shaped("angle_y") * lim.max_tilt_deg
            yaw = self._shaped("yaw") * lim.max_yaw_rate_dps
            target = self.target_power()
        climb: float | None = None
        if self.armed:
            if self._armed_t is None:
                self._armed_t = t
            if t - self._armed_t < ARM_HOLD_S:
                self.power = 0.0
            elif self.mapping.climb.enabled:
                self.power = lim.power_max  # the ceiling; the controller flies the climb
                climb = self.climb_target()
            else:
                self.power = slew(
                    self.power, target, dt, lim.power_rise_per_s, lim.power_fall_per_s
                )
            self.heading = wrap_deg(self.heading + yaw * dt)
        else:
            self.power = 0.0
        self.climb = climb
        return Sticks(self.power, ax, ay, yaw, self.heading, self.armed)

    def setpoint(self, s: Sticks) -> Setpoint:
        if not s.armed:
            return Setpoint(0.0, 0.0, 0.0, s.angle_z, 0)
        if self.climb is not None:
            return Setpoint(
                min(1.0, max(0.0, s.power)),
                s.angle_x,
                s.angle_y,
                s.angle_z,
                int(SetpointFlag.ARM),
                VerticalMode.CLIMB,
                self.climb,
            )
        return Setpoint(
            min(1.0, max(0.0, s.power)), s.angle_x, s.angle_y, s.angle_z, int(SetpointFlag.ARM)
        )
