"""quadlink SETPOINT -> Betaflight RC channels: pure functions, no I/O.

Conventions (docs/BETAFLIGHT.md "Signs"), verified against Betaflight 4.6 SITL:

* quadlink ``angle_x`` / ``angle_y`` are right-handed rotations about body X
  (forward) and Y (left) with Z up: ``angle_x`` > 0 lowers the right side,
  ``angle_y`` > 0 lowers the nose. Betaflight's roll > 0 is right side down and
  pitch > 0 nose down (MSP_ATTITUDE), and stick > 1500 µs commands the positive
  angle on both axes: the signs agree.
* quadlink's heading ``angle_z`` is counter-clockwise seen from above (an atan2
  in a Z-up frame); Betaflight's yaw is a compass heading, clockwise. So
  ``bf_heading = -angle_z`` (mod 360), and yaw stick > 1500 turns clockwise.

ANGLE mode: the angle target is ``angle_limit * rate(stick) / max_rate``, where
``rate`` is Betaflight's ACTUAL rates curve (``fc/rc.c`` ``applyActualRates``)::

    rate(x) = c*x + (m - c)*x*|x|      (expo 0; c = 10*rc_rate, m = max(c, 10*srate))

:func:`stick_for_rate` inverts it, so the mapping is exact for any rc_rate /
srate (``relay fc-setup`` sets them equal, which makes it linear:
``angle = angle_limit * (us - 1500) / 500``). Other rate types or a non-zero
expo are refused before arming (:func:`rates_problem`).
"""

from __future__ import annotations

import math

from shared.msp import RATES_TYPE_ACTUAL, Rates

RC_MID_US = 1500
RC_MIN_US = 1000
RC_MAX_US = 2000
RC_HALF_RANGE_US = 500
AUX_LOW_US = 1000
AUX_HIGH_US = 2000
CHANNELS = 8
"""Always send at least 8 channels: Betaflight sets omitted ones to 0 µs (invalid)."""

HEADING_KP_PER_S = 1.0
"""Heading loop gain: commanded yaw rate (deg/s) per degree of heading error."""
MAX_YAW_RATE_DPS = 30.0
"""The heading loop never asks for more than this yaw rate."""
YAW_MIN_POWER = 0.1
"""Below this power (on the ground, spinning up) the heading loop is off: yaw centred."""


def rates_problem(r: Rates) -> str | None:
    """Why the mapping cannot be trusted with these settings (None when it can)."""
    if r.rates_type != RATES_TYPE_ACTUAL:
        return f"rates_type {r.rates_type} is not ACTUAL ({RATES_TYPE_ACTUAL})"
    if any(r.expo):
        return f"rc expo {r.expo} is not 0"
    if any(c <= 0 for c in r.rc_rate):
        return f"rc_rate {r.rc_rate} has a zero"
    if not 10.0 <= r.angle_limit_deg <= 90.0:
        return f"angle_limit {r.angle_limit_deg:g} outside 10..90"
    return None


def stick_for_rate(rate: float, center: float, max_rate: float) -> float:
    """Stick deflection x in -1..1 with ``c*x + (m-c)*x*|x| = rate`` (clamped)."""
    a = max(0.0, max_rate - center)
    r = min(abs(rate), max_rate)
    if a <= 1e-9:
        x = r / center
    else:
        x = (-center + math.sqrt(center * center + 4.0 * a * r)) / (2.0 * a)
    return math.copysign(min(1.0, x), rate)


def _us(x: float) -> int:
    return max(RC_MIN_US, min(RC_MAX_US, round(RC_MID_US + RC_HALF_RANGE_US * x)))


def tilt_us(angle_deg: float, axis: int, r: Rates) -> int:
    """Stick (µs) for an ANGLE-mode target of ``angle_deg`` on roll (0) or pitch (1)."""
    frac = max(-1.0, min(1.0, angle_deg / r.angle_limit_deg))
    m = r.max_rate(axis)
    return _us(stick_for_rate(frac * m, 10.0 * r.rc_rate[axis], m))


def yaw_rate_us(rate_dps: float, r: Rates) -> int:
    m = r.max_rate(2)
    return _us(stick_for_rate(rate_dps, 10.0 * r.rc_rate[2], m))


def wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def bf_heading(angle_z: float) -> float:
    """quadlink heading (counter-clockwise, deg) -> Betaflight compass heading 0..360."""
    return (-angle_z) % 360.0


def heading_rate(target_bf_deg: float, yaw_bf_deg: float) -> float:
    """Yaw rate (deg/s, clockwise positive) that turns the vehicle toward the target."""
    err = wrap180(target_bf_deg - yaw_bf_deg)
    return max(-MAX_YAW_RATE_DPS, min(MAX_YAW_RATE_DPS, HEADING_KP_PER_S * err))


def throttle_us(power: float) -> int:
    p = 0.0 if not math.isfinite(power) else max(0.0, min(1.0, power))
    return round(RC_MIN_US + (RC_MAX_US - RC_MIN_US) * p)


def channels(
    *,
    power: float,
    angle_x: float,
    angle_y: float,
    yaw_rate_dps: float | None,
    arm_switch: bool,
    rates: Rates | None,
) -> tuple[int, ...]:
    """The 8 raw channels (AETR1234): roll, pitch, throttle, yaw, AUX1 = ARM,
    AUX2 = ANGLE (always on), AUX3, AUX4 centred.

    ``rates`` None (settings not read yet) or ``power`` 0 with the switch low gives
    the safe frame: sticks centred, throttle low."""
    if rates is None:
        roll = pitch = yaw = RC_MID_US
        thr = RC_MIN_US
    else:
        roll = tilt_us(angle_x, 0, rates)
        pitch = tilt_us(angle_y, 1, rates)
        yaw = RC_MID_US if yaw_rate_dps is None else yaw_rate_us(yaw_rate_dps, rates)
        thr = throttle_us(power)
    aux1 = AUX_HIGH_US if arm_switch else AUX_LOW_US
    return (roll, pitch, thr, yaw, aux1, AUX_HIGH_US, RC_MID_US, RC_MID_US)


def level_channels(*, power: float, arm_switch: bool) -> tuple[int, ...]:
    """Sticks centred (level in ANGLE mode, no yaw rate, whatever the rates curve) at
    ``power``: what the relay flies when it cannot trust the controller's rates
    (docs/BETAFLIGHT.md "What the relay trusts")."""
    aux1 = AUX_HIGH_US if arm_switch else AUX_LOW_US
    return (
        RC_MID_US,
        RC_MID_US,
        throttle_us(power),
        RC_MID_US,
        aux1,
        AUX_HIGH_US,
        RC_MID_US,
        RC_MID_US,
    )
