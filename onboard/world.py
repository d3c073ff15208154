"""The world quad-sim flies in: a 6-DOF quadcopter plant, an MPU6050 and a barometer model.

Frames (the conventions of :mod:`shared.quaternion`): world Z up, gravity along
-Z; the attitude ``q`` rotates body vectors into the world frame; body X points
along the arm to motor 1, body Y along the arm to motor 2, body Z up through
the rotor discs. Motors 1 (+X) and 4 (-X) turn counter-clockwise seen from
above, motors 2 (+Y) and 3 (-Y) clockwise (the thesis; docs/ONBOARD.md "Frames and geometry").

Plant, per step ``dt`` (semi-implicit Euler; docs/ONBOARD.md):

* rotor speed: first-order lag ``Ω += (Ω_cmd - Ω)(1 - e^(-dt/τ))`` with the
  ESC map ``Ω_cmd = omega_max * command`` (linear, seed section 4.2);
* thrust ``T_i = k_t Ω_i²`` along body +Z only; torques from differential
  thrust about the arms, ``τx = L (T2 - T3)``, ``τy = L (T4 - T1)``, and rotor
  drag ``τz = (k_q/k_t) (T2 + T3 - T1 - T4)`` (a CW rotor pushes the frame
  CCW, i.e. +Z); rotational air drag; Euler's equations with the gyroscopic
  term ``ω × Iω``;
* translation: ``m a = q (0, 0, ΣT) - c_d v - k_r v_⊥ - m g ẑ``, with ``v_⊥``
  the velocity in the rotor plane (rotor drag / blade flapping, the force that
  lets an accelerometer see tilt in flight; Martin & Salaün 2010);
* ground at z = 0: a perfectly inelastic, no-slip plane. A vehicle on it stays
  put (level, at rest) until the vertical thrust exceeds its weight; a vehicle
  that reaches it stops there (touch-down speed is recorded), so nothing falls
  forever and nothing bounces. The stop itself takes ``contact_s`` (landing gear
  compliance) as far as the accelerometer is concerned: it reads the
  deceleration ``v / contact_s`` for that long (the impact spike a land detector
  sees, and what stops an integrated vertical speed with the vehicle).

MPU6050 model (InvenSense PS-MPU-6000A), per plant step (the chip's internal
1 kHz): true body rate / specific force, plus a per-run bias (optionally
drifting linearly, ``gyro_drift_dps_per_min``, off by default), white noise of the
datasheet density (σ = ρ·sqrt(fs/2)), motor vibration (per rotor a sinusoid at
its rotation frequency, amplitude ∝ Ω²), clipping at the full-scale range, then
a first-order low-pass standing in for the DLPF; the firmware reads the latest
sample, quantised to ``adc_bits``.

Barometer (:mod:`onboard.baro`): sampled at its own output rate from the true height,
after the plant steps that reach its sample time; ``baro_seq`` counts its samples.

Written on plain float locals: this is the inner loop of the lockstep
simulator and must run much faster than real time in pure Python.
"""

from __future__ import annotations

import math
import random
from typing import Any

from onboard.baro import Barometer, fork_rng
from onboard.config import BaroConfig, PlantConfig, SensorConfig
from shared.quaternion import Quat, Vec3

Motors = tuple[float, float, float, float]

_DEG = math.pi / 180.0
_ROUND_MAGIC = 6755399441055744.0
"""1.5 * 2**52: ``(v + M) - M`` is ``float(round(v))`` for finite ``|v| < 2**51``."""

NOISE_TABLE_BITS = 16
"""Standard normal deviates are drawn from a table of 2**16 (speed: a table read is
~6x cheaper than ``random.gauss``); each World starts at a random place in it and
jumps to a new random place, from its own seeded generator, after every pass."""
_NOISE_TABLE: list[float] = []


def _noise_table() -> list[float]:
    if not _NOISE_TABLE:
        r = random.Random(0x5EED)
        _NOISE_TABLE.extend(r.gauss(0.0, 1.0) for _ in range(1 << NOISE_TABLE_BITS))
    return _NOISE_TABLE


class World:
    """Plant + MPU6050 model (+ barometer). ``advance(commands, n)`` then ``read_imu()``."""

    def __init__(
        self,
        plant: PlantConfig,
        sensor: SensorConfig,
        dt: float,
        rng: random.Random,
        baro: BaroConfig | None = None,
    ) -> None:
        self.plant = plant
        self.sensor = sensor
        self.dt = dt
        self.rng = rng
        self.t = 0.0
        # --- state (world position/velocity, attitude, body rate, rotor speeds)
        self.pos: Vec3 = (0.0, 0.0, 0.0)
        self.vel: Vec3 = (0.0, 0.0, 0.0)
        h = math.radians(plant.start_heading_deg) * 0.5
        self.q: Quat = (math.cos(h), 0.0, 0.0, math.sin(h))
        self.omega: Vec3 = (0.0, 0.0, 0.0)
        self.rotors: Motors = (0.0, 0.0, 0.0, 0.0)
        self.on_ground = True
        self.touchdown_speed = 0.0
        """Vertical speed (m/s) of the last arrival on the ground."""
        self.touchdown_peak = 0.0
        """The fastest arrival on the ground so far (m/s; reset it to watch a landing)."""
        self._contact_s = plant.contact_s
        self._contact_n = max(1, round(plant.contact_s / dt))
        self._impact_n = 0
        """Plant steps of the touchdown's deceleration still to come (seen by the sensor)."""
        self._impact_a = 0.0
        self.spec_force: Vec3 = (0.0, 0.0, 1.0)
        """True specific force in the body frame (g), last step."""
        self._phase = [rng.uniform(0.0, 2.0 * math.pi) for _ in range(4)]
        # --- sensor state
        gb = sensor.gyro_bias_dps * _DEG
        ab = sensor.accel_bias_mg * 1e-3
        self.gyro_bias: Vec3 = (rng.gauss(0.0, gb), rng.gauss(0.0, gb), rng.gauss(0.0, gb))
        self.accel_bias: Vec3 = (rng.gauss(0.0, ab), rng.gauss(0.0, ab), rng.gauss(0.0, ab))
        self._gf = list(self.gyro_bias)
        self._af = [self.accel_bias[0], self.accel_bias[1], 1.0 + self.accel_bias[2]]
        fs = 1.0 / dt
        self._gyro_sigma = sensor.gyro_noise_dps_rthz * _DEG * math.sqrt(fs / 2.0)
        self._accel_sigma = sensor.accel_noise_ug_rthz * 1e-6 * math.sqrt(fs / 2.0)
        fc = sensor.dlpf_hz
        self._lpf = 1.0 - math.exp(-2.0 * math.pi * fc * dt) if fc > 0.0 else 1.0
        self._gyro_range = sensor.gyro_range_dps * _DEG
        self._accel_range = sensor.accel_range_g
        if sensor.adc_bits > 0:
            self._gyro_lsb = self._gyro_range / (1 << (sensor.adc_bits - 1))
            self._accel_lsb = self._accel_range / (1 << (sensor.adc_bits - 1))
        else:
            self._gyro_lsb = 0.0
            self._accel_lsb = 0.0
        self._motor_a = 1.0 - math.exp(-dt / plant.motor_tau_s)
        self._noise = _noise_table()
        self.imu_sample: tuple[Vec3, Vec3] = ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
        """The latest MPU6050 output (quantised), updated by :meth:`advance`."""
        self._ni = rng.randrange(len(self._noise))
        self.gyro_drift: Vec3 = (0.0, 0.0, 0.0)
        """Drift of the gyro's zero-rate offset (rad/s per s, per axis), 0 by default."""
        dr = sensor.gyro_drift_dps_per_min * _DEG / 60.0
        if dr > 0.0:  # drawn only when on, so runs without drift keep their random sequence
            self.gyro_drift = (
                dr if rng.random() < 0.5 else -dr,
                dr if rng.random() < 0.5 else -dr,
                dr if rng.random() < 0.5 else -dr,
            )
        self._consts = self._loop_constants()
        # the barometer last: its generator is forked from rng's state, drawing nothing
        self.baro: Barometer | None = None
        """The barometer model (None: the vehicle has none)."""
        self.baro_seq = 0
        """Barometer samples so far (a new one when it changes)."""
        self._baro_due = math.inf
        """The time of the next sample, less a nanosecond (self.t accumulates rounding)."""
        if baro is not None and baro.rate_hz > 0.0:
            self.baro = Barometer(baro, fork_rng(rng))
            self.baro.sample(0.0, 0.0)
            self._baro_due = self.baro.period_s - 1e-9

    def _loop_constants(self) -> tuple[Any, ...]:
        """The constants of :meth:`advance`'s loop, computed once (the configs are frozen).

        Speed: :meth:`advance` runs 500 times per simulated second; unpacking one tuple
        costs less than ~30 attribute reads of the pydantic configs and the divisions.
        Each value is computed with the same operations, in the same order, as the
        loop used to compute it inline, so the simulated numbers are bit-identical
        (``0.2 * gvib * vzz`` evaluates ``(0.2 * gvib) * vzz`` either way).
        """
        p = self.plant
        s = self.sensor
        dt = self.dt
        m = p.mass_kg
        g = p.gravity
        ixx, iyy, izz = p.ixx, p.iyy, p.izz
        om = p.omega_max_rad_s
        inv_om2 = 1.0 / (om * om)
        gvib = s.vib_gyro_dps * _DEG * inv_om2
        return (
            dt,
            m * g,
            g,
            p.k_t,
            p.k_q_over_k_t,
            p.arm_m,
            izz - iyy,
            ixx - izz,
            iyy - ixx,
            dt / ixx,
            dt / iyy,
            dt / izz,
            p.angular_drag,
            om,
            self._motor_a,
            self._gyro_sigma,
            self._accel_sigma,
            gvib,
            0.2 * gvib,
            s.vib_accel_g * inv_om2,
            self._gyro_range,
            -self._gyro_range,
            self._accel_range,
            -self._accel_range,
            self._lpf,
            2.0 / g,
            1.0 / m,
            p.linear_drag / m,
            p.rotor_drag / m,
            0.5 * dt,
            self._noise,
            len(self._noise) - 6,
            self.rng,
        )

    # ------------------------------------------------------------------ plant

    def hover_command(self) -> float:
        return self.plant.hover_command

    def advance(self, commands: Motors, n: int) -> None:
        """Integrate ``n`` steps with the motor ``commands`` (0..1) held constant."""
        # every constant of the loop in one tuple unpack (see _loop_constants)
        (
            dt,
            mg,
            g,
            kt,
            kq,
            arm,
            gxx,
            gyy,
            gzz,
            dxx,
            dyy,
            dzz,
            ad,
            om,
            ma,
            gsig,
            asig,
            gvib,
            gvib_z,
            avib,
            grange,
            ngrange,
            arange,
            narange,
            lpf,
            inv_g2,
            inv_m,
            cdm,
            rdm,
            hdt,
            tab,
            ntab,
            rng,
        ) = self._consts
        c1, c2, c3, c4 = commands
        c1 = (1.0 if c1 > 1.0 else (c1 if c1 > 0.0 else 0.0)) * om
        c2 = (1.0 if c2 > 1.0 else (c2 if c2 > 0.0 else 0.0)) * om
        c3 = (1.0 if c3 > 1.0 else (c3 if c3 > 0.0 else 0.0)) * om
        c4 = (1.0 if c4 > 1.0 else (c4 if c4 > 0.0 else 0.0)) * om
        r1, r2, r3, r4 = self.rotors
        px, py, pz = self.pos
        vx, vy, vz = self.vel
        qw, qx, qy, qz = self.q
        wx, wy, wz = self.omega
        on_ground = self.on_ground
        imp_n = self._impact_n
        imp_a = self._impact_a
        contact_s = self._contact_s
        contact_n = self._contact_n
        ph = self._phase
        f1, f2, f3, f4 = ph
        ni = self._ni
        gbx, gby, gbz = self.gyro_bias
        abx, aby, abz = self.accel_bias
        gf = self._gf
        af = self._af
        gfx, gfy, gfz = gf
        afx, afy, afz = af
        fbx = fby = 0.0
        fbz = 1.0
        cos = math.cos
        sin = math.sin
        sqrt = math.sqrt
        # products of q's components: the specific-force block below computes them for
        # the step's final q, which is the next step's starting q, so the body Z axis
        # at the top of the loop reuses them (the same products and sums as before)
        xx = qx * qx
        yy = qy * qy
        xz = qx * qz
        yz = qy * qz
        wxq = qw * qx
        wyq = qw * qy
        for _ in range(n):
            # rotors (first-order lag) and forces
            r1 += (c1 - r1) * ma
            r2 += (c2 - r2) * ma
            r3 += (c3 - r3) * ma
            r4 += (c4 - r4) * ma
            s1 = r1 * r1
            s2 = r2 * r2
            s3 = r3 * r3
            s4 = r4 * r4
            t1 = kt * s1
            t2 = kt * s2
            t3 = kt * s3
            t4 = kt * s4
            thrust = t1 + t2 + t3 + t4
            tx = arm * (t2 - t3) - ad * wx
            ty = arm * (t4 - t1) - ad * wy
            tz = kq * (t2 + t3 - t1 - t4) - ad * wz
            # body Z axis in the world frame
            zx = 2.0 * (xz + wyq)
            zy = 2.0 * (yz - wxq)
            zz = 1.0 - 2.0 * (xx + yy)
            if on_ground:
                if thrust * zz > mg:
                    on_ground = False
                else:
                    ax = ay = az = 0.0
            if not on_ground:
                # rotation: Euler's equations, then q <- q ⊗ exp(ω dt / 2)
                wx += (tx - gxx * wy * wz) * dxx
                wy += (ty - gyy * wz * wx) * dyy
                wz += (tz - gzz * wx * wy) * dzz
                hx = wx * hdt
                hy = wy * hdt
                hz = wz * hdt
                nw = qw - qx * hx - qy * hy - qz * hz
                nx = qx + qw * hx + qy * hz - qz * hy
                ny = qy + qw * hy - qx * hz + qz * hx
                nz = qz + qw * hz + qx * hy - qy * hx
                inv = 1.0 / sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
                qw = nw * inv
                qx = nx * inv
                qy = ny * inv
                qz = nz * inv
                # translation
                tm = thrust * inv_m
                # rotor drag: -k_r times the velocity component in the rotor plane
                vn = vx * zx + vy * zy + vz * zz
                ax = tm * zx - cdm * vx - rdm * (vx - vn * zx)
                ay = tm * zy - cdm * vy - rdm * (vy - vn * zy)
                az = tm * zz - cdm * vz - rdm * (vz - vn * zz) - g
                vx += ax * dt
                vy += ay * dt
                vz += az * dt
                px += vx * dt
                py += vy * dt
                pz += vz * dt
                if pz <= 0.0:
                    # touch down: inelastic, no slip; the ground levels the frame
                    self.touchdown_speed = -vz
                    if -vz > self.touchdown_peak:
                        self.touchdown_peak = -vz
                    # (a deceleration still being delivered is added to: a hop)
                    imp_a = (imp_a * imp_n * dt - vz) / contact_s
                    imp_n = contact_n
                    pz = 0.0
                    vx = vy = vz = 0.0
                    wx = wy = wz = 0.0
                    ax = ay = az = 0.0
                    hn = sqrt(qw * qw + qz * qz)
                    if hn > 1e-9:
                        qw, qx, qy, qz = qw / hn, 0.0, 0.0, qz / hn
                    else:
                        qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
                    on_ground = True
            if imp_n:  # the touchdown's deceleration, spread over the contact time
                az += imp_a
                imp_n -= 1
            # specific force (a - g) in the body frame, in g: R^T u, R the matrix of q
            ux = ax * inv_g2
            uy = ay * inv_g2
            uz = az * inv_g2 + 2.0
            xx = qx * qx
            yy = qy * qy
            zq = qz * qz
            xy = qx * qy
            xz = qx * qz
            yz = qy * qz
            wxq = qw * qx
            wyq = qw * qy
            wzq = qw * qz
            fbx = (0.5 - yy - zq) * ux + (xy + wzq) * uy + (xz - wyq) * uz
            fby = (xy - wzq) * ux + (0.5 - xx - zq) * uy + (yz + wxq) * uz
            fbz = (xz + wyq) * ux + (yz - wxq) * uy + (0.5 - xx - yy) * uz
            # MPU6050: vibration from each rotor (1,4 CCW: +; 2,3 CW: -)
            f1 += r1 * dt
            f2 += r2 * dt
            f3 += r3 * dt
            f4 += r4 * dt
            k1c = s1 * cos(f1)
            k1s = s1 * sin(f1)
            k2c = s2 * cos(f2)
            k2s = s2 * sin(f2)
            k3c = s3 * cos(f3)
            k3s = s3 * sin(f3)
            k4c = s4 * cos(f4)
            k4s = s4 * sin(f4)
            vcx = k1c + k2c + k3c + k4c
            vsy = k1s - k2s - k3s + k4s
            vzz = k1s + k2c - k3s - k4c
            if ni >= ntab:
                ni = rng.randrange(ntab)
            gx = wx + gbx + gsig * tab[ni] + gvib * vsy
            gy = wy + gby + gsig * tab[ni + 1] + gvib * vcx
            gz = wz + gbz + gsig * tab[ni + 2] + gvib_z * vzz
            ax_ = fbx + abx + asig * tab[ni + 3] + avib * vcx
            ay_ = fby + aby + asig * tab[ni + 4] + avib * vsy
            az_ = fbz + abz + asig * tab[ni + 5] + avib * vzz
            ni += 6
            # clip at full scale, then the low-pass (DLPF)
            # (ngrange = -grange, precomputed: a negation allocates a float every time)
            gx = grange if gx > grange else (ngrange if gx < ngrange else gx)
            gy = grange if gy > grange else (ngrange if gy < ngrange else gy)
            gz = grange if gz > grange else (ngrange if gz < ngrange else gz)
            ax_ = arange if ax_ > arange else (narange if ax_ < narange else ax_)
            ay_ = arange if ay_ > arange else (narange if ay_ < narange else ay_)
            az_ = arange if az_ > arange else (narange if az_ < narange else az_)
            gfx += (gx - gfx) * lpf
            gfy += (gy - gfy) * lpf
            gfz += (gz - gfz) * lpf
            afx += (ax_ - afx) * lpf
            afy += (ay_ - afy) * lpf
            afz += (az_ - afz) * lpf
        two_pi = 2.0 * math.pi
        ph[0] = f1 % two_pi
        ph[1] = f2 % two_pi
        ph[2] = f3 % two_pi
        ph[3] = f4 % two_pi
        self._ni = ni
        gf[0], gf[1], gf[2] = gfx, gfy, gfz
        af[0], af[1], af[2] = afx, afy, afz
        gl = self._gyro_lsb
        if gl > 0.0:
            al = self._accel_lsb
            # quantise: round(v / lsb) * lsb, with round() done by adding and subtracting
            # 1.5 * 2**52 (IEEE round-half-even to an integer for |v| < 2**51; here
            # |v| <= 2**15): the same numbers at half the cost of the round() call (only a
            # NaN, i.e. a plant already broken, now reaches the firmware, which rejects
            # it, instead of raising in round())
            rm = _ROUND_MAGIC
            self.imu_sample = (
                (
                    ((gfx / gl + rm) - rm) * gl,
                    ((gfy / gl + rm) - rm) * gl,
                    ((gfz / gl + rm) - rm) * gl,
                ),
                (
                    ((afx / al + rm) - rm) * al,
                    ((afy / al + rm) - rm) * al,
                    ((afz / al + rm) - rm) * al,
                ),
            )
        else:
            self.imu_sample = ((gfx, gfy, gfz), (afx, afy, afz))
        self.rotors = (r1, r2, r3, r4)
        self.pos = (px, py, pz)
        self.vel = (vx, vy, vz)
        self.q = (qw, qx, qy, qz)
        self.omega = (wx, wy, wz)
        self.on_ground = on_ground
        self._impact_n = imp_n
        self._impact_a = imp_a
        self.spec_force = (fbx, fby, fbz)
        self.t += n * dt
        if self.t >= self._baro_due:  # (inf without a barometer)
            self._sample_baro(pz)
        dx, dy, dz = self.gyro_drift
        if dx or dy or dz:  # the offset drifts (held constant within one call)
            span = n * dt
            self.gyro_bias = (gbx + dx * span, gby + dy * span, gbz + dz * span)

    def _sample_baro(self, pz: float) -> None:
        baro = self.baro
        assert baro is not None
        baro.sample(self.t, pz)
        self.baro_seq += 1
        period = baro.period_s
        k = math.floor((self.t + 1e-9) / period) + 1  # on its schedule, even after a long advance
        self._baro_due = k * period - 1e-9

    # ------------------------------------------------------------------ sensor

    def read_imu(self) -> tuple[Vec3, Vec3]:
        """The MPU6050's latest sample: gyro (rad/s), accel (g), quantised."""
        return self.imu_sample

    @property
    def gyro_range(self) -> float:
        """Full scale of the gyro (rad/s)."""
        return self._gyro_range

    @property
    def accel_range(self) -> float:
        """Full scale of the accelerometer (g)."""
        return self._accel_range
