"""MPU6050 model: noise density, bias, quantisation, clipping, vibration, saturation events."""

from __future__ import annotations

import math
import random
import statistics

import pytest

from onboard.config import PlantConfig, SensorConfig
from onboard.firmware import FlightController
from onboard.world import World
from shared.checker import Event

FS = 1000.0


def samples(sensor: SensorConfig, n: int = 4000, seed: int = 1) -> list[tuple[float, ...]]:
    w = World(PlantConfig(), sensor, 1.0 / FS, random.Random(seed))
    out: list[tuple[float, ...]] = []
    for _ in range(n):
        w.advance((0.0, 0.0, 0.0, 0.0), 1)
        g, a = w.read_imu()
        out.append(g + a)
    return out


def test_white_noise_matches_the_datasheet_density() -> None:
    s = SensorConfig(dlpf_hz=0.0, adc_bits=0, gyro_bias_dps=0.0, accel_bias_mg=0.0)
    data = samples(s)
    gyro_sigma = 0.005 * math.pi / 180.0 * math.sqrt(FS / 2.0)
    accel_sigma = 400e-6 * math.sqrt(FS / 2.0)
    for axis in range(3):
        sd = statistics.pstdev(d[axis] for d in data)
        assert sd == pytest.approx(gyro_sigma, rel=0.1)
        sd = statistics.pstdev(d[3 + axis] for d in data)
        assert sd == pytest.approx(accel_sigma, rel=0.1)
    assert statistics.fmean(d[5] for d in data) == pytest.approx(1.0, abs=1e-3)


def test_dlpf_reduces_noise_to_its_bandwidth() -> None:
    s = SensorConfig(dlpf_hz=42.0, adc_bits=0, gyro_bias_dps=0.0, accel_bias_mg=0.0)
    data = samples(s, 8000)
    # first-order low-pass: equivalent noise bandwidth ≈ (π/2)·fc (slightly more, discrete)
    expect = 0.005 * math.pi / 180.0 * math.sqrt(math.pi / 2.0 * 42.0)
    sd = statistics.pstdev(d[0] for d in data[100:])
    assert sd == pytest.approx(expect, rel=0.25)


def test_per_run_bias_differs_by_seed_and_is_constant() -> None:
    s = SensorConfig(gyro_noise_dps_rthz=0.0, accel_noise_ug_rthz=0.0, adc_bits=0)
    a = samples(s, 200, seed=1)
    b = samples(s, 200, seed=2)
    assert a[-1][0] != b[-1][0]
    assert a[-1][0] == pytest.approx(a[-50][0], abs=1e-12)
    assert abs(a[-1][0]) < math.radians(20.0)


def test_gyro_offset_drifts_linearly_when_asked() -> None:
    s = SensorConfig(gyro_noise_dps_rthz=0.0, accel_noise_ug_rthz=0.0, adc_bits=0)
    still = World(PlantConfig(), s, 1.0 / FS, random.Random(3))
    b0 = still.gyro_bias
    still.advance((0.0, 0.0, 0.0, 0.0), 1000)
    assert still.gyro_bias == b0 and still.gyro_drift == (0.0, 0.0, 0.0)  # default: none
    d = SensorConfig(
        gyro_noise_dps_rthz=0.0, accel_noise_ug_rthz=0.0, adc_bits=0, gyro_drift_dps_per_min=6.0
    )
    w = World(PlantConfig(), d, 1.0 / FS, random.Random(3))
    assert w.gyro_bias == b0  # the same per-run offset; the drift is drawn after it
    for _ in range(500):
        w.advance((0.0, 0.0, 0.0, 0.0), 2)  # 1 s
    for axis in range(3):
        change = math.degrees(w.gyro_bias[axis] - b0[axis])
        assert abs(change) == pytest.approx(0.1, rel=1e-6)  # 6 deg/s per min = 0.1 deg/s/s
    g, _ = w.read_imu()
    assert g[0] == pytest.approx(w.gyro_bias[0], abs=math.radians(0.01))


def test_quantised_to_16_bits() -> None:
    data = samples(SensorConfig(), 50)
    lsb_g = math.radians(2000.0) / 32768
    lsb_a = 8.0 / 32768
    for d in data:
        for v in d[:3]:
            assert v / lsb_g == pytest.approx(round(v / lsb_g), abs=1e-6)
        for v in d[3:]:
            assert v / lsb_a == pytest.approx(round(v / lsb_a), abs=1e-6)


def test_full_scale_clipping_and_saturation_event() -> None:
    w = World(PlantConfig(), SensorConfig(), 0.001, random.Random(1))
    w.on_ground = False
    w.pos = (0.0, 0.0, 100.0)
    w.omega = (math.radians(3000.0), 0.0, 0.0)  # beyond ±2000 °/s
    w.advance((0.0, 0.0, 0.0, 0.0), 200)
    g, _ = w.read_imu()
    assert g[0] == pytest.approx(math.radians(2000.0), rel=1e-3)
    fc = FlightController()
    fc.step(0.0, g, (0.0, 0.0, 1.0))
    fc.step(0.002, g, (0.0, 0.0, 1.0))
    assert [e[2] for e in fc.checker.entries] == [Event.GYRO_SATURATED]  # logged once


def test_motor_vibration_scales_with_rotor_speed_squared() -> None:
    def accel_sd(cmd: float) -> float:
        s = SensorConfig(gyro_noise_dps_rthz=0.0, accel_noise_ug_rthz=0.0, adc_bits=0, dlpf_hz=0.0)
        w = World(PlantConfig(), s, 0.001, random.Random(3))
        w.advance((cmd,) * 4, 500)  # spin up (on the ground at low power)
        xs = []
        for _ in range(2000):
            w.advance((cmd,) * 4, 1)
            xs.append(w.read_imu()[1][0])
        return statistics.pstdev(xs)

    low, high = accel_sd(0.2), accel_sd(0.4)
    assert low > 0.0
    assert high / low == pytest.approx(4.0, rel=0.2)
