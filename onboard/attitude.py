"""AttitudeCtrl: cascaded angle -> rate PIDs per tilt axis, yaw heading loop, and the mixer.

Seed section 4 (fig. 6, eq. 50-53, 63, 69-70) with what a real controller
needs (docs/ONBOARD.md "Controller"):

* per tilt axis an angle PID whose output, limited to ``±rate_limit``, is the
  rate setpoint of a rate PID fed by the gyro (the seed differentiates the
  angle, eq. 64; the gyro is the same signal without the noise of a
  difference quotient); the rate PID's output is a differential thrust, as a
  fraction of one rotor's full thrust;
* yaw: heading error (setpoint - heading, wrapped to ±180°, seed eq. 69-70)
  times ``yaw_kp`` is a yaw-rate setpoint for a PI on the gyro's z rate;
* integrators limited, conditional anti-windup, derivative on measurement,
  output limits; integrators hold while power is below ``i_min_power`` and are
  held at zero while the land detector (:mod:`onboard.vertical`) says the
  vehicle is on the ground; all state is cleared on arming
  (:meth:`AttitudeCtrl.reset`).

Mixer (docs/ONBOARD.md "Frames and geometry"): motor 1 on +X, 2 on +Y, 3 on -Y, 4 on -X;
1 and 4 turn CCW, 2 and 3 CW. Thrust is ∝ command² (ESC linear in speed, thrust
∝ speed², eq. 50), so the mixer adds the controllers' differential thrusts to
the collective thrust ``power²`` and takes the square root (eq. 51-53)::

    X output ox: +motor 2, -motor 3         (τx = L (T2 - T3))
    Y output oy: +motor 4, -motor 1         (τy = L (T4 - T1): motor 1 on +X pushes
                                             +X up, a negative rotation about Y)
    yaw output oz: +motors 2, 3 (CW), -motors 1, 4 (CCW)

When a motor would leave ``[motor_min, motor_max]`` the collective is shifted
(attitude before altitude) and, if the differential alone does not fit, it is
scaled down.
"""

from __future__ import annotations

import math
from typing import ClassVar

from onboard.params import Tunable, set_defaults
from onboard.pid import Pid
from onboard.vertical import Vertical
from shared.quaternion import Quat, Vec3

Motors = tuple[float, float, float, float]

_RAD2DEG = 180.0 / math.pi


def mix(
    power: float,
    ox: float,
    oy: float,
    oz: float,
    motor_min: float = 0.0,
    motor_max: float = 1.0,
) -> Motors:
    """Motor commands 1..4 (0..1) from collective ``power`` and the axis outputs."""
    d1 = -oy - oz
    d2 = ox + oz
    d3 = -ox + oz
    d4 = oy - oz
    lo = motor_min * motor_min
    hi = motor_max * motor_max
    dmax = d1 if d1 > d2 else d2
    if d3 > dmax:
        dmax = d3
    if d4 > dmax:
        dmax = d4
    dmin = d1 if d1 < d2 else d2
    if d3 < dmin:
        dmin = d3
    if d4 < dmin:
        dmin = d4
    span = dmax - dmin
    room = hi - lo
    if span > room:
        k = room / span if span > 0.0 else 0.0
        d1 *= k
        d2 *= k
        d3 *= k
        d4 *= k
        dmax *= k
        dmin *= k
    base = power * power
    if base + dmax > hi:
        base = hi - dmax
    if base + dmin < lo:
        base = lo - dmin
    sqrt = math.sqrt
    t1 = base + d1
    t2 = base + d2
    t3 = base + d3
    t4 = base + d4
    return (
        sqrt(t1) if t1 > 0.0 else 0.0,
        sqrt(t2) if t2 > 0.0 else 0.0,
        sqrt(t3) if t3 > 0.0 else 0.0,
        sqrt(t4) if t4 > 0.0 else 0.0,
    )


class AttitudeCtrl:
    """Attitude controller (module ATTITUDE_CTRL). Tunables are plain attributes."""

    TUNABLES: ClassVar[tuple[Tunable, ...]] = (
        Tunable("angle_kp", 10.0, 0.0, 100.0, "1/s", "tilt angle P: deg/s of rate per deg"),
        Tunable("angle_ki", 0.0, 0.0, 100.0, "1/s^2", "tilt angle I"),
        Tunable("angle_kd", 0.0, 0.0, 5.0, "", "tilt angle D (on measurement)"),
        Tunable("angle_i_limit", 20.0, 0.0, 500.0, "deg/s", "tilt angle integrator limit"),
        Tunable("rate_limit", 250.0, 1.0, 2000.0, "deg/s", "tilt rate setpoint limit"),
        Tunable("rate_kp", 0.002, 0.0, 0.1, "1/(deg/s)", "tilt rate P: thrust per deg/s"),
        Tunable("rate_ki", 0.005, 0.0, 1.0, "1/deg", "tilt rate I"),
        Tunable("rate_kd", 2e-5, 0.0, 0.01, "s/deg", "tilt rate D (on measurement)"),
        Tunable("rate_i_limit", 0.05, 0.0, 0.5, "", "tilt rate integrator limit (thrust)"),
        Tunable("rate_d_lpf_hz", 40.0, 0.0, 250.0, "Hz", "rate D low-pass; 0 = off"),
        Tunable("tilt_out_limit", 0.25, 0.0, 1.0, "", "tilt rate PID output limit (thrust)"),
        Tunable("yaw_kp", 3.0, 0.0, 50.0, "1/s", "heading P: deg/s of yaw rate per deg"),
        Tunable("yaw_rate_limit", 90.0, 1.0, 1000.0, "deg/s", "yaw rate setpoint limit"),
        Tunable("yaw_rate_kp", 0.008, 0.0, 0.1, "1/(deg/s)", "yaw rate P"),
        Tunable("yaw_rate_ki", 0.02, 0.0, 1.0, "1/deg", "yaw rate I"),
        Tunable("yaw_i_limit", 0.03, 0.0, 0.5, "", "yaw rate integrator limit (thrust)"),
        Tunable("yaw_out_limit", 0.1, 0.0, 0.5, "", "yaw output limit (thrust)"),
        Tunable("max_tilt", 30.0, 1.0, 60.0, "deg", "setpoint angle_x/angle_y clamp"),
        Tunable("min_power", 0.05, 0.0, 0.5, "", "below: motors idle, controllers reset"),
        Tunable("i_min_power", 0.35, 0.0, 1.0, "", "below: integrators hold (ground)"),
        Tunable("descent_rate", 1.0, 0.0, 5.0, "m/s", "failsafe descent speed; 0 = fixed power"),
        Tunable("hover_prior", 0.5, 0.1, 0.9, "", "hover power until learned in flight"),
        Tunable("hover_tau_s", 2.0, 0.1, 60.0, "s", "hover power learning time constant"),
        Tunable("vz_kp", 2.0, 0.0, 20.0, "1/s", "descent: m/s^2 per m/s of speed error"),
        Tunable("vz_ki", 1.0, 0.0, 20.0, "1/s^2", "descent: speed error integral gain"),
        Tunable("land_time_s", 0.5, 0.1, 5.0, "s", "touchdown: still, below hover this long"),
        Tunable("climb_max", 1.5, 0.1, 5.0, "m/s", "vertical modes: fastest climb"),
        Tunable("sink_max", 1.0, 0.1, 5.0, "m/s", "vertical modes: fastest descent"),
        Tunable("height_kp", 0.8, 0.1, 5.0, "1/s", "height mode: m/s of climb per m of error"),
        Tunable("spinup_rate", 0.5, 0.05, 5.0, "1/s", "vertical modes: ground spin-up, power/s"),
        Tunable("baro_tau_s", 3.0, 0.0, 60.0, "s", "barometer fusion time constant; 0 = off"),
    )

    def __init__(self) -> None:
        self.angle_kp = 0.0
        self.angle_ki = 0.0
        self.angle_kd = 0.0
        self.angle_i_limit = 0.0
        self.rate_limit = 0.0
        self.rate_kp = 0.0
        self.rate_ki = 0.0
        self.rate_kd = 0.0
        self.rate_i_limit = 0.0
        self.rate_d_lpf_hz = 0.0
        self.tilt_out_limit = 0.0
        self.yaw_kp = 0.0
        self.yaw_rate_limit = 0.0
        self.yaw_rate_kp = 0.0
        self.yaw_rate_ki = 0.0
        self.yaw_i_limit = 0.0
        self.yaw_out_limit = 0.0
        self.max_tilt = 0.0
        self.min_power = 0.0
        self.i_min_power = 0.0
        self.descent_rate = 0.0
        self.hover_prior = 0.0
        self.hover_tau_s = 0.0
        self.vz_kp = 0.0
        self.vz_ki = 0.0
        self.land_time_s = 0.0
        self.climb_max = 0.0
        self.sink_max = 0.0
        self.height_kp = 0.0
        self.spinup_rate = 0.0
        self.baro_tau_s = 0.0
        set_defaults(self, self.TUNABLES)
        self.vertical = Vertical()
        """Vertical speed/height estimate, hover power, land detector (onboard.vertical)."""
        self.angle_x_pid = Pid()
        self.angle_y_pid = Pid()
        self.rate_x_pid = Pid()
        self.rate_y_pid = Pid()
        self.yaw_rate_pid = Pid()
        self.params_changed()
        self.angles: Vec3 = (0.0, 0.0, 0.0)
        """Measured angle_x, angle_y, heading (deg), last step."""
        self.rates: Vec3 = (0.0, 0.0, 0.0)
        """Measured body rates (deg/s), last step."""
        self.rate_sp: Vec3 = (0.0, 0.0, 0.0)
        self.outputs: Vec3 = (0.0, 0.0, 0.0)
        """The axis controllers' outputs ox, oy, oz (differential thrust), last step."""

    def params_changed(self) -> None:
        """Copy the flat tunables into the PID objects (after SET_CONFIG)."""
        for pid in (self.angle_x_pid, self.angle_y_pid):
            pid.kp = self.angle_kp
            pid.ki = self.angle_ki
            pid.kd = self.angle_kd
            pid.i_limit = self.angle_i_limit
            pid.out_limit = self.rate_limit
            pid.d_lpf_hz = 0.0
        for pid in (self.rate_x_pid, self.rate_y_pid):
            pid.kp = self.rate_kp
            pid.ki = self.rate_ki
            pid.kd = self.rate_kd
            pid.i_limit = self.rate_i_limit
            pid.out_limit = self.tilt_out_limit
            pid.d_lpf_hz = self.rate_d_lpf_hz
        y = self.yaw_rate_pid
        y.kp = self.yaw_rate_kp
        y.ki = self.yaw_rate_ki
        y.kd = 0.0
        y.i_limit = self.yaw_i_limit
        y.out_limit = self.yaw_out_limit
        v = self.vertical
        v.descent_rate = self.descent_rate
        v.hover_prior = self.hover_prior
        v.hover_tau_s = self.hover_tau_s
        v.vz_kp = self.vz_kp
        v.vz_ki = self.vz_ki
        v.land_time_s = self.land_time_s
        v.climb_max = self.climb_max
        v.sink_max = self.sink_max
        v.height_kp = self.height_kp
        v.spinup_rate = self.spinup_rate
        v.baro_tau_s = self.baro_tau_s
        v.params_changed()

    def reset(self) -> None:
        """Clear integrators and derivative memories (on arming)."""
        for pid in (
            self.angle_x_pid,
            self.angle_y_pid,
            self.rate_x_pid,
            self.rate_y_pid,
            self.yaw_rate_pid,
        ):
            pid.reset()
        self.rate_sp = (0.0, 0.0, 0.0)
        self.outputs = (0.0, 0.0, 0.0)

    def measure(self, q: Quat, gyro: Vec3) -> None:
        """Update the measured angles (seed eq. 63, 69) and rates without control."""
        w, x, y, z = q
        yz = 2.0 * (y * z + w * x)
        xz = 2.0 * (x * z - w * y)
        yz = 1.0 if yz > 1.0 else (-1.0 if yz < -1.0 else yz)
        xz = 1.0 if xz > 1.0 else (-1.0 if xz < -1.0 else xz)
        heading = math.atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))
        self.angles = (
            math.asin(yz) * _RAD2DEG,
            -math.asin(xz) * _RAD2DEG,
            heading * _RAD2DEG,
        )
        self.rates = (gyro[0] * _RAD2DEG, gyro[1] * _RAD2DEG, gyro[2] * _RAD2DEG)

    def update(
        self,
        q: Quat,
        gyro: Vec3,
        power: float,
        sp_x: float,
        sp_y: float,
        sp_z: float,
        dt: float,
        motor_min: float = 0.0,
        motor_max: float = 1.0,
    ) -> Motors | None:
        """One control step. Returns motor commands, or None when power < min_power
        (the caller then idles the motors); the controllers are reset in that case."""
        self.measure(q, gyro)
        if power < self.min_power:
            self.reset()
            return None
        ax, ay, heading = self.angles
        rx, ry, rz = self.rates
        lim = self.max_tilt
        nlim = -lim
        sp_x = lim if sp_x > lim else (nlim if sp_x < nlim else sp_x)
        sp_y = lim if sp_y > lim else (nlim if sp_y < nlim else sp_y)
        integ = power >= self.i_min_power
        landed = not self.vertical.airborne
        if landed:
            # on the ground (land detector): integrators held at zero, as Betaflight and
            # ArduPilot do; a sub-hover power for minutes leaves nothing to unwind at liftoff
            integ = False
            self.angle_x_pid.integ = 0.0
            self.angle_y_pid.integ = 0.0
            self.rate_x_pid.integ = 0.0
            self.rate_y_pid.integ = 0.0
            self.yaw_rate_pid.integ = 0.0
        rsx = self.angle_x_pid.update(sp_x, ax, dt, integ, rx)
        rsy = self.angle_y_pid.update(sp_y, ay, dt, integ, ry)
        ox = self.rate_x_pid.update(rsx, rx, dt, integ)
        oy = self.rate_y_pid.update(rsy, ry, dt, integ)
        ylim = self.yaw_rate_limit
        rsz = self.yaw_kp * ((sp_z - heading + 180.0) % 360.0 - 180.0)  # error wrapped to ±180
        rsz = ylim if rsz > ylim else (-ylim if rsz < -ylim else rsz)
        if landed:
            # on the ground the vehicle cannot turn: a heading error (the estimate's slow
            # drift about Z) would only spread the motors; the heading is held from liftoff
            rsz = 0.0
        oz = self.yaw_rate_pid.update(rsz, rz, dt, integ)
        self.rate_sp = (rsx, rsy, rsz)
        self.outputs = (ox, oy, oz)
        return mix(power, ox, oy, oz, motor_min, motor_max)
