"""Lockstep: vertical speed estimate, hover learning, land detector, integrators on the
ground, failsafe descent (onboard/vertical.py; targets measured in bench/failsafe.py)."""

from __future__ import annotations

import math

import pytest

from onboard import steptest
from onboard.config import load_config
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


def _abort(sim: Simulation, limit_s: float = 30.0) -> tuple[float, float, float | None, float]:
    """An abort (FAILSAFE at 0.55) until disarmed (at most ``limit_s``): the true height at the
    disarm, the touchdown's peak speed, when the vehicle touched down, when it disarmed."""
    w = sim.world
    w.touchdown_peak = 0.0
    t0 = sim.t
    t_down = None if not w.on_ground else t0
    for r in sim.run(limit_s, lambda t: Setpoint(0.55, 0, 0, 0, ARM | FS), every=5):
        if t_down is None and w.on_ground:
            t_down = r.t
        if not sim.fc.armed:
            break
    assert not sim.fc.armed, "the abort never disarmed"
    return w.pos[2], w.touchdown_peak, t_down, sim.t - t0


@pytest.mark.parametrize("power", [0.5, 0.505])
def test_at_hover_power_a_slow_climb_is_airborne_and_an_abort_lands(power: float) -> None:
    """The keyboard flight's bug: 50 s at hover power (the X525 hovers at 50 %) climbs so
    slowly that the vertical speed alone never shows a liftoff (the ground leak ate it):
    the controller said "landed" at ~1.7 m and the abort disarmed in the air. The thrust
    at hover (LAND_THRUST_FRACTION) counts as airborne: it descends. (50.5 % climbs on
    to ~80 m at 2 m/s: the abort lands from there.)"""
    for seed in (1, 2):
        sim = armed(seed)
        v = sim.fc.att.vertical
        for _ in sim.run(50.0, lambda t: Setpoint(power, 0, 0, 0, ARM), every=500):
            pass
        assert v.airborne
        h = sim.world.pos[2]
        assert h > 0.5  # the scenario: it did climb
        assert abs(v.height - h) < 0.5  # and the controller knows it
        h_disarm, peak, t_down, _ = _abort(sim, 120.0)
        assert h_disarm < 0.2 and t_down is not None  # never disarmed in the air
        assert peak < 1.0  # a gentle touchdown


def test_a_slow_climb_below_the_thrust_rule_is_seen_by_the_barometer() -> None:
    """A hover prior 6 % high (not yet learned): the true hover power, 50 %, is below
    LAND_THRUST_FRACTION of it, yet climbs; the leak hides that from the speed, the
    barometer does not (LIFTOFF_BARO_M); the hover estimate drops to the power it climbed
    at, so the touchdown test does not fire in the air; the abort lands."""
    for seed in (1, 2):
        sim = armed(seed)
        v = sim.fc.att.vertical
        v.hover = v.hover_prior = 0.53
        v.on_arm()
        lifted = None
        for _ in sim.run(50.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM), every=10):
            if lifted is None and v.airborne:
                lifted = sim.world.pos[2]
            if lifted is not None:
                assert v.airborne  # no touchdown in the air
        assert lifted is not None and lifted < 0.5
        assert abs(v.height - sim.world.pos[2]) < 0.3
        h_disarm, peak, t_down, _ = _abort(sim)
        assert h_disarm < 0.2 and t_down is not None and peak < 1.0


def test_on_the_ground_an_abort_still_disarms_promptly() -> None:
    """Below hover on the ground (0.4), and a heavier vehicle (hover ~0.55) at 50 % (the
    prior 0.5: counted as airborne, so it descends and its touchdown is detected; the
    hover known: landed): the abort disarms within seconds, never a 120 s wait."""
    sim = armed(2)
    for _ in sim.run(5.0, lambda t: Setpoint(0.4, 0, 0, 0, ARM), every=100):
        pass
    h_disarm, _, _, took = _abort(sim)
    assert h_disarm < 0.05 and took < 0.1  # landed: disarmed at once
    cfg = load_config()
    heavy = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"mass_kg": 1.2})})
    for prior in (0.5, heavy.plant.hover_command):
        sim = Simulation(heavy, seed=3)
        sim.step_until(1.0)
        v = sim.fc.att.vertical
        v.hover = v.hover_prior = prior
        sim.send_setpoint(0.0, flags=ARM)
        for _ in sim.run(20.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM), every=100):
            pass
        assert sim.world.on_ground
        h_disarm, _, _, took = _abort(sim)
        assert h_disarm < 0.05 and took < 3.0, (prior, took)
