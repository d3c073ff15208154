"""The vehicle a preflight flies: an airframe and the flight model of its controller.

``groundstation check --sim`` and the preflight before every ``fly`` fly the table in a
fast lockstep model of the vehicle of the flight (docs/GROUNDSTATION.md "Airframes"):

* ``--fc quadlink`` (the default): the project's controller and plant, quad-sim's
  X525 (:class:`QuadlinkModel`, :class:`onboard.sim.Simulation`);
* ``--fc betaflight``: the airframe ``quad-sim --fc betaflight`` flies (its 5-inch
  preset, ``onboard/betaflight-5inch.toml``) in :class:`AngleModeModel`, a model of
  Betaflight's ANGLE mode as the relay flies it: the attitude follows the commanded
  angles with a first-order lag, the heading is the relay's heading loop, the throttle
  is the table's power, thrust ∝ throttle^n, drag; at the end of the table a vehicle
  still in the air is landed by the relay (:mod:`shared.bf_descent`, the same code,
  fed a model of Betaflight's barometric altitude), as on the real path;
* ``--airframe FILE`` (TOML, below): a real Betaflight airframe in the same model
  (the project's own vehicle is described by quad-sim's config, not here).

An airframe file::

    [airframe]
    name = "my 5-inch"
    mass_kg = 0.65
    hover_throttle = 0.364   # measured: the throttle it hovers at (a joystick hover)
    thrust_exponent = 2.0    # thrust ∝ throttle^n (fixed-pitch props on a linear ESC: 2)
    # or a measured thrust curve instead of hover_throttle/thrust_exponent:
    # thrust_curve = [[0.0, 0.0], [0.25, 2.1], [0.5, 8.9], [0.75, 19.0], [1.0, 31.0]]  # N
    linear_drag = 0.05       # N per m/s
    rotor_drag = 0.2         # N per m/s in the rotor plane
    angle_tau_s = 0.06       # ANGLE mode: time constant of the attitude response

Pure computation, no I/O besides reading the file (:func:`load_airframe`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, model_validator

from groundstation.errors import GroundStationError
from shared.bf_descent import BfVertical, Sample
from shared.settings import Invalid, Layers, read_toml

if TYPE_CHECKING:
    from groundstation.preflight import PreflightResult
    from groundstation.tables import Table

FC = Literal["quadlink", "betaflight"]
G = 9.80665
DT_S = 0.005
"""The angle-mode model's step (s): 200 Hz, a minute of flight in about 0.3 s."""
ARM_TIME_S = 1.0
SETPOINT_HZ = 10.0
POLL_S = 0.1
"""The relay polls Betaflight at 10 Hz: the landing sees samples this often."""
BARO_TASK_S = 0.01
BARO_LPF_HZ = 3.0
"""Betaflight's altitude filter (``altitude_lpf`` 300: a 3 Hz PT2 at 100 Hz)."""
IDLE_THROTTLE = 0.055
"""Betaflight's ``motor_idle`` (5.5 %): armed, the motors never go below it."""
YAW_GAIN = 1.0
YAW_MAX_DPS = 30.0
YAW_MIN_POWER = 0.1
"""The relay's heading loop (``relay/rc_map.py``): 1/s, at most 30 °/s, above 10 % power."""
LAND_LIMIT_S = 300.0
"""The relay's landing in the model gives up after this (then: the disarm drops it)."""
FALL_S = 10.0
HOVER_BAND = 0.01
"""The preflight also flies the table with the hover throttle 1 % lower and higher: about
the spread of Betaflight SITL's motor output around its throttle between runs (0.2 to
0.6 %, twice that in thrust), which open-loop rows near hover integrate into metres
(docs/PERFORMANCE.md "Preflight against Betaflight SITL")."""
ONE_G_RAW = 256.0
"""Accelerometer units per g of the modelled MSP_RAW_IMU (SITL's)."""
SITL_MOTOR_OFFSET = 0.0025
"""Betaflight 4.6 SITL's motor outputs are its throttle channel + 0.2 to 0.6 % (measured
on the truth log: 30 % -> 0.303, 36.4 % -> 0.366-0.37, 42 % -> 0.422); 0.25 % fits the
highest heights of 20 SITL flights of three tables best (docs/PERFORMANCE.md "Preflight
against Betaflight SITL"): the 5-inch hovers at 36.15 % throttle, not at the plant's
36.4 % motor command. Open-loop tables around hover are that sensitive."""


class AirframeError(GroundStationError):
    """An airframe file that cannot be used; ``str()`` is one line naming file and key."""


class AirframeFile(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    name: str = "airframe"
    mass_kg: Annotated[float, Field(gt=0.05, le=50.0)]
    hover_throttle: Annotated[float, Field(gt=0.05, lt=0.95)] | None = None
    thrust_exponent: Annotated[float, Field(ge=1.0, le=3.0)] = 2.0
    thrust_curve: list[tuple[float, float]] | None = None
    linear_drag: Annotated[float, Field(ge=0.0, le=10.0)] = 0.05
    rotor_drag: Annotated[float, Field(ge=0.0, le=10.0)] = 0.2
    angle_tau_s: Annotated[float, Field(gt=0.0, le=1.0)] = 0.06

    @model_validator(mode="after")
    def _thrust(self) -> AirframeFile:
        if (self.hover_throttle is None) == (self.thrust_curve is None):
            raise ValueError("give hover_throttle (with thrust_exponent) or thrust_curve")
        if self.thrust_curve is not None:
            pts = self.thrust_curve
            if len(pts) < 2 or any(b[0] <= a[0] or b[1] < a[1] for a, b in itertools.pairwise(pts)):
                raise ValueError(
                    "thrust_curve: at least 2 [throttle, thrust N] points, "
                    "throttle rising, thrust not falling"
                )
            if pts[-1][1] <= self.mass_kg * G:
                raise ValueError("thrust_curve: the highest thrust does not lift mass_kg")
        return self


@dataclass(frozen=True, slots=True)
class Airframe:
    """A vehicle for the angle-mode model: thrust as a function of throttle, drag, lag."""

    name: str
    mass_kg: float
    hover_throttle: float
    thrust_exponent: float = 2.0
    thrust_curve: tuple[tuple[float, float], ...] | None = None
    linear_drag: float = 0.05
    rotor_drag: float = 0.2
    angle_tau_s: float = 0.06
    motor_tau_s: float = 0.02

    @property
    def weight_n(self) -> float:
        return self.mass_kg * G

    def thrust_n(self, throttle: float) -> float:
        """Total thrust (N) at a throttle (0..1)."""
        t = min(1.0, max(0.0, throttle))
        curve = self.thrust_curve
        if curve is None:
            return float(self.weight_n * (t / self.hover_throttle) ** self.thrust_exponent)
        if t <= curve[0][0]:
            return curve[0][1]
        for (x0, y0), (x1, y1) in itertools.pairwise(curve):
            if t <= x1:
                return y0 + (y1 - y0) * (t - x0) / (x1 - x0)
        return curve[-1][1]


def hover_of_curve(curve: tuple[tuple[float, float], ...], weight_n: float) -> float:
    """The throttle where the curve carries ``weight_n``."""
    for (x0, y0), (x1, y1) in itertools.pairwise(curve):
        if y0 <= weight_n <= y1 and y1 > y0:
            return x0 + (x1 - x0) * (weight_n - y0) / (y1 - y0)
    return curve[-1][0]


def load_airframe(path: Path) -> Airframe:
    """An airframe file (the module doc); AirframeError with one line naming the key."""
    data = read_toml(path, AirframeError)
    table = data.get("airframe")
    if not isinstance(table, dict) or set(data) != {"airframe"}:
        raise AirframeError(f"{path}: needs one [airframe] table and nothing else")
    layers = Layers("", ())
    layers.add(table, str(path))
    try:
        f = layers.build(AirframeFile)
    except Invalid as exc:
        raise AirframeError(f"{path}: airframe.{exc.loc or ''}: {exc.message}") from None
    curve = tuple((float(a), float(b)) for a, b in f.thrust_curve) if f.thrust_curve else None
    hover = f.hover_throttle
    if hover is None:
        assert curve is not None
        hover = hover_of_curve(curve, f.mass_kg * G)
    return Airframe(
        f.name,
        f.mass_kg,
        hover,
        f.thrust_exponent,
        curve,
        f.linear_drag,
        f.rotor_drag,
        f.angle_tau_s,
    )


def betaflight_sim_airframe() -> Airframe:
    """The airframe ``quad-sim --fc betaflight`` flies (its 5-inch preset)."""
    from onboard.betaflight_sitl import PRESET_5INCH
    from onboard.config import load_config

    p = load_config(PRESET_5INCH).plant
    return Airframe(
        "quad-sim 5-inch (quad-sim --fc betaflight)",
        p.mass_kg,
        p.hover_command - SITL_MOTOR_OFFSET,
        2.0,
        None,
        p.linear_drag,
        p.rotor_drag,
        motor_tau_s=p.motor_tau_s,
    )


class FlightModel(Protocol):
    """What the preflight flies a table in (``groundstation/preflight.py``)."""

    name: str

    def fly(self, table: Table, seed: int) -> PreflightResult: ...


class QuadlinkModel:
    """The project's controller and plant (quad-sim's X525), in lockstep."""

    name = "quad-sim X525 with the project's controller"

    def fly(self, table: Table, seed: int) -> PreflightResult:
        from groundstation.preflight import fly_quadlink

        return fly_quadlink(table, seed)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class AngleModeModel:
    """A point mass with Betaflight's ANGLE-mode attitude response (see the module doc)."""

    def __init__(self, airframe: Airframe) -> None:
        self.airframe = airframe
        self.name = airframe.name

    def fly(self, table: Table, seed: int = 0) -> PreflightResult:
        """The table on the airframe, and again with its hover throttle HOVER_BAND off
        either way: the band of highest heights an open-loop table really has."""
        del seed  # deterministic: no sensor noise in this model
        from groundstation.preflight import PreflightResult
        from groundstation.tables import RowKind

        vertical = [r for r in table.rows if r.kind != RowKind.POWER]
        if vertical:  # Betaflight in ANGLE mode holds no height: the relay refuses these
            r = vertical[0]
            return PreflightResult(
                0.0,
                0.0,
                0.0,
                0.0,
                False,
                True,
                model=self.name,
                model_problem=(
                    f"line {r.line}: {r.kind.value} rows need a controller that holds height;"
                    " Betaflight flies power rows only (docs/BETAFLIGHT.md)"
                ),
            )
        nominal = self._fly(table, self.airframe)
        h = self.airframe.hover_throttle
        tops = [
            self._fly(table, replace(self.airframe, hover_throttle=h * (1.0 + d))).max_height_m
            for d in (-HOVER_BAND, HOVER_BAND)
        ]
        return replace(nominal, height_range_m=(min(tops), max(tops)))

    def _fly(self, table: Table, airframe: Airframe) -> PreflightResult:
        from groundstation.preflight import PreflightResult

        st = _AngleState(airframe)
        rows = table.rows
        st.heading = rows[0].angle_z if rows else 0.0
        st.rest(ARM_TIME_S)  # armed at power 0 (idle) for the arming second
        left = False
        top = 0.0
        n_sp = round(1.0 / (SETPOINT_HZ * DT_S))
        k = 0
        t_end = table.duration
        t = 0.0
        while t < t_end - 1e-9:
            i = table.row_at(t)
            if i is None:
                break
            r = rows[i]
            for _ in range(n_sp):
                st.step(r.power, r.angle_x, r.angle_y, r.angle_z)
                k += 1
                top = max(top, st.z)
                left = left or not st.on_ground
            t = k * DT_S
        px, py, z_end = st.x, st.y, st.z
        drift = math.hypot(px, py)
        ends_down = st.on_ground
        landed_by_relay = False
        if not ends_down:
            # the ground station has the relay land it (docs/BETAFLIGHT.md): the landing
            # in shared.bf_descent, fed the model's baro altitude at the relay's 10 Hz polls
            landed_by_relay = st.relay_landing(LAND_LIMIT_S)
            top = max(top, st.top)
            if not landed_by_relay:
                st.disarm_fall(FALL_S)
        return PreflightResult(
            top,
            z_end,
            drift,
            st.touchdown_peak,
            left,
            ends_down or landed_by_relay,
            landed_by_relay=landed_by_relay,
            model=self.name,
        )


class _AngleState:
    """The model's state and one step (world Z up, heading counter-clockwise)."""

    def __init__(self, a: Airframe) -> None:
        self.a = a
        self.x = self.y = self.z = 0.0
        self.vx = self.vy = self.vz = 0.0
        self.roll = self.pitch = 0.0  # deg, quadlink's angle_x / angle_y
        self.heading = 0.0
        self.throttle = 0.0  # lagged motor throttle
        self.on_ground = True
        self.touchdown_peak = 0.0
        self.top = 0.0
        self.t = 0.0
        self.armed = True
        self._fz = 1.0
        self._last_gyro = (0.0, 0.0, 0.0)
        self._alt_s1 = self._alt_s2 = 0.0
        self._baro_next = 0.0
        self.bv = BfVertical()
        """The relay's hover learner / landing, fed at its 10 Hz polls."""
        self.bv.scale.rest((0.0, 0.0, ONE_G_RAW))
        self._poll_next = POLL_S

    def rest(self, seconds: float) -> None:
        for _ in range(round(seconds / DT_S)):
            self.step(0.0, 0.0, 0.0, self.heading)

    def _thrust_dir(self) -> tuple[float, float, float]:
        r, p, h = math.radians(self.roll), math.radians(self.pitch), math.radians(self.heading)
        bx, by, bz = math.cos(r) * math.sin(p), -math.sin(r), math.cos(r) * math.cos(p)
        ch, sh = math.cos(h), math.sin(h)
        return (ch * bx - sh * by, sh * bx + ch * by, bz)

    def step(self, power: float, ax_deg: float, ay_deg: float, az_deg: float) -> None:
        a = self.a
        dt = DT_S
        cmd = max(IDLE_THROTTLE, power) if self.armed else 0.0
        self.throttle += (cmd - self.throttle) * (1.0 - math.exp(-dt / a.motor_tau_s))
        k = 1.0 - math.exp(-dt / a.angle_tau_s)
        d_roll = (ax_deg - self.roll) * k
        d_pitch = (ay_deg - self.pitch) * k
        if self.on_ground:
            d_roll, d_pitch = -self.roll, -self.pitch  # level on the ground
        self.roll += d_roll
        self.pitch += d_pitch
        yaw_dps = 0.0
        if self.armed and power >= YAW_MIN_POWER and not self.on_ground:
            yaw_dps = max(
                -YAW_MAX_DPS, min(YAW_MAX_DPS, YAW_GAIN * _wrap_deg(az_deg - self.heading))
            )
            self.heading = _wrap_deg(self.heading + yaw_dps * dt)
        self._last_gyro = (d_roll / dt, d_pitch / dt, yaw_dps)
        thrust = a.thrust_n(self.throttle) if self.armed else 0.0
        dx, dy, dz = self._thrust_dir()
        m = a.mass_kg
        vdot = self.vx * dx + self.vy * dy + self.vz * dz
        px, py, pz = self.vx - vdot * dx, self.vy - vdot * dy, self.vz - vdot * dz
        fx = thrust * dx - a.linear_drag * self.vx - a.rotor_drag * px
        fy = thrust * dy - a.linear_drag * self.vy - a.rotor_drag * py
        fz = thrust * dz - a.linear_drag * self.vz - a.rotor_drag * pz - m * G
        self._fz = thrust / (m * G)
        if self.on_ground:
            if fz <= 0.0:
                self.vx = self.vy = self.vz = 0.0
                self._baro(dt)
                self.t += dt
                return
            self.on_ground = False
        self.vx += fx / m * dt
        self.vy += fy / m * dt
        self.vz += fz / m * dt
        self.x += self.vx * dt
        self.y += self.vy * dt
        self.z += self.vz * dt
        if self.z <= 0.0:
            self.touchdown_peak = max(self.touchdown_peak, -self.vz)
            self.z = 0.0
            self.vx = self.vy = self.vz = 0.0
            self.on_ground = True
        self.top = max(self.top, self.z)
        self._baro(dt)
        self.t += dt
        self._poll(dt)

    def _poll(self, dt: float) -> None:
        self._poll_next -= dt
        if self._poll_next > 1e-9 or self.bv.landing is not None:
            return
        self._poll_next += POLL_S
        self.bv.sample(self.t, self.sample(), self.armed)

    def _baro(self, dt: float) -> None:
        """Betaflight's altitude: a 3 Hz PT2 of the height at 100 Hz (zeroed at arming)."""
        self._baro_next -= dt
        if self._baro_next > 1e-9:
            return
        self._baro_next += BARO_TASK_S
        rc = 1.0 / (2 * math.pi * BARO_LPF_HZ * 1.553774)
        k = BARO_TASK_S / (rc + BARO_TASK_S)
        self._alt_s1 += (self.z - self._alt_s1) * k
        self._alt_s2 += (self._alt_s1 - self._alt_s2) * k

    def sample(self) -> Sample:
        fz = 1.0 if self.on_ground else self._fz
        return Sample(
            throttle=self.throttle,
            roll_deg=self.roll,
            pitch_deg=self.pitch,
            gyro_dps=self._last_gyro,
            acc=(0.0, 0.0, fz * ONE_G_RAW),
            altitude_m=round(self._alt_s2, 2),
        )

    def relay_landing(self, limit_s: float) -> bool:
        """The relay's landing (shared.bf_descent) until it disarms; True when it did."""
        bv = self.bv
        landing = bv.start_landing(self.t)
        n = round(POLL_S / DT_S)
        end = self.t + limit_s
        thr = self.throttle
        while self.t < end:
            for _ in range(n):
                self.step(thr, 0.0, 0.0, self.heading)
            if bv.sample(self.t, self.sample(), True):
                self.armed = False
                return True
            thr = landing.throttle
        return False

    def disarm_fall(self, seconds: float) -> None:
        self.armed = False
        for _ in range(round(seconds / DT_S)):
            if self.on_ground:
                return
            self.step(0.0, 0.0, 0.0, self.heading)


def model_for(fc: FC | None, airframe: Airframe | None = None) -> FlightModel:
    """The flight model of a flight: ``airframe`` (a Betaflight vehicle's file) wins, else
    ``fc``'s simulated vehicle."""
    if airframe is not None:
        return AngleModeModel(airframe)
    if fc == "betaflight":
        return AngleModeModel(betaflight_sim_airframe())
    return QuadlinkModel()
