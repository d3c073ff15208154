"""Lockstep: vertical speed estimate, hover learning, land detector, integrators on the
ground, failsafe descent (onboard/vertical.py; targets measured in bench/failsafe.py)."""

from __future__ import annotations

import math

import pytest

from onboard import steptest
from onboard.sim import Simulation
from shared.checker import Event
from shared.ids import SetpointFlag
from shared.messages import Setpoint
from shared.quaternion import tilt_deg

ARM = int(SetpointFlag.ARM)
FS = int(SetpointFlag.FAILSAFE)


def armed(seed: int = 1) -> Simulation:
    sim = Simulation(seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    assert sim.fc.armed
    return sim


def climb_to(sim: Simulation, height: float) -> None:
    """The experiments' pilot (:func:`onboard.steptest.climb_to`), checked settled."""
    steptest.climb_to(sim, height)
    w = sim.world
    assert abs(w.pos[2] - height) < 0.5 and abs(w.vel[2]) < 0.3


def test_at_rest_the_estimate_is_zero_and_the_bias_calibrated() -> None:
    sim = Simulation(seed=2)
    sim.step_until(1.0)
    v = sim.fc.att.vertical
    assert v.vz == 0.0 and v.height == 0.0 and not v.airborne
    # the world-Z accelerometer offset (level: the chip's Z bias) within 1 mg
    assert v.bias == pytest.approx(sim.world.accel_bias[2], abs=1e-3)


def test_vertical_speed_estimate_follows_the_truth_through_a_failsafe() -> None:
    sim = armed()
    climb_to(sim, 10.0)
    v = sim.fc.att.vertical
    errs = []
    for _ in sim.run(10.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM | FS), every=10):
        errs.append(v.vz - sim.world.vel[2])
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    assert rms < 0.15  # measured ~0.03 m/s (docs/PERFORMANCE.md)
    assert abs(v.height - sim.world.pos[2]) < 1.0


def test_hover_power_is_learned_within_5_percent_in_10_s() -> None:
    sim = armed(seed=3)
    v = sim.fc.att.vertical
    v.hover = v.hover_prior = 0.6  # a wrong prior (the vehicle hovers at 0.5)
    sim.fc.att.vertical.on_arm()
    climb_to(sim, 3.0)
    for _ in sim.run(10.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM), every=50):
        pass
    true = sim.config.plant.hover_command
    assert v.hover == pytest.approx(true, rel=0.05)


def test_land_detector_liftoff_and_touchdown() -> None:
    sim = armed()
    v = sim.fc.att.vertical
    for _ in sim.run(2.0, lambda t: Setpoint(0.4, 0, 0, 0, ARM)):
        assert not v.airborne  # sub-hover on the ground: landed
    lifted = None
    for r in sim.run(1.0, lambda t: Setpoint(0.56, 0, 0, 0, ARM)):
        if lifted is None and v.airborne:
            lifted = r.t
    assert lifted is not None and not sim.world.on_ground
    down = None
    for r in sim.run(8.0, lambda t: Setpoint(0.47, 0, 0, 0, ARM)):
        if down is None and sim.world.on_ground:
            down = r.t
        if down is not None and not v.airborne:
            break
    assert down is not None and not v.airborne and sim.fc.armed  # no failsafe: stays armed
    assert r.t - down < 2.0


def test_no_windup_on_the_ground_clean_takeoff_after_minutes() -> None:
    """Eight seconds (and two minutes) at 40 % on the ground, then a climb at 65 %: the
    integrators held at zero on the ground, the take-off as clean as a fresh one."""
    for ground_s in (8.0, 120.0):
        sim = armed(seed=5)
        att = sim.fc.att
        spreads = [
            max(r.motors) - min(r.motors)
            for r in sim.run(ground_s, lambda t: Setpoint(0.4, 0, 0, 0, ARM), every=100)
        ]
        assert sim.world.on_ground
        assert att.rate_x_pid.integ == 0.0 and att.rate_y_pid.integ == 0.0
        assert att.yaw_rate_pid.integ == 0.0
        # the motors do not drift apart (the P terms' small static spread, from the heading
        # the start-up calibration left, stays what it was after the first second)
        assert max(spreads) - spreads[5] < 0.03
        tilts: list[float] = []
        t_lift = None
        for r in sim.run(4.0, lambda t: Setpoint(0.65, 0, 0, 0, ARM)):
            if t_lift is None and not sim.world.on_ground:
                t_lift = r.t
            if t_lift is not None and r.t <= t_lift + 2.0:
                tilts.append(tilt_deg(r.true_q))
        assert t_lift is not None and max(tilts) < 3.0, (ground_s, max(tilts))


@pytest.mark.parametrize("height", [2.0, 10.0])
def test_failsafe_descends_at_descent_rate_and_disarms_on_touchdown(height: float) -> None:
    sim = armed()
    climb_to(sim, height)
    w = sim.world
    w.touchdown_peak = 0.0
    speeds = []
    t_down = None
    for r in sim.run(height + 10.0, lambda t: Setpoint(0.55, 0, 0, 0, ARM | FS), every=5):
        if w.pos[2] > 2.0 and r.t > 3.0:
            speeds.append(-w.vel[2])
        if t_down is None and w.on_ground:
            t_down = r.t
        if not sim.fc.armed:
            break
    assert not sim.fc.armed and t_down is not None and r.t - t_down < 2.0
    assert w.touchdown_peak < 1.0
    if speeds:
        assert 0.7 < sum(speeds) / len(speeds) < 1.3  # descent_rate 1 m/s
    assert Event.LANDED_DISARMED in [e[2] for e in sim.fc.checker.entries]


def test_failsafe_never_above_the_setpoints_power() -> None:
    sim = armed()
    climb_to(sim, 3.0)
    for _ in sim.run(2.0, lambda t: Setpoint(0.45, 0, 0, 0, ARM | FS)):
        assert sim.fc.power <= 0.45 + 1e-12


def test_descent_rate_is_a_parameter_and_0_is_the_fixed_power_failsafe() -> None:
    sim = armed()
    sim.fc.params.set_by_name(5, "descent_rate", 0.0)
    climb_to(sim, 3.0)
    for _ in sim.run(0.5, lambda t: Setpoint(0.55, 0, 0, 0, ARM | FS)):
        assert sim.fc.power == pytest.approx(0.3)  # min(0.55, failsafe_power)
