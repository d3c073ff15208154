"""Lockstep simulation: the flight controller flying the plant in virtual time.

One control period (``1 / control_hz``) is: read the MPU6050's latest sample (and
hand the controller the barometer's reading when there is a new one), run
:meth:`FlightController.step` at the period's start time, hold its motor
commands for ``plant_hz / control_hz`` plant steps. The real-time runner
(:mod:`onboard.realtime`) calls exactly these methods, paced by the wall clock.

Python API (docs/ONBOARD.md "Simulation API")::

    sim = Simulation(load_config(), seed=1)
    sim.send_setpoint(0.0, flags=SetpointFlag.ARM)          # arm
    for rec in sim.run(5.0, lambda t: Setpoint(0.55, 5.0, 0, 0, 1)):
        rec.t, rec.true_q, rec.est_q, rec.gyro, rec.accel, rec.motors, rec.setpoint
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterator
from typing import NamedTuple

from onboard.config import SimConfig, load_config
from onboard.firmware import FlightController, Motors
from onboard.world import World
from shared.frame import Frame
from shared.messages import Setpoint
from shared.quaternion import Quat, Vec3, attitude_angles

SetpointFn = Callable[[float], Setpoint | None]


class SimRecord(NamedTuple):
    """One control period, as :meth:`Simulation.run` yields it."""

    t: float
    """Time (s) at the start of the period."""
    true_q: Quat
    """The plant's attitude at the END of the period (t + dt), after the motors acted."""
    est_q: Quat
    """The estimate after this period's IMU sample (taken at t)."""
    gyro: Vec3
    """The gyro sample the estimator got: rad/s, body, after the driver's calibration."""
    accel: Vec3
    """g, body specific force (+1 on Z level at rest)."""
    motors: Motors
    setpoint: tuple[float, float, float, float, int]
    position: Vec3
    omega: Vec3
    """True body rate (rad/s) at the end of the period."""
    raw_gyro: Vec3
    """The MPU6050's raw gyro output (before the start-up calibration offset)."""


class Simulation:
    """Controller + estimator + plant + sensor in lockstep (virtual time)."""

    def __init__(self, config: SimConfig | None = None, seed: int = 0) -> None:
        cfg = config if config is not None else load_config()
        self.config = cfg
        self.seed = seed
        self.rng = random.Random(seed)
        plant_dt = 1.0 / cfg.rates.plant_hz
        self.world = World(cfg.plant, cfg.sensor, plant_dt, self.rng, cfg.baro)
        self.fc = FlightController(
            cfg.rates.control_hz,
            self.world.gyro_range,
            self.world.accel_range,
            cfg.controller,
        )
        self.substeps = cfg.rates.plant_hz // cfg.rates.control_hz
        self.dt = 1.0 / cfg.rates.control_hz
        self.k = 0
        """Control periods done; the time is ``k * dt``."""
        self.last_gyro: Vec3 = (0.0, 0.0, 0.0)
        self.last_accel: Vec3 = (0.0, 0.0, 1.0)
        self._baro_seq = -1
        """The world's barometer sample the controller got last."""

    @property
    def t(self) -> float:
        return self.k * self.dt

    def step(self) -> Motors:
        """One control period; returns the motor commands it applied."""
        world = self.world
        gyro, accel = world.imu_sample
        self.last_gyro = gyro
        self.last_accel = accel
        k = self.k
        t = k * self.dt
        if world.baro_seq != self._baro_seq:  # a new barometer reading (its own rate)
            self._baro_seq = world.baro_seq
            baro = world.baro
            if baro is not None:
                self.fc.on_baro(t, baro.pa)
        motors = self.fc.step(t, gyro, accel)
        world.advance(motors, self.substeps)
        self.k = k + 1
        return motors

    def step_until(self, t: float) -> None:
        """Run control periods until the time reaches ``t`` (s)."""
        n = math.ceil(t / self.dt - 1e-9) - self.k
        step = self.step
        for _ in range(n):
            step()

    # ------------------------------------------------------------------ inputs

    def send_setpoint(
        self,
        power: float,
        angle_x: float = 0.0,
        angle_y: float = 0.0,
        angle_z: float = 0.0,
        flags: int = 0,
    ) -> None:
        """Deliver a SETPOINT now, as if it had arrived on the serial link."""
        self.fc.on_setpoint(Setpoint(power, angle_x, angle_y, angle_z, int(flags)), self.t)

    def deliver(self, sp: Setpoint) -> None:
        self.fc.on_setpoint(sp, self.t)

    def handle_frame(self, frame: Frame) -> Frame | None:
        """Serve one frame at the current time; the response frame or None."""
        return self.fc.handle_frame(frame, self.t)

    # ------------------------------------------------------------------ runs

    def run(
        self,
        duration: float,
        setpoint_fn: SetpointFn | None = None,
        setpoint_hz: float = 10.0,
        every: int = 1,
    ) -> Iterator[SimRecord]:
        """Run ``duration`` seconds; yield a :class:`SimRecord` every ``every`` periods.

        ``setpoint_fn(t)`` is called at ``setpoint_hz`` (the ground station's 10 Hz,
        on an absolute schedule from the run's start); a ``None`` result sends
        nothing (that is how link loss is simulated).
        """
        n = round(duration / self.dt)
        sp_period = max(1, round(1.0 / (setpoint_hz * self.dt))) if setpoint_fn else 0
        fc = self.fc
        world = self.world
        for i in range(n):
            t = self.t
            if setpoint_fn is not None and i % sp_period == 0:
                sp = setpoint_fn(t)
                if sp is not None:
                    fc.on_setpoint(sp, t)
            motors = self.step()
            if i % every == 0:
                yield SimRecord(
                    t,
                    world.q,
                    fc.imu.q,
                    fc.mpu.gyro,
                    self.last_accel,
                    motors,
                    fc.setpoint,
                    world.pos,
                    world.omega,
                    self.last_gyro,
                )

    def truth(self) -> dict[str, object]:
        """The truth-log record of this moment (``shared.models.TruthRecord`` fields+)."""
        w = self.world
        fc = self.fc
        return {
            "t": round(self.t, 4),
            "true_q": [round(v, 6) for v in w.q],
            "est_q": [round(v, 6) for v in fc.imu.q],
            "setpoint": [round(v, 4) for v in fc.setpoint[:4]] + [fc.setpoint[4]],
            "motors": [round(v, 4) for v in fc.motors],
            "true_angles": [round(v, 3) for v in attitude_angles(w.q)],
            "est_angles": [round(v, 3) for v in fc.att.angles],
            "position": [round(v, 3) for v in w.pos],
            "pos": [round(v, 3) for v in w.pos],
            "vel": [round(v, 3) for v in w.vel],
            "est_height": round(fc.att.vertical.height, 3),
            "est_vz": round(fc.att.vertical.vz, 3),
            "armed": fc.armed,
            "failsafe": fc.failsafe,
        }
