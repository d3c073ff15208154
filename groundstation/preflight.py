"""Preflight simulation: fly a table in the lockstep simulator before anything is armed.

``groundstation check TABLE --sim`` and every ``fly`` run :func:`preflight` with the
flight model of the vehicle that flies (``groundstation/airframe.py``: the project's
controller and plant, or Betaflight's ANGLE mode on the 5-inch ``quad-sim --fc
betaflight`` flies, or an airframe file). The project's controller:
:class:`onboard.sim.Simulation` (virtual time, a minute of flight in about a second)
flown the way :class:`~groundstation.table_pilot.TablePilot` flies it: the start-up
gyro calibration, 1 s armed at power 0, each row at 10 Hz for its duration, then the
ground station's disarm. It answers what a pilot wants to know before a real flight:
how high, does it come back down, how hard, how far does it drift.

A flight passes when it ends on the ground (the vehicle is down when the table
ends: the disarm that follows drops anything still in the air; on Betaflight the
relay lands it first, and the model flies that landing), no touchdown is faster than
:data:`MAX_TOUCHDOWN_MPS`, a ``land`` row brings the vehicle down (the controller
disarmed on touchdown) within its duration, and it never climbs above
:data:`MAX_HEIGHT_M`: such a table is refused before anything spins (``fly`` and
``check`` exit 1). Climb and height rows fly as SETPOINT_V, a land row as the ground
station's landing (the abort's ARM|FAILSAFE setpoint; once the controller has disarmed,
disarm setpoints), as the table pilot flies them. Per row it reports the true height
reached (highest, and at the row's end).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from groundstation.flight import abort_power, abort_setpoint
from groundstation.tables import Row, RowKind, Table
from onboard.sim import Simulation
from shared.ids import SetpointFlag
from shared.messages import Setpoint

if TYPE_CHECKING:
    from groundstation.airframe import FlightModel

MAX_TOUCHDOWN_MPS = 1.5
"""A touchdown faster than this fails the preflight (docs/GROUNDSTATION.md ``check --sim``)."""
MAX_HEIGHT_M = 120.0
"""A table that climbs higher than this (the usual legal ceiling, 120 m above ground) is
refused: its powers are above the vehicle's hover (an X525 table on a 5-inch)."""
ARM_TIME_S = 1.0
GYRO_CAL_S = 1.0
"""The controller refuses to arm during its start-up gyro calibration."""
FALL_S = 10.0
"""After the table: how long the simulation runs on to see where a dropped vehicle lands."""
SETPOINT_HZ = 10.0
_ARM = int(SetpointFlag.ARM)


LAND_MARGIN_S = 2.0
"""A land row's duration needs this beyond the descent itself (touchdown, disarm)."""


@dataclass(frozen=True, slots=True)
class RowReport:
    """What one row did in the simulation (true heights above the take-off point)."""

    line: int
    what: str
    """The row's power column (``50 %``, ``climb 0.5``, ``3 m``, ``land``)."""
    start_m: float
    top_m: float
    end_m: float
    landed: bool
    """The controller was disarmed (on the ground) when the row ended."""
    need_s: float = 0.0
    """A land row: how long the controller's landing from ``start_m`` takes (its
    descent_rate, half of it in the last 3 m) plus :data:`LAND_MARGIN_S`."""


@dataclass(frozen=True, slots=True)
class PreflightResult:
    max_height_m: float
    final_height_m: float
    """Height when the table ends (the ground station disarms then)."""
    drift_m: float
    """Horizontal distance from the take-off point when the table ends."""
    touchdown_mps: float
    """The fastest arrival on the ground (m/s); after the table for a vehicle left up."""
    left_ground: bool
    ends_on_ground: bool
    """Down when the flight ends (on Betaflight: the relay landed it after the table)."""
    rows: tuple[RowReport, ...] = ()
    landed_by_relay: bool = False
    """Betaflight: the table ended in the air and the relay's landing brought it down."""
    model: str = ""
    """The flight model / airframe flown (``groundstation/airframe.py``)."""
    height_range_m: tuple[float, float] | None = None
    """The highest height with the hover 1 % off either way (the Betaflight model: an
    open-loop table's height is that uncertain); None: not computed."""
    model_problem: str | None = None
    """What the model's vehicle cannot fly (climb/height rows on Betaflight)."""

    @property
    def climbs_away(self) -> bool:
        return self.max_height_m > MAX_HEIGHT_M

    @property
    def short_land(self) -> RowReport | None:
        """A land row that ended with the vehicle still armed (too short)."""
        return next((r for r in self.rows if r.what == "land" and not r.landed), None)

    @property
    def ok(self) -> bool:
        return (
            self.ends_on_ground
            and self.touchdown_mps <= MAX_TOUCHDOWN_MPS
            and self.short_land is None
            and not self.climbs_away
            and self.model_problem is None
        )

    def problem(self) -> str | None:
        """One line saying what is wrong, or None."""
        if self.model_problem is not None:
            return self.model_problem
        if self.climbs_away:
            return (
                f"climbs away: {self.max_height_m:.0f} m up (more than {MAX_HEIGHT_M:g} m) "
                f"on {self.model or 'this vehicle'}: the powers are above its hover; "
                "refused before anything spins"
            )
        short = self.short_land
        if short is not None:
            need = short.need_s
            return (
                f"line {short.line}: the land row is too short: it starts {short.start_m:.1f} m "
                f"up and still flies when it ends; give it at least {math.ceil(need):g} s"
            )
        if not self.ends_on_ground:
            return (
                f"the table ends {self.final_height_m:.1f} m up: the disarm then drops the "
                f"vehicle (hits the ground at {self.touchdown_mps:.1f} m/s); end with rows "
                "that bring it down"
            )
        if self.touchdown_mps > MAX_TOUCHDOWN_MPS:
            return (
                f"touchdown at {self.touchdown_mps:.1f} m/s (more than "
                f"{MAX_TOUCHDOWN_MPS:g} m/s): descend more slowly"
            )
        return None

    def summary(self) -> str:
        if self.model_problem is not None:
            return "not simulated: this vehicle cannot fly the table's rows"
        if not self.left_ground:
            return "simulated: never leaves the ground (power stays below hover)"
        landed = ", landed by the relay after the table" if self.landed_by_relay else ""
        band = ""
        if self.height_range_m is not None:
            lo, hi = self.height_range_m
            band = f" ({lo:.1f}-{hi:.1f} m with the hover 1 % off)"
        return (
            f"simulated: highest {self.max_height_m:.1f} m{band}, "
            f"final {self.final_height_m:.1f} m, "
            f"drift {self.drift_m:.1f} m, touchdown {self.touchdown_mps:.2f} m/s{landed}"
        )


def preflight(table: Table, seed: int = 0, model: FlightModel | None = None) -> PreflightResult:
    """Fly ``table`` in lockstep in ``model`` (default: the project's controller, X525)."""
    if model is None:
        return fly_quadlink(table, seed)
    return model.fly(table, seed)


def fly_quadlink(table: Table, seed: int = 0) -> PreflightResult:
    """Fly ``table`` in lockstep with the default airframe (seed ``seed``)."""
    sim = Simulation(seed=seed)
    world = sim.world
    fc = sim.fc
    sim.step_until(GYRO_CAL_S)
    rows = table.rows
    heading = rows[0].angle_z if rows else 0.0
    t0 = sim.t
    rows_t = t0 + ARM_TIME_S
    last = [Setpoint(0.0, 0.0, 0.0, heading, _ARM)]
    land_power: list[float] = []

    def row_setpoint(r: Row) -> Setpoint:
        if r.kind != RowKind.LAND:
            return r.setpoint()
        if not fc.armed:
            return DISARM  # the controller disarmed on touchdown: the table pilot ends
        if not land_power:  # the landing's ceiling, from the hover the controller reports
            land_power.append(abort_power(last[0].power, fc.att.vertical.hover))
        return abort_setpoint(last[0], land_power[0])

    def command(t: float) -> Setpoint:
        if t < rows_t - 1e-9:
            return last[0]
        i = table.row_at(t - rows_t)
        if i is None:
            return DISARM
        sp = row_setpoint(rows[i])
        if sp.armed and not sp.failsafe:
            last[0] = sp
        return sp

    top = 0.0
    left = False
    every = 5  # 100 Hz checks (the plant itself records the fastest touchdown)
    n = len(rows)
    start_z = [0.0] * n
    top_z = [0.0] * n
    end_z = [0.0] * n
    landed = [False] * n
    seen = [False] * n
    for rec in sim.run(ARM_TIME_S + table.duration, command, SETPOINT_HZ, every):
        z = world.pos[2]
        if z > top:
            top = z
        if not world.on_ground:
            left = True
        i = table.row_at(rec.t + sim.dt - rows_t)  # the row this period's end belongs to
        if i is None:
            continue
        if not seen[i]:
            seen[i] = True
            start_z[i] = top_z[i] = z
        if z > top_z[i]:
            top_z[i] = z
        end_z[i] = z
        landed[i] = not fc.armed
    reports = tuple(
        RowReport(
            r.line,
            r.describe(),
            start_z[i],
            top_z[i],
            end_z[i],
            landed[i],
            fc.att.vertical.landing_s(start_z[i]) + LAND_MARGIN_S
            if r.kind == RowKind.LAND
            else 0.0,
        )
        for i, r in enumerate(rows)
    )
    fastest = world.touchdown_peak
    px, py, z_end = world.pos
    top = max(top, z_end)
    drift = math.hypot(px, py)
    ends_down = world.on_ground
    if not ends_down:  # the ground station's disarm: where does it come down?
        for _ in sim.run(FALL_S, lambda t: DISARM, SETPOINT_HZ, every):
            if world.on_ground:
                fastest = world.touchdown_peak
                break
    return PreflightResult(
        top,
        z_end,
        drift,
        fastest,
        left,
        ends_down,
        reports,
        model="quad-sim X525 (project controller)",
    )


DISARM = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
