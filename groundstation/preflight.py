"""Preflight simulation: fly a table in the lockstep simulator before anything is armed.

``groundstation check TABLE --sim`` and every ``fly`` run :func:`preflight`: the
project's controller and plant (:class:`onboard.sim.Simulation`, virtual time, a
minute of flight in about a second) flown the way :class:`~groundstation.table_pilot.
TablePilot` flies it: the start-up gyro calibration, 1 s armed at power 0, each row
at 10 Hz for its duration, then the ground station's disarm. It answers what a
pilot wants to know before a real flight: how high, does it come back down, how
hard, how far does it drift.

A flight passes when it ends on the ground (the vehicle is down when the table
ends: the disarm that follows drops anything still in the air) and no touchdown is
faster than :data:`MAX_TOUCHDOWN_MPS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from groundstation.tables import Table
from onboard.sim import Simulation
from shared.ids import SetpointFlag
from shared.messages import Setpoint

MAX_TOUCHDOWN_MPS = 1.5
"""A touchdown faster than this fails the preflight (docs/GROUNDSTATION.md ``check --sim``)."""
ARM_TIME_S = 1.0
GYRO_CAL_S = 1.0
"""The controller refuses to arm during its start-up gyro calibration."""
FALL_S = 10.0
"""After the table: how long the simulation runs on to see where a dropped vehicle lands."""
SETPOINT_HZ = 10.0
_ARM = int(SetpointFlag.ARM)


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

    @property
    def ok(self) -> bool:
        return self.ends_on_ground and self.touchdown_mps <= MAX_TOUCHDOWN_MPS

    def problem(self) -> str | None:
        """One line saying what is wrong, or None."""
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
        if not self.left_ground:
            return "simulated: never leaves the ground (power stays below hover)"
        return (
            f"simulated: highest {self.max_height_m:.1f} m, final {self.final_height_m:.1f} m, "
            f"drift {self.drift_m:.1f} m, touchdown {self.touchdown_mps:.2f} m/s"
        )


def preflight(table: Table, seed: int = 0) -> PreflightResult:
    """Fly ``table`` in lockstep with the default airframe (seed ``seed``)."""
    sim = Simulation(seed=seed)
    world = sim.world
    sim.step_until(GYRO_CAL_S)
    rows = table.rows
    heading = rows[0].angle_z if rows else 0.0
    t0 = sim.t
    rows_t = t0 + ARM_TIME_S

    def command(t: float) -> Setpoint:
        if t < rows_t - 1e-9:
            return Setpoint(0.0, 0.0, 0.0, heading, _ARM)
        i = table.row_at(t - rows_t)
        if i is None:
            return Setpoint(0.0, 0.0, 0.0, 0.0, 0)
        r = rows[i]
        return Setpoint(r.power, r.angle_x, r.angle_y, r.angle_z, _ARM)

    top = 0.0
    left = False
    every = 5  # 100 Hz checks (the plant itself records the fastest touchdown)
    for _ in sim.run(ARM_TIME_S + table.duration, command, SETPOINT_HZ, every):
        z = world.pos[2]
        if z > top:
            top = z
        if not world.on_ground:
            left = True
    fastest = world.touchdown_peak
    px, py, z_end = world.pos
    top = max(top, z_end)
    drift = math.hypot(px, py)
    ends_down = world.on_ground
    if not ends_down:  # the ground station's disarm: where does it come down?
        for _ in sim.run(FALL_S, lambda t: Setpoint(0.0, 0.0, 0.0, 0.0, 0), SETPOINT_HZ, every):
            if world.on_ground:
                fastest = world.touchdown_peak
                break
    return PreflightResult(top, z_end, drift, fastest, left, ends_down)
