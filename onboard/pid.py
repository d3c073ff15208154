"""A discrete PID as a flight controller needs it (seed eq. 47-49, plus what it lacked).

* the integrator accumulates ``ki · e · dt`` in output units and is clamped to
  ``±i_limit`` (so the limit reads directly as the share of the output the
  integral may hold);
* anti-windup by conditional integration: while the output is saturated the
  integrator only moves in the direction that brings it out of saturation;
* derivative on the measurement, not on the error (a setpoint step gives no
  derivative kick), through a first-order low-pass of ``d_lpf_hz``; a caller
  that has a better derivative (a gyro) passes it as ``meas_rate``;
* output clamped to ``±out_limit``; :meth:`reset` clears all state.
"""

from __future__ import annotations

import math


class Pid:
    __slots__ = (
        "_alpha",
        "_alpha_dt",
        "_alpha_fc",
        "_d",
        "_has_prev",
        "_prev",
        "d_lpf_hz",
        "i_limit",
        "integ",
        "kd",
        "ki",
        "kp",
        "out_limit",
    )

    def __init__(
        self,
        kp: float = 0.0,
        ki: float = 0.0,
        kd: float = 0.0,
        i_limit: float = 0.0,
        out_limit: float = math.inf,
        d_lpf_hz: float = 0.0,
    ) -> None:
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.i_limit = i_limit
        self.out_limit = out_limit
        self.d_lpf_hz = d_lpf_hz
        self.integ = 0.0
        self._prev = 0.0
        self._d = 0.0
        self._has_prev = False
        self._alpha = 1.0
        self._alpha_dt = -1.0
        self._alpha_fc = -1.0

    def reset(self) -> None:
        self.integ = 0.0
        self._prev = 0.0
        self._d = 0.0
        self._has_prev = False

    def update(
        self,
        setpoint: float,
        meas: float,
        dt: float,
        integrate: bool = True,
        meas_rate: float | None = None,
    ) -> float:
        """One step; ``integrate=False`` holds the integrator (e.g. on the ground)."""
        e = setpoint - meas
        # derivative on measurement, low-passed
        if meas_rate is None:
            raw = (meas - self._prev) / dt if self._has_prev and dt > 0.0 else 0.0
        else:
            raw = meas_rate
        self._prev = meas
        self._has_prev = True
        fc = self.d_lpf_hz
        if fc > 0.0 and dt > 0.0:
            if fc != self._alpha_fc or dt != self._alpha_dt:
                self._alpha_fc = fc
                self._alpha_dt = dt
                self._alpha = 1.0 - math.exp(-2.0 * math.pi * fc * dt)
            d = self._d
            d += (raw - d) * self._alpha
            self._d = d
        else:
            self._d = d = raw
        p_d = self.kp * e - self.kd * d
        lim = self.out_limit
        integ = self.integ
        if integrate and self.ki != 0.0:
            new = integ + self.ki * e * dt
            il = self.i_limit
            new = il if new > il else (-il if new < -il else new)
            u_new = p_d + new
            # conditional integration: never wind further into saturation
            if (u_new <= lim or new < integ) and (u_new >= -lim or new > integ):
                integ = new
            self.integ = integ
        u = p_d + integ
        return lim if u > lim else (-lim if u < -lim else u)
