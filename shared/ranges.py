"""What a measured value can be: the physical ranges telemetry is checked against when
it is decoded (docs/PROTOCOL.md section 4).

A controller that reports a value outside these (1e38 degrees, a NaN, an int16 extreme
read as 3276.7 degrees) sends a bad frame: the decoder rejects it (``bad_value``) and
nothing of it is shown, logged or plotted as a measurement. The bounds are generous
(what any sensor or estimator of a multirotor can report), never tight enough to drop
a real reading.

Per REQUEST_MEASUREMENT module, the bound of each value by position (values beyond the
table need only be finite, so a reader of a longer answer keeps working)::

    MPU6050        gyro x, y, z |rad/s| <= 70 (4000 deg/s), accel x, y, z |g| <= 32
    IMU_HORIZON    w, x, y, z each |.| <= 1, norm within 1 +- 0.1
    ATTITUDE_CTRL  angle_x, angle_y, angle_z |deg| <= 180, rates |deg/s| <= 4000,
                   height |m| <= 20000, vertical speed |m/s| <= 300, hover 0..1,
                   airborne 0..1
    PWM_OUT        (Betaflight's extra) battery voltage 0..100 V, current |A| <= 1000

CURR_OUTPUT values (the answer does not name its module): finite, |v| <= 1000;
motor commands (PWM_OUT) in 0..1 (:data:`MOTOR_RANGE`, checked where they are read).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from shared.ids import Module

GYRO_MAX_RAD_S = math.radians(4000.0)
ACCEL_MAX_G = 32.0
ANGLE_MAX_DEG = 180.0
RATE_MAX_DEG_S = 4000.0
HEIGHT_MAX_M = 20000.0
VERTICAL_SPEED_MAX_M_S = 300.0
QUAT_NORM_TOLERANCE = 0.1
BATTERY_MAX_V = 100.0
CURRENT_MAX_A = 1000.0
OUTPUT_MAX_ABS = 1000.0
MOTOR_RANGE = (0.0, 1.0)
_SLACK = 1e-3
"""f32 rounding at a bound (an angle of exactly 180 deg, a quaternion component of 1)."""

Bound = tuple[str, float, float]

MEASUREMENT_BOUNDS: dict[int, tuple[Bound, ...]] = {
    Module.MPU6050: (
        *((f"gyro_{a}", -GYRO_MAX_RAD_S, GYRO_MAX_RAD_S) for a in "xyz"),
        *((f"accel_{a}", -ACCEL_MAX_G, ACCEL_MAX_G) for a in "xyz"),
    ),
    Module.IMU_HORIZON: tuple((f"q{c}", -1.0, 1.0) for c in "wxyz"),
    Module.ATTITUDE_CTRL: (
        *((f"angle_{a}", -ANGLE_MAX_DEG, ANGLE_MAX_DEG) for a in "xyz"),
        *((f"rate_{a}", -RATE_MAX_DEG_S, RATE_MAX_DEG_S) for a in "xyz"),
        ("height", -HEIGHT_MAX_M, HEIGHT_MAX_M),
        ("vertical_speed", -VERTICAL_SPEED_MAX_M_S, VERTICAL_SPEED_MAX_M_S),
        ("hover", 0.0, 1.0),
        ("airborne", 0.0, 1.0),
    ),
    Module.PWM_OUT: (
        ("battery_v", 0.0, BATTERY_MAX_V),
        ("current_a", -CURRENT_MAX_A, CURRENT_MAX_A),
    ),
}


def measurement_problem(module: int, values: Sequence[float]) -> str | None:
    """Why ``values`` (a REQUEST_MEASUREMENT answer of ``module``) cannot be a
    measurement, or None when every value is finite and within its bound."""
    for i, v in enumerate(values):
        if not math.isfinite(v):
            return f"value [{i}] is {v}"
    bounds = MEASUREMENT_BOUNDS.get(module, ())
    for (name, lo, hi), v in zip(bounds, values, strict=False):
        if not lo - _SLACK <= v <= hi + _SLACK:
            return f"{name} {v:g} outside {lo:g}..{hi:g}"
    if module == Module.IMU_HORIZON and len(values) >= 4:
        norm = math.sqrt(sum(v * v for v in values[:4]))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            return f"quaternion norm {norm:g} is not 1"
    return None


def output_problem(values: Sequence[float]) -> str | None:
    """Why ``values`` (a CURR_OUTPUT answer) cannot be outputs, or None."""
    for i, v in enumerate(values):
        if not math.isfinite(v) or abs(v) > OUTPUT_MAX_ABS:
            return f"value [{i}] is {v:g}"
    return None


def motors_in_range(values: Sequence[float]) -> bool:
    """Motor commands (CURR_OUTPUT of PWM_OUT) each in :data:`MOTOR_RANGE`."""
    lo, hi = MOTOR_RANGE
    return all(lo <= v <= hi for v in values)
