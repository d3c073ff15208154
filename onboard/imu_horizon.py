"""IMU_Horizon: the seed's quaternion complementary filter (thesis section 3).

One update per IMU sample, in the conventions of :mod:`shared.quaternion`:
``q`` rotates body vectors into the world frame, world Z is up, and a body
rate ``ω`` advances ``q ← q ⊗ from_rate(ω, dt)``. docs/ESTIMATOR.md derives
every step; in short:

1. **Gyro step** (eq. 35-36): ``q_pg = normalise(q ⊗ from_rate(ω - b̂, dt))``,
   ``b̂`` the gyro bias estimate (zero when ``bias_gain`` is 0).
2. **Accelerometer correction** (eq. 37-40): the world "up" seen from the
   body, ``v_up = q_pg* ⊗ (0,0,1) ⊗ q_pg``, against the measured specific force
   ``a`` (reads +1 g along body "up" at rest). ``q_acc_diff =
   from_two_vectors(a, v_up)`` is the body-frame rotation that, applied as
   ``q_pg ⊗ q_acc_diff``, makes the estimate's "up" agree with ``a``.
3. **Weight** (eq. 43-44, whose printed ``C_cutoff² - 1`` is garbled):
   ``W_ref = acc_weight · max(0, 1 - | |a| - 1 g | / acc_cutoff)``: full
   weight at exactly 1 g, falling linearly to 0 at a deviation of
   ``acc_cutoff`` g and beyond. ``acc_weight`` is the seed's C_max, defined
   per sample at the seed's 500 Hz loop; at another sample period the weight
   applied is ``W = 1 - (1 - W_ref)^(dt / 2 ms)`` so the filter's time
   constant (about ``2 ms / acc_weight``) is the same at any rate.
4. **Blend** (eq. 45-46): ``q_diff = nlerp(identity, q_acc_diff, W)``,
   ``q = normalise(q_pg ⊗ q_diff)``.

Added to the seed (each a tunable; docs/ESTIMATOR.md has the reasons and the
search that chose the defaults):

* optionally (``acc_lpf_hz`` > 0; off by default, see docs/ESTIMATOR.md) a
  low-pass of the accelerometer whose state is turned with the body by each
  gyro step (so rotation causes no lag): the correction (steps 2-4, with ``a``
  the filtered vector) then sees gravity plus the slow part of the motion, not
  vibration;

* a limit on the correction's angular rate: ``W`` is reduced so that one
  sample never turns the estimate towards the accelerometer faster than
  ``min(max_corr_rate, corr_rate_min + corr_per_rad · |ω|)``. Small errors are
  corrected linearly as in the seed; a large apparent error moves the estimate
  only slowly. The limit is small while the body does not rotate (a multirotor
  holding a tilt accelerates, and its accelerometer then reads "level": the
  disagreement is the accelerometer's fault) and grows with the body rate
  (gyro scale-factor and misalignment errors grow with rotation), up to a cap
  that keeps centripetal disturbances during fast rotations small (Madgwick's
  filter bounds its correction rate the same way, through its normalised
  gradient step);
* gyro bias estimation, an integral of the accelerometer correction
  (``b̂ ← b̂ - bias_gain · f · s · e · dt``, ``e`` the correction's rotation
  vector, ``f`` the 1 g falloff factor, ``s`` the share of the correction the
  rate limit let through, so a limited error teaches the bias only at a bounded
  rate), learnt only while the error is below ``bias_err_max`` (a large one is
  "far off or disturbed", and would wind the integrator up) and the body rate
  is below ``bias_rate_cutoff`` (linearly less towards it), and clamped to
  ``bias_max``; the bias about world "up" is unobservable without a
  magnetometer and is left alone by construction (``e`` is perpendicular to
  ``v_up``);
* start-up fast convergence: for ``startup_s`` seconds after construction or
  :meth:`ImuHorizon.reset` the weight is ``startup_weight`` (if larger), without
  the rate limit and without bias learning, so a filter started level on a
  tilted vehicle agrees with gravity within a fraction of a second;
* an in-flight mode (:attr:`ImuHorizon.flying`, set by the firmware while armed
  with the motors producing thrust; off by default, so ``quad-sim estimate`` and
  recorded-data benches run the "at rest" filter above unchanged). In flight a
  multirotor's accelerometer measures thrust + rotor drag, not gravity: a held
  tilt accelerates the vehicle until drag balances it (time constant
  ``flight_drag_tau_s`` = m / k_drag), and until then the accelerometer reads
  "less tilted". The filter predicts that acceleration from its own tilt (world
  horizontal ``a / g = z_h - LPF_tau(z_h)``, ``z_h`` the body Z axis's horizontal
  part, from rest at take-off) and removes it from the sample; it then low-passes
  the sample (``flight_acc_lpf_hz``: motor vibration, rectified by the rate limit,
  would otherwise teach the bias a wrong value) and trusts it less
  (``flight_corr_scale`` on the weight and the rate limit, ``flight_bias_scale``
  on the bias learning, for what the drag model gets wrong);
* the **at-rest filter** (not flying, ``acc_tau_s`` > 0, the default; learnt from
  VQF, Laidig and Seel 2023, written here from the published method): on the ground
  and in hand-held logs (``quad-sim estimate``) the seed's filter above runs through
  the start-up period and until the first rest (``rest_wait_s`` at the latest); then
  ``q = q_c ⊗ q_g``, ``q_g`` the gyro integrated alone (an "almost-inertial" frame
  that drifts only with the gyro error), the specific force turned into that frame
  and low-passed there (2nd order, time constant ``acc_tau_s``: rotation causes no
  lag, linear acceleration averages out), its lag behind the frame's drift
  compensated (``acc_lead``), and ``q_c``, an inclination, corrected each sample by
  the seed's ``from_two_vectors`` step so that the filtered vector reads "up". A rest
  detector (gyro and accelerometer within ``rest_gyro_th`` / ``rest_acc_th`` RMS of
  their low-passes for ``rest_min_s``) sets :attr:`ImuHorizon.rest`; at rest the gyro
  bias follows the low-passed gyro (``rest_bias_tau_s``) and the low-pass runs with
  ``rest_tau_s``. The firmware flies the seed's filter (``flying``); the hand-over in
  either direction is continuous (docs/ESTIMATOR.md "On the ground and hand-held");
* robustness: a sample with a non-finite value or negative ``dt`` is ignored
  (the estimate is kept; :attr:`ImuHorizon.rejected` counts them); zero
  acceleration gives no correction; a vehicle upside down is corrected by a
  half turn, never a NaN.

The code is written out on plain floats (no temporaries beyond tuples) because
it runs at 500 Hz inside the pure-Python lockstep simulator.
"""

from __future__ import annotations

import math
from typing import ClassVar

from onboard.params import Tunable, set_defaults
from shared.quaternion import IDENTITY, Quat, Vec3, from_two_vectors, normalize

REF_DT_S = 0.002
"""Sample period at which ``acc_weight`` is the per-sample weight (the seed's 500 Hz)."""

REST_LPF_TAU_S = 0.5
"""Time constant of the rest detector's gyro and accelerometer low-passes."""

_TINY = 1e-12


class ImuHorizon:
    """Attitude estimator: gyro integration corrected towards the accelerometer's "up"."""

    TUNABLES: ClassVar[tuple[Tunable, ...]] = (
        Tunable(
            "acc_weight",
            0.002,
            0.0,
            1.0,
            "",
            "accelerometer weight C_max per 2 ms sample at |a| = 1 g "
            "(time constant ~ 2 ms / acc_weight)",
        ),
        Tunable(
            "acc_cutoff",
            1.0,
            0.01,
            2.0,
            "g",
            "deviation of |a| from 1 g at which the accelerometer weight reaches 0",
        ),
        Tunable(
            "acc_lpf_hz",
            0.0,
            0.0,
            1000.0,
            "Hz",
            "low-pass of the accelerometer (turned with the gyro, so no lag); 0 = off",
        ),
        Tunable(
            "corr_rate_min",
            0.01,
            0.0,
            10.0,
            "rad/s",
            "limit of the correction's angular rate while the body does not rotate",
        ),
        Tunable(
            "corr_per_rad",
            0.05,
            0.0,
            10.0,
            "",
            "the limit grows by this many rad/s per rad/s of body rate (gyro error budget)",
        ),
        Tunable(
            "max_corr_rate",
            0.1,
            0.0,
            10.0,
            "rad/s",
            "the limit never exceeds this (0: no rate limit at all)",
        ),
        Tunable(
            "bias_gain",
            0.1,
            0.0,
            10.0,
            "1/s^2",
            "gyro bias estimation gain (integral of the correction); 0 disables",
        ),
        Tunable(
            "bias_rate_cutoff",
            4.0,
            0.0,
            100.0,
            "rad/s",
            "body rate at which bias estimation stops (0: no rate gate)",
        ),
        Tunable(
            "bias_err_max",
            0.1,
            0.0,
            3.2,
            "rad",
            "bias estimation stops while the accelerometer disagrees by more than this",
        ),
        Tunable("bias_max", 0.1, 0.0, 1.0, "rad/s", "limit of each gyro bias estimate"),
        Tunable(
            "startup_s",
            1.0,
            0.0,
            60.0,
            "s",
            "fast-convergence period after start or reset (no rate limit, no bias estimation)",
        ),
        Tunable(
            "startup_weight",
            0.05,
            0.0,
            1.0,
            "",
            "accelerometer weight per 2 ms sample during the start-up period",
        ),
        Tunable(
            "flight_corr_scale",
            0.2,
            0.0,
            1.0,
            "",
            "while flying: accelerometer weight and correction-rate limit times this "
            "(1 = as on the ground)",
        ),
        Tunable(
            "flight_bias_scale",
            0.3,
            0.0,
            1.0,
            "",
            "while flying: bias_gain times this (0 = bias frozen in flight)",
        ),
        Tunable(
            "flight_drag_tau_s",
            2.0,
            0.0,
            30.0,
            "s",
            "while flying: mass / horizontal drag coefficient; the accelerometer is "
            "compensated for the acceleration a tilt causes under that drag (0 = off)",
        ),
        Tunable(
            "flight_acc_lpf_hz",
            2.0,
            0.0,
            1000.0,
            "Hz",
            "while flying: the accelerometer low-pass (as acc_lpf_hz) at this cut-off; "
            "0 = acc_lpf_hz also in flight",
        ),
        Tunable(
            "acc_tau_s",
            3.5,
            0.0,
            60.0,
            "s",
            "not flying: time constant of the accelerometer low-pass in the almost-inertial "
            "frame that the correction follows (0 = the seed's filter, as in flight)",
        ),
        Tunable(
            "rest_gyro_th",
            0.02,
            0.0,
            1.0,
            "rad/s",
            "not flying: rest = gyro within this (RMS) of its low-pass (and the low-pass "
            "within bias_max)",
        ),
        Tunable(
            "rest_acc_th",
            0.03,
            0.0,
            1.0,
            "g",
            "not flying: rest = accelerometer within this (RMS) of its low-pass",
        ),
        Tunable(
            "rest_min_s",
            1.5,
            0.0,
            60.0,
            "s",
            "not flying: both conditions held this long before the body counts as at rest",
        ),
        Tunable(
            "rest_bias_tau_s",
            1.0,
            0.0,
            600.0,
            "s",
            "not flying: at rest the gyro bias follows the low-passed gyro with this time "
            "constant (0 = no rest bias estimation)",
        ),
        Tunable(
            "acc_lead",
            1.2,
            0.0,
            10.0,
            "",
            "not flying: the low-pass's lag behind a drifting gyro frame is compensated by "
            "this times acc_tau_s times its smoothed rate (1 = a ramp's lag exactly; 0 = off)",
        ),
        Tunable(
            "lead_tau_s",
            5.0,
            0.001,
            600.0,
            "s",
            "not flying: time constant of the smoothing of that rate",
        ),
        Tunable(
            "rest_tau_s",
            1.0,
            0.0,
            60.0,
            "s",
            "not flying, at rest: the low-pass time constant instead of acc_tau_s (the "
            "accelerometer then reads gravity alone; 0 = acc_tau_s also at rest)",
        ),
        Tunable(
            "rest_wait_s",
            3.0,
            0.0,
            600.0,
            "s",
            "not flying: after start-up or landing the seed's filter runs until the first "
            "rest, or this long at the latest, then the at-rest filter takes over",
        ),
    )

    def __init__(self, q0: Quat = IDENTITY) -> None:
        self.acc_weight = 0.0
        self.acc_cutoff = 0.0
        self.acc_lpf_hz = 0.0
        self.corr_rate_min = 0.0
        self.corr_per_rad = 0.0
        self.max_corr_rate = 0.0
        self.bias_gain = 0.0
        self.bias_rate_cutoff = 0.0
        self.bias_err_max = 0.0
        self.bias_max = 0.0
        self.startup_s = 0.0
        self.startup_weight = 0.0
        self.flight_corr_scale = 1.0
        self.flight_bias_scale = 1.0
        self.flight_drag_tau_s = 0.0
        self.flight_acc_lpf_hz = 0.0
        self.acc_tau_s = 0.0
        self.rest_gyro_th = 0.0
        self.rest_acc_th = 0.0
        self.rest_min_s = 0.0
        self.rest_bias_tau_s = 0.0
        self.acc_lead = 0.0
        self.lead_tau_s = 0.0
        self.rest_tau_s = 0.0
        self.rest_wait_s = 0.0
        set_defaults(self, self.TUNABLES)
        self.rejected = 0
        """Samples ignored because a value was not finite or ``dt`` was negative."""
        self.flying = False
        """Set by the firmware while armed with the motors producing thrust: the
        accelerometer then measures thrust + rotor drag, not gravity, and is trusted
        less (``flight_corr_scale``, ``flight_bias_scale``). False (the default) is
        the full "at rest" correction: ``quad-sim estimate`` and the benches use it."""
        self._q: Quat = IDENTITY
        self._bias: Vec3 = (0.0, 0.0, 0.0)
        self._age_s = 0.0
        self._acc_f: Vec3 | None = None
        self._drag_on = False
        self._drag_ux = 0.0
        self._drag_uy = 0.0
        self._kf = 0.0
        self._kf_fc = -1.0
        self._kf_dt = -1.0
        # the almost-inertial filter (not flying, acc_tau_s > 0): docs/ESTIMATOR.md
        self._vi_on = False
        self._qg: Quat = IDENTITY
        self._qc: Quat = IDENTITY
        self._lp_v: Vec3 = (0.0, 0.0, 0.0)
        self._wait_s = 0.0
        self._lp_w: Vec3 = (0.0, 0.0, 0.0)
        self._rg: Vec3 = (0.0, 0.0, 0.0)
        self._ra: Vec3 = (0.0, 0.0, 0.0)
        self._rest_t = -1.0
        self._rest_ms = (0.0, 0.0)
        self._lp_out: Vec3 = (0.0, 0.0, 1.0)
        self.rest = False
        """Not flying: True while the rest detector finds the body at rest."""
        self.reset(q0)

    def reset(self, q: Quat = IDENTITY) -> None:
        """Restart from attitude ``q`` (normalised), zero bias, start-up period anew."""
        self._q = normalize(q)
        self._bias = (0.0, 0.0, 0.0)
        self._age_s = 0.0
        self._acc_f = None
        self._drag_on = False
        self._vi_on = False
        self._wait_s = 0.0
        self._rest_t = -1.0
        self.rest = False

    @property
    def q(self) -> Quat:
        """The attitude: a unit quaternion rotating body vectors into the world frame."""
        return self._q

    @property
    def bias(self) -> Vec3:
        """The current gyro bias estimate (rad/s, body frame)."""
        return self._bias

    def update(self, gyro: Vec3, accel: Vec3, dt: float) -> Quat:
        """Advance by one sample: body rate ``gyro`` (rad/s), specific force ``accel`` (g)."""
        bx, by, bz = self._bias
        wx = gyro[0] - bx
        wy = gyro[1] - by
        wz = gyro[2] - bz
        ax, ay, az = accel
        sqrt = math.sqrt  # (a local: called up to 5 times per sample)
        rate2 = wx * wx + wy * wy + wz * wz
        a2 = ax * ax + ay * ay + az * az
        if not (dt >= 0.0 and math.isfinite(rate2 + a2 + dt)):
            self.rejected += 1
            return self._q
        if self.flying:
            self._rest_t = -1.0  # (the rest detector starts afresh after landing)
            self._wait_s = 0.0
        elif self.acc_tau_s > 0.0 and self._age_s >= self.startup_s:
            # on the ground or hand-held: the at-rest filter, from the first rest after
            # the start-up levelling (or landing), or rest_wait_s after them at the latest
            if self._vi_on:
                return self._update_inertial(gyro, wx, wy, wz, ax, ay, az, dt, None)
            rest = self._detect_rest(gyro, ax, ay, az, dt)
            self._wait_s += dt
            if rest or self._wait_s >= self.rest_wait_s:
                return self._update_inertial(gyro, wx, wy, wz, ax, ay, az, dt, rest)
        if self._vi_on:
            self._vi_on = False
            self._wait_s = 0.0
            self._acc_f = None
        qw, qx, qy, qz = self._q

        # 1. gyro step: q_pg = q ⊗ from_rate(ω, dt)
        rate = sqrt(rate2)
        half = 0.5 * rate * dt
        if half < 1e-6:
            s = 0.5 * dt * (1.0 - half * half / 6.0)
            c = 1.0 - 0.5 * half * half
        else:
            s = math.sin(half) / rate
            c = math.cos(half)
        rx = wx * s
        ry = wy * s
        rz = wz * s
        pw = qw * c - qx * rx - qy * ry - qz * rz
        px = qw * rx + qx * c + qy * rz - qz * ry
        py = qw * ry - qx * rz + qy * c + qz * rx
        pz = qw * rz + qx * ry - qy * rx + qz * c
        # products of q_pg's components that the drag model and v_up below both use
        # (speed: computed once; the same values the expressions had written out)
        p_xx = px * px
        p_yy = py * py
        p_zz = pz * pz
        p_xz = px * pz
        p_wy = pw * py
        p_yz = py * pz
        p_wx = pw * px

        # 2./3. accelerometer correction with the 1 g weight
        age = self._age_s
        self._age_s = age + dt
        startup = age < self.startup_s
        flying = self.flying and not startup
        if flying and self.flight_drag_tau_s > 0.0 and dt > 0.0:
            # in flight the horizontal acceleration is thrust tilt minus drag: with
            # u = the tilt (body Z's world-horizontal part z_h) low-passed by
            # tau = m / k_drag, a_h / g = z_h - u. Subtract it (turned into the body
            # frame) from the specific force, leaving gravity's "up" (docs/ESTIMATOR.md)
            p_xy = px * py
            p_wz = pw * pz
            r00 = 1.0 - 2.0 * (p_yy + p_zz)
            r01 = 2.0 * (p_xy - p_wz)
            r02 = 2.0 * (p_xz + p_wy)
            r10 = 2.0 * (p_xy + p_wz)
            r11 = 1.0 - 2.0 * (p_xx + p_zz)
            r12 = 2.0 * (p_yz - p_wx)
            if self._drag_on:
                tau = self.flight_drag_tau_s
                k_u = dt / tau if dt < tau else 1.0
                ux = self._drag_ux
                uy = self._drag_uy
                ux += k_u * (r02 - ux)
                uy += k_u * (r12 - uy)
            else:  # take-off from rest: no velocity, no drag yet
                ux = uy = 0.0
                self._drag_on = True
            self._drag_ux = ux
            self._drag_uy = uy
            hx = r02 - ux
            hy = r12 - uy
            ax -= r00 * hx + r10 * hy
            ay -= r01 * hx + r11 * hy
            az -= r02 * hx + r12 * hy
            a2 = ax * ax + ay * ay + az * az
        elif self._drag_on:
            self._drag_on = False
        fc = self.acc_lpf_hz
        if flying and self.flight_acc_lpf_hz > 0.0:
            fc = self.flight_acc_lpf_hz
        if fc > 0.0:
            # low-pass the specific force in the body frame, turning the filtered vector
            # with the body (by the gyro step's inverse, u_b' = r* u_b r) so that
            # rotation causes no lag
            af = self._acc_f
            if af is None:
                fx, fy, fz = ax, ay, az
            else:
                fx, fy, fz = af
                # t = 2 (v × r_vec); u' = u + c t - r_vec × t   (rotation by r*)
                tx = 2.0 * (fy * rz - fz * ry)
                ty = 2.0 * (fz * rx - fx * rz)
                tz = 2.0 * (fx * ry - fy * rx)
                fx += c * tx - (ry * tz - rz * ty)
                fy += c * ty - (rz * tx - rx * tz)
                fz += c * tz - (rx * ty - ry * tx)
                if fc != self._kf_fc or dt != self._kf_dt:
                    self._kf_fc = fc
                    self._kf_dt = dt
                    self._kf = 1.0 - math.exp(-2.0 * math.pi * fc * dt)
                k_f = self._kf
                fx += k_f * (ax - fx)
                fy += k_f * (ay - fy)
                fz += k_f * (az - fz)
            self._acc_f = (fx, fy, fz)
            ax, ay, az = fx, fy, fz
            a2 = ax * ax + ay * ay + az * az
        else:
            self._acc_f = None  # switched on again later (SET_CONFIG): start afresh
        anorm = sqrt(a2)
        cutoff = self.acc_cutoff
        falloff = 1.0 - abs(anorm - 1.0) / cutoff if cutoff > 0.0 else 0.0
        c_max = self.acc_weight
        if startup:
            sw = self.startup_weight
            if sw > c_max:  # = max(acc_weight, startup_weight)
                c_max = sw
        fscale = self.flight_corr_scale if flying else 1.0
        w_ref = c_max * falloff * fscale
        if w_ref > 0.0 and anorm > _TINY and dt > 0.0:
            e_dt = dt / REF_DT_S
            if w_ref >= 1.0:
                weight = 1.0
            elif e_dt == 1.0:  # at the reference rate x ** 1.0 is x: skip pow()
                weight = 1.0 - (1.0 - w_ref)
            else:
                weight = 1.0 - (1.0 - w_ref) ** e_dt
            # v_up = q_pg* ⊗ (0,0,1) ⊗ q_pg: third row of the rotation matrix (not
            # yet normalised: use |p|² for the unit-length quaternion's 1)
            n2 = pw * pw + p_xx + p_yy + p_zz
            vx = 2.0 * (p_xz - p_wy)
            vy = 2.0 * (p_yz + p_wx)
            vz = n2 - 2.0 * (p_xx + p_yy)
            vnorm = n2
            # q_acc_diff = from_two_vectors(a, v_up): w = |a||v| + a·v, xyz = a × v
            dw = anorm * vnorm + ax * vx + ay * vy + az * vz
            dx = ay * vz - az * vy
            dy = az * vx - ax * vz
            dz = ax * vy - ay * vx
            dn = sqrt(dw * dw + dx * dx + dy * dy + dz * dz)
            if dw < 1e-9 * anorm * vnorm or dn < _TINY:
                # upside down (a opposite to v_up): a half turn about a horizontal axis
                dw, dx, dy, dz = from_two_vectors((ax, ay, az), (vx, vy, vz))
            else:
                dw /= dn
                dx /= dn
                dy /= dn
                dz /= dn
            # rate limit: nlerp turns by about W · 2|xyz| (= W · 2 sin(θ/2))
            ang = 2.0 * sqrt(dx * dx + dy * dy + dz * dz)
            share = 1.0
            mcr = self.max_corr_rate
            if mcr > 0.0 and not startup:
                lim_r = self.corr_rate_min + self.corr_per_rad * rate
                mcr = (lim_r if lim_r < mcr else mcr) * fscale  # min(mcr, lim_r)
                if weight * ang > mcr * dt:
                    share = mcr * dt / (weight * ang)
                    weight *= share
            # gyro bias: integrate the correction's rotation vector (≈ 2·xyz) times the
            # share the rate limit let through, only while the error is small: a large
            # one means "far off or disturbed", and would wind the integrator up
            kb = self.bias_gain * self.flight_bias_scale if flying else self.bias_gain
            brc = self.bias_rate_cutoff
            if brc > 0.0:
                gate = 1.0 - rate / brc
                kb *= gate if gate > 0.0 else 0.0  # max(0.0, gate)
            if kb > 0.0 and ang < self.bias_err_max and not startup:
                k = 2.0 * kb * falloff * share * dt
                lim = self.bias_max
                # min(lim, max(-lim, b)) as branches (the builtins' call costs more; the
                # same result, ties and NaN included: the first argument wins unless the
                # second is strictly beyond it)
                nlim = -lim
                bx -= k * dx
                bx = bx if bx > nlim else nlim
                bx = bx if bx < lim else lim
                by -= k * dy
                by = by if by > nlim else nlim
                by = by if by < lim else lim
                bz -= k * dz
                bz = bz if bz > nlim else nlim
                bz = bz if bz < lim else lim
                self._bias = (bx, by, bz)
            # 4. q_diff = nlerp(identity, q_acc_diff, W) (dw >= 0: already the short way)
            ew = 1.0 - weight + weight * dw
            ex = weight * dx
            ey = weight * dy
            ez = weight * dz
            pw, px, py, pz = (
                pw * ew - px * ex - py * ey - pz * ez,
                pw * ex + px * ew + py * ez - pz * ey,
                pw * ey - px * ez + py * ew + pz * ex,
                pw * ez + px * ey - py * ex + pz * ew,
            )
        n = sqrt(pw * pw + px * px + py * py + pz * pz)
        if not (n > _TINY and math.isfinite(n)):
            self.rejected += 1
            return self._q
        q = (pw / n, px / n, py / n, pz / n)
        self._q = q
        return q

    def _update_inertial(
        self,
        gyro: Vec3,
        wx: float,
        wy: float,
        wz: float,
        ax: float,
        ay: float,
        az: float,
        dt: float,
        rest: bool | None,
    ) -> Quat:
        """The at-rest filter (docs/ESTIMATOR.md "On the ground and hand-held").

        ``q = q_c ⊗ q_g``: ``q_g`` integrates the bias-corrected gyro alone (the
        "almost-inertial" frame I, which drifts only with the gyro error), the
        specific force turned into I is low-passed there (2nd-order Butterworth,
        time constant ``acc_tau_s``: rotation causes no lag, linear acceleration
        averages out), and ``q_c``, a pure inclination, is corrected each sample by
        the seed's ``from_two_vectors`` step so that the filtered vector reads "up".
        """
        sqrt = math.sqrt
        if not self._vi_on:
            # entering (at the first rest after start-up or landing): I = the current
            # estimate's frame, the low-pass settled at "up" (continuous)
            self._vi_on = True
            self._qg = self._q
            self._qc = IDENTITY
            self._lp_out = (0.0, 0.0, 1.0)
            self._lp_v = (0.0, 0.0, 0.0)
            self._lp_w = (0.0, 0.0, 0.0)
        self._age_s += dt
        qw, qx, qy, qz = self._qg
        # 1. gyro step in I (as the seed's)
        rate2 = wx * wx + wy * wy + wz * wz
        rate = sqrt(rate2)
        half = 0.5 * rate * dt
        if half < 1e-6:
            s = 0.5 * dt * (1.0 - half * half / 6.0)
            c = 1.0 - 0.5 * half * half
        else:
            s = math.sin(half) / rate
            c = math.cos(half)
        rx = wx * s
        ry = wy * s
        rz = wz * s
        pw = qw * c - qx * rx - qy * ry - qz * rz
        px = qw * rx + qx * c + qy * rz - qz * ry
        py = qw * ry - qx * rz + qy * c + qz * rx
        pz = qw * rz + qx * ry - qy * rx + qz * c
        n = sqrt(pw * pw + px * px + py * py + pz * pz)
        pw /= n
        px /= n
        py /= n
        pz /= n
        self._qg = (pw, px, py, pz)
        # 2. the specific force in I: a_I = q_g ⊗ a ⊗ q_g*
        tx = 2.0 * (py * az - pz * ay)
        ty = 2.0 * (pz * ax - px * az)
        tz = 2.0 * (px * ay - py * ax)
        ix = ax + pw * tx + py * tz - pz * ty
        iy = ay + pw * ty + pz * tx - px * tz
        iz = az + pw * tz + px * ty - py * tx
        # 3. low-pass in I, a 2nd-order low-pass written as a damped spring (states:
        #    output y and its rate v; Butterworth damping 1/√2, cut-off √2 / (2π τ)):
        #    y'' = 2 (x - y) / τ² - 2 y' / τ
        tau = self.acc_tau_s
        lead = self.acc_lead
        if self.rest and 0.0 < self.rest_tau_s < tau:
            # at rest the accelerometer reads gravity alone: follow it faster. No lead
            # then: its smoothed rate would remember the drift of a bias not yet learnt
            # and overshoot after it
            tau = self.rest_tau_s
            lead = 0.0
            self._lp_w = (0.0, 0.0, 0.0)
        if dt > 0.0:
            lx, ly, lz = self._lp_out
            vx, vy, vz = self._lp_v
            k_v = 2.0 * dt / tau
            k_x = k_v / tau
            if k_v > 0.5:  # (τ below a few samples: first order, stable)
                k_v = 0.5
                k_x = 0.0
                lx += 0.5 * (ix - lx)
                ly += 0.5 * (iy - ly)
                lz += 0.5 * (iz - lz)
            vx += k_x * (ix - lx) - k_v * vx
            vy += k_x * (iy - ly) - k_v * vy
            vz += k_x * (iz - lz) - k_v * vz
            lx += vx * dt
            ly += vy * dt
            lz += vz * dt
            self._lp_v = (vx, vy, vz)
            self._lp_out = (lx, ly, lz)
            lead *= tau
            if lead > 0.0:
                tv = self.lead_tau_s
                k_w = dt / tv if dt < tv else 1.0
                wx_, wy_, wz_ = self._lp_w
                wx_ += k_w * (vx - wx_)
                wy_ += k_w * (vy - wy_)
                wz_ += k_w * (vz - wz_)
                self._lp_w = (wx_, wy_, wz_)
                lx += lead * wx_
                ly += lead * wy_
                lz += lead * wz_
        else:
            return self._q
        # 4. correction of q_c: its "up" from the filtered vector, a_E = q_c ⊗ a_lp ⊗ q_c*
        cw, cx, cy, cz = self._qc
        tx = 2.0 * (cy * lz - cz * ly)
        ty = 2.0 * (cz * lx - cx * lz)
        tz = 2.0 * (cx * ly - cy * lx)
        ex = lx + cw * tx + cy * tz - cz * ty
        ey = ly + cw * ty + cz * tx - cx * tz
        ez = lz + cw * tz + cx * ty - cy * tx
        en = sqrt(ex * ex + ey * ey + ez * ez)
        if en > _TINY:
            ex /= en
            ey /= en
            ez /= en
            # from_two_vectors(a_E, up): w = 1 + e_z, xyz = e × up = (e_y, -e_x, 0)
            dw = 1.0 + ez
            if dw > 1e-9:
                dn = sqrt(dw + dw)
                dw /= dn
                dx = ey / dn
                dy = -ex / dn
            else:  # upside down: a half turn about world X
                dw, dx, dy = 0.0, 1.0, 0.0
            # q_c ← d ⊗ q_c (d has no z part)
            cw, cx, cy, cz = (
                dw * cw - dx * cx - dy * cy,
                dw * cx + dx * cw + dy * cz,
                dw * cy - dx * cz + dy * cw,
                dw * cz + dx * cy - dy * cx,
            )
            n = sqrt(cw * cw + cx * cx + cy * cy + cz * cz)
            cw /= n
            cx /= n
            cy /= n
            cz /= n
            self._qc = (cw, cx, cy, cz)
        else:
            dx = dy = 0.0
        # 5. output q = q_c ⊗ q_g
        qw = cw * pw - cx * px - cy * py - cz * pz
        qx = cw * px + cx * pw + cy * pz - cz * py
        qy = cw * py - cx * pz + cy * pw + cz * px
        qz = cw * pz + cx * py - cy * px + cz * pw
        q = (qw, qx, qy, qz)
        self._q = q
        # 6. at rest, the gyro bias from the low-passed gyro; in motion the bias is held
        if rest is None:
            rest = self._detect_rest(gyro, ax, ay, az, dt)
        if rest:
            # (within bias_max: |rg| < bias_max is part of the rest condition)
            tb = self.rest_bias_tau_s
            if tb > 0.0:
                rgx, rgy, rgz = self._rg
                bx, by, bz = self._bias
                k_b = dt / tb if dt < tb else 1.0
                self._bias = (bx + k_b * (rgx - bx), by + k_b * (rgy - by), bz + k_b * (rgz - bz))
        return q

    def _detect_rest(self, gyro: Vec3, ax: float, ay: float, az: float, dt: float) -> bool:
        """Rest detection (not flying): the gyro and the accelerometer close to their
        low-passes (RMS, ``rest_gyro_th``, ``rest_acc_th``), the low-passed gyro within
        ``bias_max``, for ``rest_min_s``; sets and returns :attr:`rest`."""
        gx, gy, gz = gyro
        k_r = dt / REST_LPF_TAU_S if dt < REST_LPF_TAU_S else 1.0
        rgx, rgy, rgz = self._rg
        rax, ray, raz = self._ra
        if self._rest_t < 0.0:
            rgx, rgy, rgz = gx, gy, gz
            rax, ray, raz = ax, ay, az
            self._rest_t = 0.0
            self._rest_ms = (0.0, 0.0)
        else:
            rgx += k_r * (gx - rgx)
            rgy += k_r * (gy - rgy)
            rgz += k_r * (gz - rgz)
            rax += k_r * (ax - rax)
            ray += k_r * (ay - ray)
            raz += k_r * (az - raz)
        self._rg = (rgx, rgy, rgz)
        self._ra = (rax, ray, raz)
        th_g = self.rest_gyro_th
        th_a = self.rest_acc_th
        lim = self.bias_max
        dgx = gx - rgx
        dgy = gy - rgy
        dgz = gz - rgz
        dax = ax - rax
        day = ay - ray
        daz = az - raz
        # mean squares of the deviations (the same low-pass): one noisy sample does not
        # end a rest, a movement does within a few samples
        ms_g, ms_a = self._rest_ms
        ms_g += k_r * (dgx * dgx + dgy * dgy + dgz * dgz - ms_g)
        ms_a += k_r * (dax * dax + day * day + daz * daz - ms_a)
        self._rest_ms = (ms_g, ms_a)
        if (
            ms_g < th_g * th_g
            and ms_a < th_a * th_a
            and rgx * rgx + rgy * rgy + rgz * rgz < lim * lim
        ):
            self._rest_t += dt
        else:
            self._rest_t = 0.0
        rest = self._rest_t >= self.rest_min_s
        self.rest = rest
        return rest
