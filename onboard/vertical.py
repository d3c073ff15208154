"""Vertical state from the MPU6050 and the barometer, hover power, land detector, descent.

The controller has no GPS: what it knows about its height comes from the
accelerometer rotated into the world frame through the attitude estimate
(IMU_Horizon's quaternion), for the short term, and from the barometer, for the
long term. :class:`Vertical` keeps (docs/ONBOARD.md "Vertical estimate, hover
power, landing" and "Barometer fusion"):

* **vertical speed and height**: ``a = g (f_world_z - 1 - bias) + acc_corr``
  integrated twice, with ``bias`` (the accelerometer's world-Z offset) calibrated
  while the vehicle rests disarmed. The bias is the mean of ``|f| - 1 g`` at rest
  (disarmed, or armed with the motors idle on the ground). What the sensor reads in
  flight beyond that offset (~0.1 mg, 2 m a minute of height) is corrected by the
  barometer: a third-order complementary filter (:meth:`Vertical.baro_sample`, at
  the barometer's rate) pulls height, speed and the in-flight correction
  ``acc_corr`` towards the barometer's height with the time constant
  ``baro_tau_s`` (gains ``3/τ``, ``3/τ²``, ``1/τ³``: three real poles at ``-1/τ``;
  a constant accelerometer offset leaves no height error). Heights are relative to
  the barometer's reading on the ground (``baro_ref``, followed while landed or
  disarmed). On the ground the estimate is reset as before (landed: speed and
  height 0). Without a barometer (``baro_tau_s`` 0, none fitted, or one rejected as
  failed) the integrator runs free in the air, as before: a leak towards zero would
  bias exactly the steady descent the failsafe flies.
* **barometer checks**: a reading that is not finite or outside 30-110 kPa, one
  repeated exactly ``BARO_STUCK_N`` times (a live sensor's noise always moves its
  last digits), or, in the air, more than ``BARO_GATE_M`` from the estimate is
  rejected; rejections for ``BARO_FAIL_S`` in a row mark the barometer failed: the
  estimate is the accelerometer's alone (with the correction learned so far) until
  it has been healthy for ``BARO_RECOVER_S`` while disarmed.
* **hover power**, learned in flight as ArduPilot learns MOT_THST_HOVER (a slow
  filter while level and not climbing fast), with the accelerometer's thrust
  reading taken into account: the thrust along body Z is ∝ power² (ESC linear
  in speed, thrust ∝ speed²), so ``hover = power / sqrt(f_z)`` with ``f_z`` the
  body-Z specific force in g: correct while accelerating too. Until it has
  learned, the estimate is the ``hover_prior`` parameter.
* **land detector** (Betaflight/ArduPilot style): landed until the estimate
  shows the vehicle moving up, the barometer shows it above the ground
  (``LIFTOFF_BARO_M``: a climb too slow for the leaky speed estimate) or the
  collective thrust reaches ``LAND_THRUST_FRACTION`` of the hover thrust (near
  hover power a vehicle is never counted as landed, ArduPilot's rule), then
  airborne until, for
  ``land_time_s``, the collective is below hover, the vertical speed near 0 and
  the acceleration small (the touchdown's impact is in the accelerometer, so the
  integrated speed stops with the vehicle). The attitude integrators are held at
  zero while landed (no windup on the ground).
* **failsafe descent**: a vertical-speed PI around the hover thrust that flies
  ``-descent_rate`` (half of it in the last 3 m of estimated height); the
  firmware caps its power at the FAILSAFE setpoint's.
* **vertical modes** (SETPOINT_V climb / height, the HOLD flag; docs/ONBOARD.md
  "Vertical control"): the same vertical-speed PI flies a climb rate, limited to
  ``climb_max`` up and ``sink_max`` down; a height setpoint is a climb rate
  ``height_kp × error`` (so a height step flies at the limits, then slows
  exponentially onto the target); HOLD is climb rate 0. On the ground the
  collective spins up from idle at ``spinup_rate`` (power per second) and the
  integrator is held, so nothing leaps off the ground; a climb ≤ 0 or a height
  at the take-off point keeps the motors idle there.

Plain float attributes, updated once per control period (500 Hz): this runs in
the lockstep simulator's inner loop.
"""

from __future__ import annotations

import math

from onboard.baro import altitude_m
from shared.messages import ARM_MAX_POWER
from shared.quaternion import Quat, Vec3

G = 9.80665
"""Standard gravity (m/s²): the accelerometer's unit."""

BIAS_TAU_S = 1.0
"""Time constant of the at-rest accelerometer bias calibration (s)."""
IDLE_POWER = ARM_MAX_POWER
"""Armed below this power (the motors idle) on the ground still counts as at rest."""
BIAS_STILL_G = 0.05
"""A disarmed sample further than this from 1 g (plus bias) is motion: no calibration."""
ACC_LPF_TAU_S = 0.1
"""Low-pass of the world vertical acceleration used by the land detector (s)."""
GROUND_LEAK_TAU_S = 0.5
"""While landed the speed/height integrators leak to 0 with this time constant (s)."""
LIFTOFF_VZ = 0.15
"""Landed -> airborne when the estimated vertical speed exceeds this (m/s, up) ..."""
LIFTOFF_BARO_M = 0.3
"""... or the barometer's height above the ground reference, low-passed
LIFTOFF_BARO_TAU_S, exceeds this (m; its noise there is ~0.015 m RMS, its drift
~0.08 m a minute) ..."""
LIFTOFF_BARO_TAU_S = 0.5
"""... (the low-pass of that barometer height, s) ..."""
LAND_THRUST_FRACTION = 0.9
"""... or the collective thrust reaches this fraction of the hover thrust: near hover
power a vehicle is never counted as landed (ArduPilot's rule: landed needs the
throttle well below hover). Touchdown needs the collective thrust below it."""
LAND_VZ = 0.3
"""... and the estimated vertical speed within ±this (m/s) ..."""
LAND_ACC = 1.0
"""... and the filtered vertical acceleration within ±this (m/s²), for land_time_s."""
IMPACT_ACC = 2.0 * G
"""An upward acceleration above this (m/s², 2 g beyond gravity) is an impact ..."""
IMPACT_WINDOW_S = 2.0
"""... after which the land detector does not need the speed estimate near 0 for this long."""
HOVER_LEARN_COS = math.cos(math.radians(10.0))
"""Hover learning only while the estimated tilt is below 10°."""
HOVER_LEARN_VZ = 1.5
"""... and the vertical speed below this (m/s): frame drag stays under 2 % of the weight."""
HOVER_LEARN_ACC = 2.0
"""... and the vertical acceleration below this (m/s²; not during a touchdown's impact),
and not while a touchdown is being confirmed (the ground carries part of the weight)."""
HOVER_MIN = 0.1
HOVER_MAX = 0.9
"""The learned hover power is kept inside these bounds."""
BARO_MIN_PA = 30000.0
BARO_MAX_PA = 110000.0
"""A barometer reading outside these (Pa; 9 km up .. below the Dead Sea) is rejected."""
BARO_STUCK_N = 25
"""The same reading this many times in a row (0.5 s at 50 Hz) is a stuck sensor (its
noise, ~8 output steps RMS at the default resolution, repeats one value 25 times in a
row with a chance of ~1e-34)."""
BARO_GATE_M = 1.0
"""In the air a barometer height further than this from the estimate is rejected (m)."""
BARO_FAIL_S = 1.0
"""Rejected readings for this long in a row: the barometer is failed (s)."""
BARO_RECOVER_S = 2.0
"""A failed barometer is used again after this long of healthy readings, disarmed (s)."""
BARO_REF_TAU_S = 1.0
"""On the ground (landed or disarmed) the barometer's reference follows it with this (s)."""
BARO_MAX_GAP_S = 0.2
"""A barometer sample later than this after the previous one corrects nothing (s)."""
DESCENT_ACC_DOWN = 3.0
DESCENT_ACC_UP = 5.0
"""The descent controller's acceleration command limits (m/s², down / up)."""
DESCENT_I_LIMIT = 3.0
"""Descent integrator limit (m/s²): covers a hover prior 15 % off."""
DESCENT_MIN_POWER = 0.1
"""Lowest power the descent commands (rotors keep turning until touchdown is confirmed)."""
FINAL_HEIGHT_M = 3.0
FINAL_RATE_FRACTION = 0.5
"""Below FINAL_HEIGHT_M of estimated height (above the take-off point) the descent
slows to this fraction of descent_rate, as ArduPilot's LAND_SPEED stage: a ground
at the take-off height is met at half the speed; a higher ground at descent_rate."""
MIN_COS_TILT = 0.7
"""Tilt compensation of the collective stops at ~45°."""


LIFT_THRUST_FRACTION = 0.8
"""Above this fraction of the hover thrust a vertical-mode spin-up counts as lifting off."""
GROUND_HEIGHT_M = 0.05
"""A height setpoint at or below this (m above the take-off point) on the ground: stay down."""


class Vertical:
    """Vertical speed/height estimate, hover learner, land detector, descent controller,
    and the vertical loop of the climb / height / HOLD setpoints.

    Parameters (set by ATTITUDE_CTRL's ``params_changed``): ``descent_rate``,
    ``hover_prior``, ``hover_tau_s``, ``vz_kp``, ``vz_ki``, ``land_time_s``,
    ``climb_max``, ``sink_max``, ``height_kp``, ``spinup_rate``, ``baro_tau_s``.
    """

    def __init__(self) -> None:
        self.descent_rate = 1.0
        self.hover_prior = 0.5
        self.hover_tau_s = 2.0
        self.vz_kp = 2.0
        self.vz_ki = 1.0
        self.land_time_s = 0.5
        self.climb_max = 1.5
        self.sink_max = 1.0
        self.height_kp = 0.8
        self.spinup_rate = 0.5
        self.baro_tau_s = 3.0
        self._bk = (0.0, 0.0, 0.0)
        self.reset()
        self.params_changed()

    def reset(self) -> None:
        """Fresh boot (RESET): no calibration, nothing learned; parameters kept."""
        self.bias = 0.0
        """Accelerometer world-Z offset (g), calibrated at rest."""
        self._bias_n = 0
        self.vz = 0.0
        """Estimated vertical speed (m/s, up)."""
        self.height = 0.0
        """Estimated height above the take-off point (m)."""
        self.acc = 0.0
        """Vertical acceleration (m/s², low-passed ACC_LPF_TAU_S)."""
        self.airborne = False
        """The land detector: not landed (LIFTOFF_VZ, LIFTOFF_BARO_M or the thrust at
        LAND_THRUST_FRACTION of hover), until a touchdown."""
        self.moved = False
        """Airborne and seen off the ground (vertical speed above LIFTOFF_VZ or height
        above LIFTOFF_BARO_M) since the liftoff: hover learning needs it (a vehicle at
        hover power still on the ground reads 1 g whatever its thrust)."""
        self._rest = True
        self.hover = self.hover_prior
        """Hover power estimate (0..1)."""
        self.learned_s = 0.0
        """Seconds of hover learning since start/RESET."""
        self._p2 = self.hover_prior * self.hover_prior
        self._fz = 1.0
        self._land_t = 0.0
        self._impact_s = 0.0
        self._vi = 0.0
        self.cos_tilt = 1.0
        self.touchdown = False
        """Set on the step the land detector declared a touchdown (airborne -> landed)."""
        self.vz_target = 0.0
        """The vertical loop's climb rate command (m/s), last step it ran."""
        self.lifting = False
        """The vertical loop is taking off: its spin-up is past LIFT_THRUST_FRACTION of the
        hover thrust, so the vehicle may be moving although still counted as landed; the
        ground leak stops (it would eat the first part of the climb: the estimate then
        under-reads the speed for the whole flight). Power-mode flights never set it."""
        self.loop_on = False
        self._spin = 0.0
        self.lifting = False
        self.acc_corr = 0.0
        """The barometer fusion's correction of the vertical acceleration (m/s²)."""
        self.baro_ref: float | None = None
        """The barometer's height (m, ISA) of the take-off point; None until a reading."""
        self.baro_height = 0.0
        """The latest accepted barometer height above ``baro_ref`` (m)."""
        self.baro_failed = False
        """The barometer was rejected for BARO_FAIL_S: the accelerometer alone."""
        self.baro_rejected = 0
        """Readings rejected since start/RESET."""
        self._baro_t: float | None = None
        self._baro_last = math.nan
        self._baro_same = 0
        self._baro_bad_s = 0.0
        self._baro_good_s = 0.0

    def params_changed(self) -> None:
        tau = self.baro_tau_s
        if tau > 0.0:
            self._bk = (3.0 / tau, 3.0 / (tau * tau), 1.0 / (tau * tau * tau))
        else:
            self._bk = (0.0, 0.0, 0.0)  # accelerometer only
        if not self.learned_s:
            self.hover = self.hover_prior
            self._p2 = self.hover_prior * self.hover_prior
            self._fz = 1.0

    def on_arm(self) -> None:
        self.vz = 0.0
        self.height = 0.0
        self.acc = 0.0
        self.airborne = False
        self.moved = False
        self._rest = True
        self._land_t = 0.0
        self._impact_s = 0.0
        self._vi = 0.0
        h = self.hover
        self._p2 = h * h
        self._fz = 1.0
        self.loop_on = False
        self._spin = 0.0
        self.lifting = False
        self.acc_corr = 0.0

    def baro_sample(self, t: float, pressure_pa: float, armed: bool) -> bool:
        """One barometer reading (Pa) at time ``t`` (s); True when it has just failed.

        In the air (armed, and airborne or lifting off) an accepted reading corrects the
        estimate (the complementary filter); at rest (disarmed, or armed with the motors
        idle on the ground; or ``baro_tau_s`` 0) it moves ``baro_ref``; armed on the
        ground above idle the reference stays and the low-passed height above it
        (``baro_height``) is the land detector's (:meth:`update`: LIFTOFF_BARO_M), so a
        slow climb is noticed.
        """
        dtb = 0.0 if self._baro_t is None else t - self._baro_t
        self._baro_t = t
        if not 0.0 < dtb <= BARO_MAX_GAP_S:
            dtb = 0.0
        good = BARO_MIN_PA < pressure_pa < BARO_MAX_PA  # (False for a NaN)
        if pressure_pa == self._baro_last:
            self._baro_same += 1
            if self._baro_same >= BARO_STUCK_N - 1:
                good = False
        else:
            self._baro_same = 0
        self._baro_last = pressure_pa
        fusing = armed and (self.airborne or self.lifting) and self.baro_ref is not None
        e = 0.0
        alt = 0.0
        if good:
            alt = altitude_m(pressure_pa)
            if fusing:
                assert self.baro_ref is not None
                e = alt - self.baro_ref - self.height
                good = -BARO_GATE_M < e < BARO_GATE_M
        if not good:
            self.baro_rejected += 1
            self._baro_good_s = 0.0
            self._baro_bad_s += dtb
            if not self.baro_failed and self._baro_bad_s >= BARO_FAIL_S:
                self.baro_failed = True
                return True
            return False
        self._baro_bad_s = 0.0
        if self.baro_failed:
            if not armed:
                self._baro_good_s += dtb
                if self._baro_good_s >= BARO_RECOVER_S:
                    self.baro_failed = False
                    self.baro_ref = alt
            return False
        if not fusing:
            ref = self.baro_ref
            if ref is None:
                self.baro_ref = alt
                self.baro_height = 0.0
            elif self._rest or not armed or not self._bk[0]:
                k = dtb / BARO_REF_TAU_S
                self.baro_ref = ref + (alt - ref) * (k if k < 1.0 else 1.0)
                self.baro_height = 0.0
            else:  # on the ground above idle: watch for a climb
                k = dtb / LIFTOFF_BARO_TAU_S
                bh = self.baro_height
                self.baro_height = bh + (alt - ref - bh) * (k if k < 1.0 else 1.0)
            return False
        assert self.baro_ref is not None
        self.baro_height = alt - self.baro_ref
        k1, k2, k3 = self._bk
        self.height += k1 * e * dtb
        self.vz += k2 * e * dtb
        self.acc_corr += k3 * e * dtb
        return False

    def update(self, q: Quat, accel: Vec3, dt: float, armed: bool, power: float) -> None:
        """One control period: ``accel`` in g (body), ``power`` the collective flown."""
        w, x, y, z = q
        xx = x * x
        yy = y * y
        czz = 1.0 - 2.0 * (xx + yy)  # cos(tilt): body Z . world Z
        self.cos_tilt = czz
        ax, ay, az = accel
        fw = 2.0 * (x * z - w * y) * ax + 2.0 * (y * z + w * x) * ay + czz * az
        self.touchdown = False
        rest = not armed or (power < IDLE_POWER and not self.airborne)
        self._rest = rest
        if rest:
            # at rest (disarmed, or armed on the ground with the motors idle): the specific
            # force is 1 g up, so its magnitude (not fw: that would carry the attitude
            # estimate's start-up levelling error) is 1 g + the world-Z offset
            e = math.sqrt(ax * ax + ay * ay + az * az) - 1.0 - self.bias
            if -BIAS_STILL_G < e < BIAS_STILL_G:
                # the mean of the still samples, then an exponential average over BIAS_TAU_S
                self._bias_n += 1
                k = dt / BIAS_TAU_S
                k1 = 1.0 / self._bias_n
                self.bias += e * (k1 if k1 > k else k)
        if not armed:
            self.vz = 0.0
            self.height = 0.0
            self.acc = 0.0
            self.airborne = False
            return
        a = (fw - 1.0 - self.bias) * G + self.acc_corr
        vz = self.vz + a * dt
        self.height += vz * dt
        self.acc += (a - self.acc) * (dt / ACC_LPF_TAU_S)
        h = self.hover
        thrust_up = power * power >= LAND_THRUST_FRACTION * h * h
        if not self.airborne:
            if not self.lifting:
                k = dt / GROUND_LEAK_TAU_S
                vz -= vz * k
                self.height -= self.height * k
            bh = self.baro_height
            if vz > LIFTOFF_VZ or bh > LIFTOFF_BARO_M or thrust_up:
                # liftoff: moving up, or the barometer has seen a climb (the leak hides a
                # slow one from the integrated speed), or the thrust is near hover
                self.airborne = True
                self._land_t = 0.0
                if bh > LIFTOFF_BARO_M:
                    self.height = bh
                    self.moved = True
                    if not thrust_up and power * power > LIFT_THRUST_FRACTION * h * h:
                        # it climbed at this power, near the hover estimate: the hover
                        # power is at most that (else the touchdown test, below hover by
                        # it, fires in the air before hover learning has caught up)
                        self.hover = power
                        self._p2 = power * power
                        self._fz = 1.0
                elif vz > LIFTOFF_VZ:
                    self.moved = True
                self.baro_height = 0.0
            self.vz = vz
            return
        self.vz = vz
        if not self.moved and (vz > LIFTOFF_VZ or self.height > LIFTOFF_BARO_M):
            self.moved = True
        # hover learning: power²/f_z is the hover power² (thrust ∝ power²)
        acc = self.acc
        if (
            czz > HOVER_LEARN_COS
            and -HOVER_LEARN_VZ < vz < HOVER_LEARN_VZ
            and -HOVER_LEARN_ACC < acc < HOVER_LEARN_ACC
            and power > IDLE_POWER
            and not self._land_t
            and self.moved
        ):
            k = dt / self.hover_tau_s
            self._p2 += (power * power - self._p2) * k
            self._fz += (az - self.bias - self._fz) * k
            self.learned_s += dt
            if self._fz > 0.3:
                h = math.sqrt(self._p2 / self._fz)
                self.hover = HOVER_MIN if h < HOVER_MIN else (HOVER_MAX if h > HOVER_MAX else h)
        # touchdown: below hover thrust, not moving, not accelerating, for land_time_s; an
        # impact spike (a hard landing clips the accelerometer, so the integrated speed
        # does not stop with the vehicle) stands in for "not moving" for IMPACT_WINDOW_S
        if a > IMPACT_ACC:
            self._impact_s = IMPACT_WINDOW_S
        elif self._impact_s > 0.0:
            self._impact_s -= dt
        h = self.hover
        if (
            power * power < LAND_THRUST_FRACTION * h * h
            and (-LAND_VZ < vz < LAND_VZ or self._impact_s > 0.0)
            and -LAND_ACC < acc < LAND_ACC
        ):
            self._land_t += dt
            if self._land_t >= self.land_time_s:
                self.airborne = False
                self.moved = False
                self.touchdown = True
                self.vz = 0.0
                self.height = 0.0
                self._vi = 0.0
                if self.baro_ref is not None:
                    # heights are now above the touchdown point: so is the reference
                    self.baro_ref += self.baro_height
                self.baro_height = 0.0
        else:
            self._land_t = 0.0

    def start_descent(self) -> None:
        self._vi = 0.0
        self.loop_on = False

    def descent_power(self, cap: float, dt: float) -> float:
        """The collective of the failsafe descent (at most ``cap``)."""
        rate = self.descent_rate
        if self.height < FINAL_HEIGHT_M:
            rate *= FINAL_RATE_FRACTION  # the last 3 m: half the speed
        return self._vz_power(-rate, cap, dt)

    def _vz_power(self, vz_sp: float, cap: float, dt: float, hold_i: bool = False) -> float:
        """The vertical-speed PI about the hover thrust: the collective for ``vz_sp``.

        ``hold_i``: no integration while the acceleration command is at a limit in the
        direction of the error (the vertical modes; the failsafe descent integrates on, as
        measured in docs/PERFORMANCE.md).
        """
        err = vz_sp - self.vz
        vi = self._vi + self.vz_ki * err * dt
        lim = DESCENT_I_LIMIT
        vi = lim if vi > lim else (-lim if vi < -lim else vi)
        a = self.vz_kp * err + vi
        if a > DESCENT_ACC_UP:
            a = DESCENT_ACC_UP
            if hold_i and err > 0.0:
                vi = self._vi
        elif a < -DESCENT_ACC_DOWN:
            a = -DESCENT_ACC_DOWN
            if hold_i and err < 0.0:
                vi = self._vi
        c = self.cos_tilt
        if c < MIN_COS_TILT:
            c = MIN_COS_TILT
        h = self.hover
        thrust = h * h * (1.0 + a / G) / c
        p = math.sqrt(thrust) if thrust > 0.0 else 0.0
        if p < DESCENT_MIN_POWER:
            p = DESCENT_MIN_POWER
        if p >= cap:
            p = cap
            if err > 0.0:
                vi = self._vi  # at the cap: no integration upwards (anti-windup)
        self._vi = vi
        return p

    def stop_loop(self) -> None:
        """The setpoint went back to power mode: the vertical loop starts afresh next time."""
        self.loop_on = False
        self.lifting = False

    def climb_power(self, vz_sp: float, cap: float, dt: float, idle: float) -> float:
        """The collective that flies climb rate ``vz_sp`` (m/s, up), at most ``cap``.

        Airborne: the vertical-speed PI, ``vz_sp`` limited to -sink_max..climb_max. On the
        ground: ``idle`` while ``vz_sp`` <= 0 (the motors idle, nothing to descend to);
        upwards, the collective spins up from ``idle`` at ``spinup_rate`` per second with
        the integrator held (the vehicle cannot move yet) until the PI asks for less:
        the vehicle lifts off when the thrust passes its weight, never with a leap.
        """
        up = self.climb_max
        down = -self.sink_max
        vz_sp = up if vz_sp > up else (down if vz_sp < down else vz_sp)
        self.vz_target = vz_sp
        if not self.loop_on:
            self.loop_on = True
            self._vi = 0.0
            self._spin = idle
        if not self.airborne:
            self._vi = 0.0
            if vz_sp <= 0.0:
                self._spin = idle
                self.lifting = False
                return idle
            p = self._vz_power(vz_sp, cap, dt, True)
            self._vi = 0.0
            spin = self._spin + self.spinup_rate * dt
            if spin < p:
                p = spin
            self._spin = p
            h = self.hover
            self.lifting = p * p > LIFT_THRUST_FRACTION * h * h
            return p
        self._spin = idle
        self.lifting = False
        return self._vz_power(vz_sp, cap, dt, True)

    def landing_s(self, height_m: float) -> float:
        """How long the descent from ``height_m`` takes at ``descent_rate`` (half of it in
        the last FINAL_HEIGHT_M), touchdown confirmation not included."""
        rate = self.descent_rate
        if rate <= 0.0:
            return math.inf
        h = height_m if height_m > 0.0 else 0.0
        slow = h if h < FINAL_HEIGHT_M else FINAL_HEIGHT_M
        return (h - slow) / rate + slow / (rate * FINAL_RATE_FRACTION)

    def height_rate(self, height_sp: float) -> float:
        """The climb rate a height setpoint asks for (before the climb/sink limits)."""
        if not self.airborne and height_sp <= GROUND_HEIGHT_M:
            return 0.0
        return self.height_kp * (height_sp - self.height)
