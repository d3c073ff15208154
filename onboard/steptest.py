"""Step-response experiments in lockstep simulation (used by bench/sim_step.py, sim_tune.py).

:func:`step_response` arms a :class:`~onboard.sim.Simulation`, climbs, hovers,
then commands a tilt step on one axis and records the controller's measured
angle (the estimate it closes the loop on) and the true angle of the plant.
:func:`step_metrics` turns a response into rise time (10-90 %), overshoot,
settling time (into and staying within ±``band`` of the step) and steady-state
error (mean over the last second), for both signals; the true angle is taken
relative to its value just before the step (the estimator's static offset,
from the accelerometer's residual bias, is not the controller's doing).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping
from dataclasses import dataclass, field

from onboard.config import SimConfig
from onboard.sim import Simulation
from shared.ids import Module, SetpointFlag
from shared.messages import Setpoint
from shared.quaternion import attitude_angles

ARM = int(SetpointFlag.ARM)
HOVER_POWER = 0.5
CLIMB_POWER = 0.56


@dataclass
class StepResponse:
    axis: int
    amplitude: float
    t: list[float] = field(default_factory=list)
    """Time since the step (s)."""
    est: list[float] = field(default_factory=list)
    """The controller's measured angle on ``axis`` (deg)."""
    true: list[float] = field(default_factory=list)
    """The plant's true angle on ``axis`` minus its value before the step (deg)."""
    rate: list[float] = field(default_factory=list)
    """True body rate on ``axis`` (deg/s)."""
    hover_est: list[float] = field(default_factory=list)
    """Measured angle on ``axis`` during the hover before the step."""
    hover_rate: list[float] = field(default_factory=list)


@dataclass
class Metrics:
    rise_s: float
    overshoot_pct: float
    settling_s: float
    ss_error_deg: float

    def as_dict(self) -> dict[str, float]:
        return {
            "rise_s": self.rise_s,
            "overshoot_pct": self.overshoot_pct,
            "settling_s": self.settling_s,
            "ss_error_deg": self.ss_error_deg,
        }


def step_response(
    config: SimConfig | None = None,
    seed: int = 1,
    axis: int = 0,
    amplitude: float = 5.0,
    duration: float = 3.0,
    hover_s: float = 2.0,
    gains: Mapping[str, float] | None = None,
    estimator: Mapping[str, float] | None = None,
) -> StepResponse:
    """Arm at 1 s, climb 1 s, hover ``hover_s``, then a step of ``amplitude`` deg on ``axis``."""
    sim = Simulation(config, seed)
    for name, value in (gains or {}).items():
        sim.fc.params.set_by_name(Module.ATTITUDE_CTRL, name, value)
    for name, value in (estimator or {}).items():
        sim.fc.params.set_by_name(Module.IMU_HORIZON, name, value)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    for _ in sim.run(1.0, lambda t: Setpoint(CLIMB_POWER, 0, 0, 0, ARM), every=1000):
        pass
    out = StepResponse(axis, amplitude)
    rad2deg = 180.0 / math.pi
    att = sim.fc.att
    true_before: list[float] = []
    for r in sim.run(hover_s, lambda t: Setpoint(HOVER_POWER, 0, 0, 0, ARM)):
        out.hover_est.append(att.angles[axis])
        out.hover_rate.append(r.omega[axis] * rad2deg)
        true_before.append(attitude_angles(r.true_q)[axis])
    base = statistics.fmean(true_before[-50:])
    sp = [0.0, 0.0]
    sp[axis] = amplitude
    t0 = sim.t
    for r in sim.run(duration, lambda t: Setpoint(HOVER_POWER, sp[0], sp[1], 0, ARM)):
        out.t.append(r.t - t0)
        out.est.append(att.angles[axis])
        out.true.append(attitude_angles(r.true_q)[axis] - base)
        out.rate.append(r.omega[axis] * rad2deg)
    return out


def step_metrics(t: list[float], y: list[float], amplitude: float, band: float = 0.05) -> Metrics:
    """Rise 10-90 %, overshoot %, settling time into ±band·amplitude, steady-state error."""
    a = amplitude
    t10 = next((ti for ti, yi in zip(t, y, strict=True) if yi >= 0.1 * a), math.inf)
    t90 = next((ti for ti, yi in zip(t, y, strict=True) if yi >= 0.9 * a), math.inf)
    over = max(0.0, (max(y) - a) / a * 100.0)
    tol = band * abs(a)
    settle = 0.0
    for ti, yi in zip(t, y, strict=True):
        if abs(yi - a) > tol:
            settle = ti
    if settle >= t[-1] - 1e-9:
        settle = math.inf
    dt = t[1] - t[0]
    last = y[-max(1, round(1.0 / dt)) :]
    return Metrics(t90 - t10, over, settle, abs(statistics.fmean(last) - a))


def hover_stats(resp: StepResponse) -> dict[str, float]:
    """Std of the measured angle (deg) and of the true body rate (deg/s) in hover."""
    return {
        "angle_std_deg": statistics.pstdev(resp.hover_est),
        "rate_std_dps": statistics.pstdev(resp.hover_rate),
    }


def climb_to(sim: Simulation, height_m: float, settle_s: float = 6.0) -> None:
    """Fly an armed ``sim`` to ``height_m`` on a pilot that holds it on the truth (P on
    height and speed around HOVER_POWER, 35-65 %), for the climb plus ``settle_s``.

    The experiments' way up to a hover at a known height (bench/failsafe.py, the vertical
    tests); not the controller's own height control."""
    w = sim.world

    def pilot(t: float) -> Setpoint:
        p = HOVER_POWER + 0.05 * (height_m - w.pos[2]) - 0.15 * w.vel[2]
        return Setpoint(min(0.65, max(0.35, p)), 0.0, 0.0, 0.0, ARM)

    for _ in sim.run(height_m / 1.5 + settle_s, pilot, every=50):
        pass
