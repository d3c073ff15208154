"""Mixer signs against the seed's geometry (physically, through the plant) and the PID."""

from __future__ import annotations

import random

import pytest

from onboard.attitude import mix
from onboard.config import PlantConfig, SensorConfig
from onboard.pid import Pid
from onboard.world import World


def _airborne_response(motors: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Body rates after 20 ms of ``motors`` on a plant hovering in the air (noise off)."""
    w = World(PlantConfig(), SensorConfig(), 0.001, random.Random(1))
    w.pos = (0.0, 0.0, 10.0)
    w.on_ground = False
    h = w.hover_command()
    w.rotors = (h * 1300.6,) * 4
    w.advance(motors, 20)
    return w.omega


@pytest.mark.parametrize(
    ("axis", "sign"), [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0), (2, -1.0)]
)
def test_mixer_output_turns_the_plant_the_right_way(axis: int, sign: float) -> None:
    """A positive X/Y/yaw output gives a positive body rate about X/Y/Z, and only that."""
    outs = [0.0, 0.0, 0.0]
    outs[axis] = 0.02 * sign
    omega = _airborne_response(mix(0.5, *outs))
    assert omega[axis] * sign > 1e-3
    for other in range(3):
        if other != axis:
            assert abs(omega[other]) < 0.05 * abs(omega[axis])


def test_mixer_geometry_motor_by_motor() -> None:
    """Seed geometry: X output +motor 2 -motor 3; Y output +motor 4 -motor 1 (physical
    sign: motor 1 on +X lifting is a negative rotation about Y); yaw +CW pair (2, 3)."""
    base = mix(0.5, 0.0, 0.0, 0.0)
    assert base == pytest.approx((0.5, 0.5, 0.5, 0.5))
    m = mix(0.5, 0.05, 0.0, 0.0)
    assert m[1] > 0.5 > m[2] and m[0] == pytest.approx(0.5) and m[3] == pytest.approx(0.5)
    m = mix(0.5, 0.0, 0.05, 0.0)
    assert m[3] > 0.5 > m[0] and m[1] == pytest.approx(0.5) and m[2] == pytest.approx(0.5)
    m = mix(0.5, 0.0, 0.0, 0.05)
    assert m[1] > 0.5 and m[2] > 0.5 and m[0] < 0.5 and m[3] < 0.5


def test_mixer_square_root_and_clamps() -> None:
    # thrust ∝ command²: the differential is added in thrust, then the root taken
    m = mix(0.5, 0.05, 0.0, 0.0)
    assert m[1] ** 2 - 0.25 == pytest.approx(0.05)
    assert m[2] ** 2 - 0.25 == pytest.approx(-0.05)
    for p in (0.0, 0.06, 0.5, 0.99, 1.0):
        for o in (-1.0, -0.3, 0.0, 0.3, 1.0):
            out = mix(p, o, -o, o / 2, 0.05, 1.0)
            assert all(0.05 - 1e-9 <= v <= 1.0 + 1e-9 for v in out)
    # at full power the collective gives way so that the differential survives
    m = mix(1.0, 0.1, 0.0, 0.0, 0.0, 1.0)
    assert m[1] > m[2]


def test_pid_proportional_integral_limits() -> None:
    pid = Pid(kp=2.0, ki=1.0, i_limit=0.5, out_limit=10.0)
    assert pid.update(1.0, 0.0, 0.1) == pytest.approx(2.0 + 0.1)
    for _ in range(100):
        pid.update(1.0, 0.0, 0.1)
    assert pid.integ == pytest.approx(0.5)  # integrator limit


def test_pid_anti_windup_in_saturation() -> None:
    pid = Pid(kp=1.0, ki=10.0, i_limit=100.0, out_limit=1.0)
    for _ in range(1000):
        u = pid.update(5.0, 0.0, 0.01)
    assert u == pytest.approx(1.0)
    assert pid.integ < 1.0  # did not wind up to i_limit
    # when the error reverses, the output leaves saturation at once
    assert pid.update(-1.0, 0.0, 0.01) < 0.0


def test_pid_integrator_holds_when_told() -> None:
    pid = Pid(kp=0.0, ki=1.0, i_limit=10.0)
    for _ in range(10):
        pid.update(1.0, 0.0, 0.1, integrate=False)
    assert pid.integ == 0.0


def test_pid_derivative_on_measurement_no_setpoint_kick() -> None:
    pid = Pid(kp=0.0, kd=1.0)
    pid.update(0.0, 0.0, 0.01)
    assert pid.update(10.0, 0.0, 0.01) == 0.0  # setpoint step: no kick
    assert pid.update(10.0, 0.1, 0.01) == pytest.approx(-10.0)  # measurement moves: damps
    pid.reset()
    assert pid.update(0.0, 5.0, 0.01) == 0.0  # no derivative from a stale memory


def test_pid_derivative_from_caller_rate() -> None:
    pid = Pid(kp=1.0, kd=0.5)
    assert pid.update(1.0, 0.0, 0.01, meas_rate=2.0) == pytest.approx(1.0 - 1.0)
