"""The barometer: its model, the fusion in the vertical estimate, and a failing sensor.

Lockstep; generous bounds (the tuned numbers: bench/vertical_step.py, docs/PERFORMANCE.md
"Vertical control")."""

from __future__ import annotations

import math
import random
import statistics
import struct

import pytest

from onboard.baro import Barometer, altitude_m, pressure_pa
from onboard.config import BaroConfig, load_config
from onboard.sim import Simulation
from shared.checker import Event
from shared.ids import SetpointFlag, VerticalMode
from shared.messages import Setpoint

ARM = int(SetpointFlag.ARM)


def height(h: float) -> Setpoint:
    return Setpoint(1.0, 0.0, 0.0, 0.0, ARM, VerticalMode.HEIGHT, h)


def armed(seed: int, baro_tau_s: float | None = None) -> Simulation:
    cfg = load_config()
    if baro_tau_s is not None:
        cfg = cfg.model_copy(update={"controller": {"ATTITUDE_CTRL": {"baro_tau_s": baro_tau_s}}})
    sim = Simulation(cfg, seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    assert sim.fc.armed
    return sim


def test_isa_inverse_and_the_model_noise_quantisation_drift() -> None:
    for h in (-50.0, 0.0, 3.0, 100.0, 2000.0):
        assert altitude_m(pressure_pa(h)) == pytest.approx(h, abs=1e-6)
    cfg = BaroConfig(offset_pa=0.0, drift_pa_per_min=0.0, lag_s=0.0)
    b = Barometer(cfg, random.Random(1))
    out = [b.sample(i * 0.02, 10.0) for i in range(3000)]
    dev = [altitude_m(p) - 10.0 for p in out]
    assert abs(statistics.fmean(dev)) < 0.01
    assert 0.08 < statistics.pstdev(dev) < 0.12  # ~0.1 m RMS
    assert all(abs(p / cfg.quant_pa - round(p / cfg.quant_pa)) < 1e-6 for p in out)
    drift = Barometer(BaroConfig(noise_pa=0.0, quant_pa=0.0, offset_pa=0.0), random.Random(2))
    p0 = drift.sample(0.0, 0.0)
    assert abs(drift.sample(60.0, 0.0) - p0) == pytest.approx(1.0)  # 1 Pa per minute
    lag = Barometer(
        BaroConfig(noise_pa=0.0, quant_pa=0.0, offset_pa=0.0, drift_pa_per_min=0.0),
        random.Random(3),
    )
    lag.sample(0.0, 0.0)
    after_lag = altitude_m(lag.sample(0.02, 10.0))
    assert 0.0 < after_lag < 10.0  # a step is lagged


def test_the_barometer_draws_nothing_from_the_plants_random_sequence() -> None:
    with_baro = Simulation(seed=5)
    cfg = load_config().model_copy(update={"baro": BaroConfig(rate_hz=0.0)})
    without = Simulation(cfg, seed=5)
    assert without.world.baro is None and with_baro.world.baro is not None
    for sim in (with_baro, without):
        sim.step_until(0.5)
    assert with_baro.world.imu_sample == without.world.imu_sample


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_true_height_held_over_a_minute(seed: int) -> None:
    sim = armed(seed)
    for _ in sim.run(12.0, lambda t: height(3.0), every=1000):
        pass
    worst = 0.0
    for r in sim.run(60.0, lambda t: height(3.0), every=25):
        worst = max(worst, abs(r.position[2] - 3.0))
    assert worst < 0.25, worst  # measured 0.13-0.14 m (docs/PERFORMANCE.md); target 0.2
    assert not sim.fc.att.vertical.baro_failed


def test_accelerometer_alone_drifts_that_is_what_the_barometer_fixes() -> None:
    sim = armed(1, baro_tau_s=0.0)
    for _ in sim.run(72.0, lambda t: height(3.0), every=1000):
        pass
    assert abs(sim.fc.att.vertical.height - 3.0) < 0.1
    assert abs(sim.world.pos[2] - 3.0) > 1.0  # the truth ran away (measured ~2 m)


def _hover_then_fault(fault: object) -> tuple[Simulation, float]:
    sim = armed(2)
    for _ in sim.run(12.0, lambda t: height(3.0), every=1000):
        pass
    baro = sim.world.baro
    assert baro is not None
    stuck = baro.pa
    faults = {
        "nan": lambda p: math.nan,
        "stuck": lambda p: stuck,
        "wild": lambda p: p - 2000.0,  # reads ~170 m higher
        "zero": lambda p: 0.0,
    }
    baro.fault = faults[str(fault)]
    z0 = sim.world.pos[2]
    worst = 0.0
    for r in sim.run(10.0, lambda t: height(3.0), every=25):
        worst = max(worst, abs(r.position[2] - z0))
    return sim, worst


@pytest.mark.parametrize("fault", ["nan", "stuck", "wild", "zero"])
def test_a_failed_barometer_is_rejected_and_logged_not_flown(fault: str) -> None:
    sim, worst = _hover_then_fault(fault)
    v = sim.fc.att.vertical
    assert v.baro_failed
    codes = [e[2] for e in sim.fc.checker.entries]
    assert codes.count(Event.BARO_FAILED) == 1
    assert worst < 0.3, worst  # the accelerometer alone for 10 s: no motion
    assert math.isfinite(v.height) and math.isfinite(v.vz)


def test_betaflight_sitl_gets_the_barometer_models_reading() -> None:
    from onboard import betaflight_sitl as bs
    from onboard.world import World

    cfg = load_config(bs.PRESET_5INCH)
    w = World(cfg.plant, cfg.sensor, 1.0 / cfg.rates.plant_hz, random.Random(1), cfg.baro)
    w.on_ground = False
    for _ in range(200):  # the Betaflight plant's steps: 1 kHz, the barometer at 50 Hz
        w.pos = (0.0, 0.0, 20.0)
        w.advance((0.0, 0.0, 0.0, 0.0), 1)
    assert w.baro is not None and w.baro_seq == 10
    fdm_pa = struct.unpack("<d", bs.fdm_packet(0.2, w)[136:144])[0]
    assert fdm_pa == w.baro.pa  # the sensor's reading, from the same true height
    assert abs(altitude_m(fdm_pa) - w.pos[2]) < 10.0  # within the per-run offset (~4 m)


def test_a_failsafe_descent_on_a_failed_barometer_still_lands_gently() -> None:
    sim = armed(3)
    for _ in sim.run(10.0, lambda t: height(5.0), every=1000):
        pass
    assert sim.world.baro is not None
    sim.world.baro.fault = lambda p: math.nan
    for _ in sim.run(2.0, lambda t: height(5.0), every=1000):
        pass
    assert sim.fc.att.vertical.baro_failed
    sim.world.touchdown_peak = 0.0
    for _ in sim.run(20.0, None, every=1000):  # the link is gone: the controller's watchdog
        if not sim.fc.armed:
            break
    assert not sim.fc.armed and sim.world.on_ground
    assert 0.2 < sim.world.touchdown_peak < 1.0
    assert Event.LANDED_DISARMED in [e[2] for e in sim.fc.checker.entries]


def test_a_failed_barometer_is_used_again_after_healthy_readings_on_the_ground() -> None:
    sim, _ = _hover_then_fault("wild")
    assert sim.world.baro is not None and sim.fc.att.vertical.baro_failed
    sim.world.baro.fault = None  # healthy again, still in the air: not used in this flight
    for _ in sim.run(3.0, lambda t: height(3.0), every=1000):
        pass
    assert sim.fc.att.vertical.baro_failed
    for _ in sim.run(12.0, lambda t: Setpoint(1.0, 0, 0, 0, ARM, VerticalMode.CLIMB, -1.0)):
        pass
    assert sim.world.on_ground
    sim.send_setpoint(0.0)  # disarm
    for _ in sim.run(3.0, lambda t: Setpoint(0.0), every=1000):
        pass
    v = sim.fc.att.vertical
    assert not v.baro_failed and v.baro_ref is not None
