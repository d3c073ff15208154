"""Lockstep closed loop: the controller flying the plant in virtual time."""

from __future__ import annotations

import math
import statistics

import pytest

from onboard.config import load_config
from onboard.sim import Simulation
from onboard.steptest import hover_stats, step_metrics, step_response
from shared.checker import Event
from shared.ids import SetpointFlag
from shared.messages import Setpoint
from shared.quaternion import attitude_angles, rotate_inv, tilt_deg

ARM = int(SetpointFlag.ARM)
FS = int(SetpointFlag.FAILSAFE)


def airborne(seed: int = 3) -> Simulation:
    """Armed after the 1 s start-up, climbed for 1 s, hovering for 1 s."""
    sim = Simulation(seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    assert sim.fc.armed
    for _ in sim.run(1.0, lambda t: Setpoint(0.56, 0, 0, 0, ARM)):
        pass
    for _ in sim.run(1.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM)):
        pass
    assert not sim.world.on_ground
    return sim


def test_hover_is_still() -> None:
    sim = airborne()
    ax, ay, rx, ry = [], [], [], []
    for r in sim.run(3.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM)):
        a = sim.fc.att.angles
        ax.append(a[0])
        ay.append(a[1])
        rx.append(r.omega[0] * 57.3)
        ry.append(r.omega[1] * 57.3)
    for series in (ax, ay):
        assert statistics.pstdev(series) < 0.3
        assert max(abs(v) for v in series) < 1.0
    for series in (rx, ry):
        assert statistics.pstdev(series) < 3.0  # deg/s: no sustained oscillation


@pytest.mark.parametrize("axis", [0, 1])
def test_five_degree_step_is_tracked(axis: int) -> None:
    sim = airborne()
    sp = [0.0, 0.0]
    sp[axis] = 5.0
    est, true = [], []
    base = attitude_angles(sim.world.q)[axis]
    for r in sim.run(2.0, lambda t: Setpoint(0.5, sp[0], sp[1], 0, ARM)):
        est.append(sim.fc.att.angles[axis])
        true.append(attitude_angles(r.true_q)[axis] - base)
    n = len(est)
    assert max(est) < 5.0 * 1.15  # overshoot bound (generous)
    late = est[n // 2 :]
    assert abs(statistics.fmean(late) - 5.0) < 0.5
    # the vehicle really tilted, the right way and by about the step (the true-angle
    # targets: test_five_degree_step_meets_the_targets_on_the_true_angle)
    assert 4.0 < statistics.fmean(true[100:200]) < 7.0
    assert 4.5 < statistics.fmean(true[n // 2 :]) < 5.5


def test_heading_setpoint_is_followed() -> None:
    sim = airborne()
    for _ in sim.run(4.0, lambda t: Setpoint(0.5, 0, 0, 30.0, ARM)):
        pass
    assert abs(sim.fc.att.angles[2] - 30.0) < 3.0
    assert abs(attitude_angles(sim.world.q)[2] - 30.0) < 5.0


def test_watchdog_levels_descends_lands_and_disarms_on_touchdown() -> None:
    sim = airborne()
    for _ in sim.run(0.5, lambda t: Setpoint(0.5, 10.0, 0, 0, ARM)):
        pass
    t_lost = sim.fc.last_sp_t
    tilts, est_tilts = [], []
    down_t = None
    for r in sim.run(12.0, None):  # no more setpoints: link lost
        if sim.fc.failsafe and r.t > t_lost + 2.0 and not sim.world.on_ground:
            tilts.append(tilt_deg(r.true_q))
            est_tilts.append(tilt_deg(r.est_q))
        if down_t is None and sim.world.on_ground:
            down_t = r.t
    fc = sim.fc
    kinds = [e[2] for e in fc.checker.entries]
    assert Event.WATCHDOG_FIRED in kinds and Event.LANDED_DISARMED in kinds
    assert Event.WATCHDOG_DISARMED not in kinds  # the duration is only the backstop
    fired = next(e for e in fc.checker.entries if e[2] == Event.WATCHDOG_FIRED)
    assert fired[0] / 1000.0 == pytest.approx(t_lost + 1.0, abs=0.05)
    landed = next(e for e in fc.checker.entries if e[2] == Event.LANDED_DISARMED)
    assert down_t is not None and 0.0 < landed[0] / 1000.0 - down_t < 2.0
    assert sim.world.touchdown_speed < 1.5
    # levelled: the controller holds its estimate level; the truth differs by the
    # estimator's error
    assert est_tilts and max(est_tilts) < 1.0
    assert max(tilts) < 10.0
    assert not fc.armed and fc.motors == (0.0, 0.0, 0.0, 0.0)
    assert sim.world.on_ground and sim.world.pos[2] == 0.0


def test_setpoints_back_during_failsafe_return_control() -> None:
    sim = airborne()
    for _ in sim.run(1.5, None):
        pass
    assert sim.fc.failsafe
    for _ in sim.run(0.5, lambda t: Setpoint(0.5, 0, 0, 0, ARM)):
        pass
    assert sim.fc.armed and not sim.fc.failsafe
    assert sim.fc.setpoint[0] == pytest.approx(0.5)


def test_arming_rules() -> None:
    sim = Simulation(seed=1)
    sim.step_until(0.5)
    sim.send_setpoint(0.0, flags=ARM)  # the start-up gyro calibration is not over
    assert not sim.fc.armed and sim.fc.mpu.calibrating
    sim.send_setpoint(0.0, flags=0)
    sim.step_until(1.1)
    assert not sim.fc.mpu.calibrating
    sim.send_setpoint(0.3, flags=ARM)  # too much power
    sim.step_until(1.2)
    assert not sim.fc.armed and sim.fc.motors == (0.0, 0.0, 0.0, 0.0)
    sim.send_setpoint(0.0, flags=ARM | FS)  # a failsafe setpoint never arms
    assert not sim.fc.armed
    sim.send_setpoint(0.0, flags=ARM)
    assert sim.fc.armed
    sim.send_setpoint(0.4, flags=ARM)
    sim.step_until(1.3)
    assert sim.fc.armed and sum(sim.fc.motors) / 4 > 0.3
    sim.send_setpoint(0.4, flags=0)  # ARM clear: motors off at once
    sim.step_until(1.32)
    assert not sim.fc.armed and sim.fc.motors == (0.0, 0.0, 0.0, 0.0)
    sim.send_setpoint(0.0, flags=ARM)
    sim.send_setpoint(0.4, flags=ARM | FS)  # on the ground, a failsafe disarms at once
    sim.step_until(1.34)
    assert not sim.fc.armed and sim.fc.motors == (0.0, 0.0, 0.0, 0.0)
    assert [e[2] for e in sim.fc.checker.entries] == [
        Event.ARM_REFUSED,
        Event.ARM_REFUSED,
        Event.ARMED,
        Event.DISARMED,
        Event.ARMED,
        Event.LANDED_DISARMED,
    ]


def test_armed_at_low_power_idles_and_stays_on_the_ground() -> None:
    sim = Simulation(seed=2)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    for _ in sim.run(1.0, lambda t: Setpoint(0.02, 0, 0, 0, ARM)):
        pass
    assert sim.fc.motors == (0.0, 0.0, 0.0, 0.0)  # below min_power: idle (0)
    for _ in sim.run(2.0, lambda t: Setpoint(0.3, 0, 0, 0, ARM)):
        pass
    assert sim.world.on_ground and sim.world.pos == (0.0, 0.0, 0.0)
    assert min(sim.fc.motors) > 0.2


def test_ground_contact_no_falling_no_bouncing() -> None:
    sim = airborne()
    peak = 0.0
    for r in sim.run(1.0, lambda t: Setpoint(0.6, 0, 0, 0, ARM)):
        peak = max(peak, r.position[2])
    assert peak > 0.5
    heights = []
    for r in sim.run(6.0, lambda t: Setpoint(0.1, 0, 0, 0, ARM)):
        heights.append(r.position[2])
    first_touch = next(i for i, z in enumerate(heights) if z == 0.0)
    assert all(z == 0.0 for z in heights[first_touch:])  # stays down
    assert min(heights) >= 0.0
    assert sim.world.touchdown_speed > 0.0


def test_deterministic_by_seed() -> None:
    def trace(seed: int) -> list[tuple[float, ...]]:
        sim = Simulation(seed=seed)
        sim.step_until(1.0)
        sim.send_setpoint(0.0, flags=ARM)
        return [
            r.true_q + r.est_q + r.motors
            for r in sim.run(1.0, lambda t: Setpoint(0.55, 2.0, -1.0, 0, ARM), every=50)
        ]

    assert trace(5) == trace(5)
    assert trace(5) != trace(6)


def test_run_records_feed_the_estimator_samples() -> None:
    sim = Simulation(seed=4)
    recs = list(sim.run(0.1))
    assert len(recs) == 50
    r = recs[-1]
    assert len(r.gyro) == 3 and len(r.accel) == 3
    assert r.accel[2] == pytest.approx(1.0, abs=0.1)
    assert r.t == pytest.approx(0.098)


def test_gyro_calibration_keeps_the_heading() -> None:
    """The chip's zero-rate offset (2 deg/s std) is calibrated out in the first second:
    after take-off the heading no longer drifts (it keeps the offset x 1 s it
    integrated before the calibration ended)."""
    sim = airborne(seed=7)
    bias_dps = math.degrees(sim.world.gyro_bias[2])
    assert abs(bias_dps) > 0.5  # this seed has a sizeable offset
    assert sim.fc.mpu.offset[2] == pytest.approx(sim.world.gyro_bias[2], abs=0.002)
    h0 = attitude_angles(sim.world.q)[2]
    assert abs(h0) < abs(bias_dps) * 1.0 + 0.5
    for _ in sim.run(3.0, lambda t: Setpoint(0.5, 0, 0, 0, ARM)):
        pass
    assert abs(attitude_angles(sim.world.q)[2] - h0) < 0.2


# ------------------------------------------------ the estimator in flight (true angle)


@pytest.mark.parametrize("axis", [0, 1])
def test_five_degree_step_meets_the_targets_on_the_true_angle(axis: int) -> None:
    """Issue 3's step targets on the plant's TRUE angle (overshoot < 10 %, steady-state
    error < 0.3° over 2-3 s after the step; bounds here generous), not only on the
    estimate the controller closes its loop on."""
    r = step_response(seed=1, axis=axis)
    true = step_metrics(r.t, r.true, r.amplitude)
    assert true.overshoot_pct < 15.0
    assert true.ss_error_deg < 0.5  # mean of the last second (2-3 s after the step)
    assert true.rise_s < 0.3
    measured = step_metrics(r.t, r.est, r.amplitude)
    assert measured.overshoot_pct < 15.0 and measured.ss_error_deg < 0.5
    # hover before the step: still, on the truth too
    assert hover_stats(r)["rate_std_dps"] < 1.0


def test_firmware_tells_the_estimator_when_it_flies() -> None:
    sim = Simulation(seed=2)
    sim.step_until(1.0)
    assert not sim.fc.imu.flying  # disarmed on the ground: full correction, bias learnt
    sim.send_setpoint(0.0, flags=ARM)
    sim.step_until(1.2)
    assert sim.fc.armed and not sim.fc.imu.flying  # armed, motors idle (power < min_power)
    for _ in sim.run(0.2, lambda t: Setpoint(0.3, 0, 0, 0, ARM)):
        assert not sim.fc.imu.flying  # sub-hover on the ground: at rest, gravity seen
    for r in sim.run(0.5, lambda t: Setpoint(0.56, 0, 0, 0, ARM)):
        if r.t > 1.7:  # lifted off (the land detector): flying
            assert sim.fc.imu.flying and sim.fc.att.vertical.airborne
    sim.send_setpoint(0.0, flags=0)  # disarm
    sim.step_until(sim.t + 0.01)
    assert not sim.fc.armed and not sim.fc.imu.flying


DRIFT = 0.5
"""deg/s per minute per axis of the drift test (10x a pessimistic warm-up, 0.05)."""


def test_gyro_drift_in_flight_does_not_make_the_estimate_diverge() -> None:
    """The MPU6050's offset drifts after the start-up calibration (warming), here at
    ``DRIFT``: in 1 minute the residual bias a 10-minute flight at 0.05 deg/s/min (a
    pessimistic warm-up) ends with, 10 times as fast. The in-flight bias learning
    must follow it (measured max error 1.0°). bench/estimator_drift.py flies the long
    version."""
    cfg = load_config()
    cfg = cfg.model_copy(
        update={"sensor": cfg.sensor.model_copy(update={"gyro_drift_dps_per_min": DRIFT})}
    )
    sim = Simulation(cfg, seed=4)
    world = sim.world
    hover = cfg.plant.hover_command
    sim.step_until(1.5)
    sim.send_setpoint(0.0, flags=ARM)

    def pilot(t: float) -> Setpoint:
        k = int(t // 3.0) % 4  # 5° steps on both axes and back, altitude held on the truth
        ax, ay = ((5.0, 0.0), (0.0, 0.0), (0.0, -5.0), (0.0, 0.0))[k]
        p = hover + 0.05 * (3.0 - world.pos[2]) - 0.05 * world.vel[2]
        return Setpoint(min(0.8, max(0.3, p)), ax, ay, 0.0, ARM)

    errs = []
    for r in sim.run(60.0, pilot, every=10):
        if r.t > 5.0:
            ue = rotate_inv(r.est_q, (0.0, 0.0, 1.0))
            ut = rotate_inv(r.true_q, (0.0, 0.0, 1.0))
            dot = sum(a * b for a, b in zip(ue, ut, strict=True))
            errs.append(math.degrees(math.acos(max(-1.0, min(1.0, dot)))))
    resid = [b - o for b, o in zip(world.gyro_bias, sim.fc.mpu.offset, strict=True)]
    assert max(abs(v) for v in resid[:2]) > math.radians(0.8 * DRIFT)  # it really drifted
    assert max(errs) < 2.5
    # the tilt bias was learnt in flight (heading bias is unobservable without a compass)
    for axis in (0, 1):
        assert sim.fc.imu.bias[axis] == pytest.approx(resid[axis], abs=math.radians(0.15))
