"""The flight controller: the seed's firmware modules wired together, without I/O.

:class:`FlightController` is what runs on the vehicle. It is driven from
outside by two calls, in lockstep simulation and in real time alike:

* :meth:`FlightController.step` at the control rate (500 Hz) with the latest
  MPU6050 sample and the time; it runs IMU_HORIZON, the controller watchdog,
  ATTITUDE_CTRL and PWM_OUT and returns the four motor commands;
* :meth:`FlightController.on_baro` with every barometer reading (its own rate, 50 Hz),
  which the vertical estimate fuses;
* :meth:`FlightController.handle_frame` for every frame that arrived on the
  serial link (the Connection module); it returns the response frame, or None
  (SETPOINT, relay-level commands and responses are never answered).

Module enable/disable, the parameter table (ConfigParam) and the
LIST_CHECKER event log live here too. docs/ONBOARD.md describes the rules.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import ClassVar

from onboard.attitude import AttitudeCtrl
from onboard.configparam import ConfigParam, ParamError
from onboard.imu_horizon import ImuHorizon
from onboard.params import Tunable, set_defaults
from onboard.vertical import BARO_FAIL_S
from shared.checker import Checker, Event
from shared.frame import Frame, FrameError, RejectKind
from shared.ids import Cmd, Module, SetpointFlag, Status, VerticalMode, is_relay_level
from shared.messages import (
    ARM_MAX_POWER,
    Ack,
    CheckerEntry,
    CurrOutput,
    CurrOutputResponse,
    DisableDevice,
    EnableDevice,
    ErrorResponse,
    ListActive,
    ListActiveResponse,
    ListChecker,
    ListCheckerResponse,
    ListParam,
    ListParamResponse,
    ListSupported,
    ListSupportedResponse,
    MeasurementResponse,
    Message,
    ModuleInfo,
    Output,
    RequestMeasurement,
    Reset,
    SetConfig,
    Setpoint,
    from_frame,
    to_frame,
)
from shared.quaternion import IDENTITY, Vec3

log = logging.getLogger(__name__)

Motors = tuple[float, float, float, float]
OFF: Motors = (0.0, 0.0, 0.0, 0.0)

SATURATION_FRACTION = 0.98
"""A sensor axis at or beyond this fraction of full scale counts as saturated."""

LOCKED_WHILE_ARMED = frozenset(
    {
        (Module.PWM_OUT, "motor_idle"),
        (Module.PWM_OUT, "motor_min"),
        (Module.PWM_OUT, "motor_max"),
        (Module.ATTITUDE_CTRL, "min_power"),
        (Module.MPU6050, "gyro_cal_s"),
    }
)
"""Parameters SET_CONFIG refuses (NOT_ALLOWED) while armed: they decide whether the
motors turn at all (a raised min_power or a lowered motor_max in flight would drop
the vehicle). Gains stay settable in flight (range-checked), as in the seed."""

ALWAYS_ON = frozenset({Module.I2C, Module.QUATERNION, Module.CONNECTION, Module.CONFIG_PARAM})
"""Modules that can never be disabled (the controller cannot work or talk without them)."""
_FAILSAFE = int(SetpointFlag.FAILSAFE)
_HOLD = int(SetpointFlag.HOLD)
_HEIGHT = int(VerticalMode.HEIGHT)
NEEDED_TO_ARM = (Module.MPU6050, Module.IMU_HORIZON, Module.ATTITUDE_CTRL, Module.PWM_OUT)


class PwmOut:
    """PWM_OUT: motor output clamps and the bench-test OUTPUT."""

    TUNABLES: ClassVar[tuple[Tunable, ...]] = (
        Tunable("motor_idle", 0.0, 0.0, 0.3, "", "command while armed below min_power"),
        Tunable("motor_min", 0.05, 0.0, 0.5, "", "lowest command in flight (rotors keep turning)"),
        Tunable("motor_max", 1.0, 0.5, 1.0, "", "highest command"),
    )

    def __init__(self) -> None:
        self.motor_idle = 0.0
        self.motor_min = 0.0
        self.motor_max = 1.0
        set_defaults(self, self.TUNABLES)
        self.motors: Motors = OFF
        self.bench: Motors | None = None
        self.bench_t = 0.0


class ConnectionCfg:
    """CONNECTION's tunables: the controller watchdog (PROTOCOL.md section 7)."""

    TUNABLES: ClassVar[tuple[Tunable, ...]] = (
        Tunable("watchdog_timeout", 1.0, 0.1, 10.0, "s", "no SETPOINT this long: failsafe"),
        Tunable("failsafe_power", 0.3, 0.0, 1.0, "", "fixed failsafe power if descent_rate 0"),
        Tunable("failsafe_duration", 120.0, 0.0, 600.0, "s", "backstop: disarm after this"),
    )

    def __init__(self) -> None:
        self.watchdog_timeout = 0.0
        self.failsafe_power = 0.0
        self.failsafe_duration = 0.0
        set_defaults(self, self.TUNABLES)


class Mpu6050Driver:
    """MPU6050 driver: gyro start-up calibration, the latest sample, saturation detection.

    While disarmed during the first ``gyro_cal_s`` seconds after start (or RESET)
    it averages the gyro (the vehicle stands still on the ground) and from then
    on subtracts that mean: the chip's zero-rate offset (datasheet: up to
    ±20 °/s) is removed before the estimator sees the rate. The estimator runs
    meanwhile (its start-up convergence levels it on the ground); the heading it
    integrates from the uncalibrated rate in that time (offset × ``gyro_cal_s``,
    a degree or two) stays, so the vehicle turns by that much when it arms with
    heading setpoint 0. Arming is refused until the calibration is over.
    """

    TUNABLES: ClassVar[tuple[Tunable, ...]] = (
        Tunable("gyro_cal_s", 1.0, 0.0, 10.0, "s", "start-up gyro calibration time; 0 = off"),
    )

    def __init__(self, gyro_range: float, accel_range: float) -> None:
        self.gyro_cal_s = 1.0
        set_defaults(self, self.TUNABLES)
        self.gyro: Vec3 = (0.0, 0.0, 0.0)
        self.accel: Vec3 = (0.0, 0.0, 1.0)
        self.gyro_sat = gyro_range * SATURATION_FRACTION
        self.accel_sat = accel_range * SATURATION_FRACTION
        self.offset: Vec3 = (0.0, 0.0, 0.0)
        self.restart_calibration(0.0)

    def restart_calibration(self, t: float) -> None:
        self.cal_start = t
        self.calibrating = self.gyro_cal_s > 0.0
        self._sum = [0.0, 0.0, 0.0]
        self._n = 0
        self.offset = (0.0, 0.0, 0.0)

    def finish_calibration(self) -> None:
        if self.calibrating and self._n > 0:
            n = self._n
            self.offset = (self._sum[0] / n, self._sum[1] / n, self._sum[2] / n)
        self.calibrating = False

    def sample(self, t: float, gyro: Vec3) -> Vec3:
        """The calibrated rate of one raw sample."""
        if self.calibrating:
            if t - self.cal_start >= self.gyro_cal_s:
                self.finish_calibration()
            else:
                s = self._sum
                s[0] += gyro[0]
                s[1] += gyro[1]
                s[2] += gyro[2]
                self._n += 1
        o = self.offset
        return (gyro[0] - o[0], gyro[1] - o[1], gyro[2] - o[2])


_NAMES = {m: m.name for m in Module}


def module_tunables() -> dict[Module, tuple[Tunable, ...]]:
    """Every module's parameters in id order (what LIST_PARAM serves), by module.

    For clients that want names, ranges and units without a controller (e.g. the
    ground station's client-side range check). Modules without parameters are
    left out.
    """
    return {
        Module.MPU6050: Mpu6050Driver.TUNABLES,
        Module.IMU_HORIZON: ImuHorizon.TUNABLES,
        Module.ATTITUDE_CTRL: AttitudeCtrl.TUNABLES,
        Module.PWM_OUT: PwmOut.TUNABLES,
        Module.CONNECTION: ConnectionCfg.TUNABLES,
    }


class FlightController:
    """The controller firmware. Times ``t`` are seconds of the caller's clock."""

    def __init__(
        self,
        control_hz: float = 500.0,
        gyro_range: float = math.radians(2000.0),
        accel_range: float = 8.0,
        overrides: Mapping[str, Mapping[str, float]] | None = None,
    ) -> None:
        self.dt = 1.0 / control_hz
        self.mpu = Mpu6050Driver(gyro_range, accel_range)
        self.imu = ImuHorizon()
        self.att = AttitudeCtrl()
        self.pwm = PwmOut()
        self.conn = ConnectionCfg()
        self.params = ConfigParam(
            {
                Module.I2C: object(),
                Module.MPU6050: self.mpu,
                Module.QUATERNION: object(),
                Module.IMU_HORIZON: self.imu,
                Module.ATTITUDE_CTRL: self.att,
                Module.PWM_OUT: self.pwm,
                Module.CONNECTION: self.conn,
                Module.CONFIG_PARAM: object(),
            }
        )
        for mod_name, values in (overrides or {}).items():
            try:
                mod = Module[mod_name.upper()]
            except KeyError:
                raise ParamError(Status.UNKNOWN_MODULE, f"unknown module {mod_name!r}") from None
            try:
                self.params.set_defaults(mod, values)
            except ParamError as exc:
                raise ParamError(exc.status, f"{mod.name}: {exc}") from None
        self.checker = Checker()
        self._enabled: set[Module] = set(Module)
        self._mpu_on = True
        self._imu_on = True
        self.armed = False
        self.failsafe = False
        self._descending = False
        self.power = 0.0
        """The collective flown in the last control period (the descent's, in failsafe)."""
        self.failsafe_t = 0.0
        self.last_sp_t = 0.0
        self.setpoint: tuple[float, float, float, float, int] = (0.0, 0.0, 0.0, 0.0, 0)
        """The setpoint being flown: power, angle_x, angle_y, angle_z, flags."""
        self.vmode = 0
        """Its vertical mode (:class:`~shared.ids.VerticalMode`; 0 = power)."""
        self.vtarget = 0.0
        """Its climb rate (m/s) or height (m) in a climb / height mode."""
        self._arm_refused = False
        self._gyro_sat = False
        self._accel_sat = False
        self.t = 0.0
        self.counters: dict[str, int] = {
            "relay_ignored": 0,
            "responses_ignored": 0,
            "bad_requests": 0,
            "bad_setpoints": 0,
            "setpoints": 0,
            "requests": 0,
        }

    # ------------------------------------------------------------------ state

    @property
    def motors(self) -> Motors:
        return self.pwm.motors

    @property
    def enabled(self) -> frozenset[Module]:
        """The modules currently enabled (LIST_ACTIVE)."""
        return frozenset(self._enabled)

    def set_enabled(self, module: Module, on: bool) -> None:
        if on:
            self._enabled.add(module)
        else:
            self._enabled.discard(module)
        self._mpu_on = Module.MPU6050 in self._enabled
        self._imu_on = Module.IMU_HORIZON in self._enabled

    def _disarm(self, t: float, event: Event) -> None:
        self.armed = False
        self.failsafe = False
        self._descending = False
        self.pwm.motors = OFF
        self.setpoint = (0.0, 0.0, 0.0, self.setpoint[3], 0)
        self.vmode = 0
        self.checker.log(
            t,
            Module.CONNECTION if event == Event.WATCHDOG_DISARMED else Module.ATTITUDE_CTRL,
            event,
        )
        log.info("disarmed (%s)", event.name)

    def _arm_blocker(self, sp: Setpoint, t: float) -> str | None:
        if sp.failsafe:
            return "FAILSAFE setpoint"
        if sp.vertical:
            return "a climb/height setpoint never arms (arm with power 0 first)"
        if sp.hold:
            return "HOLD setpoint"
        if sp.power >= ARM_MAX_POWER:
            return f"power {sp.power:.3f} >= {ARM_MAX_POWER}"
        mpu = self.mpu
        if mpu.calibrating:
            if t - mpu.cal_start < mpu.gyro_cal_s:
                return "gyro calibration in progress (keep the vehicle still)"
            mpu.finish_calibration()  # its time is up: the next sample would have ended it
        for m in NEEDED_TO_ARM:
            if m not in self.enabled:
                return f"{m.name} disabled"
        return None

    def on_setpoint(self, sp: Setpoint, t: float) -> None:
        """A SETPOINT arrived over serial (the Connection module's only unanswered command)."""
        self.counters["setpoints"] += 1
        self.last_sp_t = t
        if self.failsafe:
            self.failsafe = False
            self.checker.log(t, Module.CONNECTION, Event.WATCHDOG_CLEARED)
            log.info("watchdog cleared: setpoints are back")
        values = (sp.power, sp.angle_x, sp.angle_y, sp.angle_z, sp.flags)
        if self.armed:
            if not sp.armed:
                self._disarm(t, Event.DISARMED)
                return
            self.setpoint = values
            self.vmode = int(sp.mode)
            self.vtarget = sp.target
            return
        if not sp.armed:
            self._arm_refused = False
            self.setpoint = (0.0, 0.0, 0.0, sp.angle_z, 0)
            if self.pwm.bench is not None:  # any disarm ends a bench test at once (PROTOCOL.md 2)
                self.pwm.bench = None
                self.pwm.motors = OFF
                log.info("bench OUTPUT ended by a disarm setpoint: motors off")
            return
        blocker = self._arm_blocker(sp, t)
        if blocker is not None:
            if not self._arm_refused:
                self._arm_refused = True
                self.checker.log(t, Module.ATTITUDE_CTRL, Event.ARM_REFUSED)
                log.warning("arm refused: %s", blocker)
            return
        self._arm_refused = False
        self.armed = True
        self.pwm.bench = None
        self.att.reset()
        self.att.vertical.on_arm()
        self.setpoint = values
        self.vmode = 0
        self.checker.log(t, Module.ATTITUDE_CTRL, Event.ARMED)
        log.info("armed")

    # ------------------------------------------------------------------ loop

    def on_baro(self, t: float, pressure_pa: float) -> None:
        """A barometer reading (Pa) at time ``t``: into the vertical estimate, checked there."""
        vert = self.att.vertical
        if vert.baro_sample(t, pressure_pa, self.armed):
            self.checker.log(t, Module.ATTITUDE_CTRL, Event.BARO_FAILED)
            log.warning(
                "barometer rejected for %.1f s (last reading %r Pa): height from the "
                "accelerometer alone",
                BARO_FAIL_S,
                pressure_pa,
            )

    def step(self, t: float, gyro: Vec3, accel: Vec3) -> Motors:
        """One control period: estimator, watchdog, attitude control, motor outputs."""
        self.t = t
        dt = self.dt
        mpu = self.mpu
        imu = self.imu
        att = self.att
        if self._mpu_on:
            gx, gy, gz = gyro
            if mpu.calibrating:
                mpu.sample(t, gyro)
            ox, oy, oz = mpu.offset
            gyro = (gx - ox, gy - oy, gz - oz)
            mpu.gyro = gyro
            mpu.accel = accel
            gs = mpu.gyro_sat
            ngs = -gs  # (negated once: every "-gs" would allocate a new float)
            sat = gx >= gs or gx <= ngs or gy >= gs or gy <= ngs or gz >= gs or gz <= ngs
            if sat is not self._gyro_sat:
                if sat:
                    self.checker.log(t, Module.MPU6050, Event.GYRO_SATURATED)
                self._gyro_sat = sat
            ax, ay, az = accel
            s_ = mpu.accel_sat
            ns = -s_
            sat = ax >= s_ or ax <= ns or ay >= s_ or ay <= ns or az >= s_ or az <= ns
            if sat is not self._accel_sat:
                if sat:
                    self.checker.log(t, Module.MPU6050, Event.ACCEL_SATURATED)
                self._accel_sat = sat
            if self._imu_on:
                # in flight (armed, motors producing thrust, off the ground: the land
                # detector) the accelerometer reads thrust + rotor drag, not gravity: the
                # estimator trusts it less; on the ground it is at rest and sees gravity
                imu.flying = (
                    self.armed and self.setpoint[0] >= att.min_power and att.vertical.airborne
                )
                q = imu.update(gyro, accel, dt)  # = imu.q (speed: no property call)
            else:
                q = imu.q
        else:
            gyro = mpu.gyro  # the last calibrated sample (none arrives while disabled)
            q = imu.q
        pwm = self.pwm
        if not self.armed:
            att.vertical.update(q, accel, dt, False, 0.0)
            self.power = 0.0
            bench = pwm.bench
            if bench is not None and Module.PWM_OUT in self._enabled:
                if t - pwm.bench_t > self.conn.watchdog_timeout:
                    pwm.bench = None
                    pwm.motors = OFF
                    self.checker.log(t, Module.PWM_OUT, Event.BENCH_OUTPUT_TIMEOUT)
                else:
                    pwm.motors = bench
            else:
                pwm.motors = OFF
            att.measure(q, gyro)
            return pwm.motors
        # controller watchdog (PROTOCOL.md section 7)
        conn = self.conn
        if self.failsafe:
            if t - self.failsafe_t >= conn.failsafe_duration:
                self._disarm(t, Event.WATCHDOG_DISARMED)
                att.measure(q, gyro)
                return OFF
        elif t - self.last_sp_t > conn.watchdog_timeout:
            self.failsafe = True
            self.failsafe_t = t
            p, _, _, heading, flags = self.setpoint
            # power = the last commanded one: the cap of the descent (it lands itself)
            self.setpoint = (p, 0.0, 0.0, heading, flags | int(SetpointFlag.FAILSAFE))
            self.checker.log(t, Module.CONNECTION, Event.WATCHDOG_FIRED)
            log.warning("watchdog: no SETPOINT for %.2f s: failsafe descent", t - self.last_sp_t)
        power, sx, sy, sz, flags = self.setpoint
        vert = att.vertical
        if flags & _FAILSAFE:
            # failsafe descent (PROTOCOL.md 7): level, hold the heading, descend at
            # descent_rate, never above the setpoint's power; disarm once down
            if not self._descending:
                self._descending = True
                vert.start_descent()
                if not vert.airborne:
                    self._disarm(t, Event.LANDED_DISARMED)  # on the ground: nothing to land
                    att.measure(q, gyro)
                    return OFF
            sx = sy = 0.0
            if att.descent_rate > 0.0:
                power = vert.descent_power(power, dt)
            else:  # descent_rate 0: the old fixed-power failsafe (no vertical control)
                power = min(power, conn.failsafe_power)
        else:
            if self._descending:
                self._descending = False
            vmode = self.vmode
            if vmode or flags & _HOLD:
                power, sx, sy = self._vertical_power(power, sx, sy, flags, vmode, dt)
            elif vert.loop_on:
                vert.stop_loop()
        vert.update(q, accel, dt, True, power)
        if vert.touchdown and self._descending:
            self._disarm(t, Event.LANDED_DISARMED)
            att.measure(q, gyro)
            return OFF
        self.power = power
        out = att.update(q, gyro, power, sx, sy, sz, dt, pwm.motor_min, pwm.motor_max)
        if out is None:
            idle = pwm.motor_idle
            out = (idle, idle, idle, idle)
        pwm.motors = out
        return out

    def _vertical_power(
        self, power: float, sx: float, sy: float, flags: int, vmode: int, dt: float
    ) -> tuple[float, float, float]:
        """The collective (and tilt) of a climb / height setpoint or a HOLD.

        HOLD (a v3 relay's link hold): level, climb rate 0 in the air; on the ground the
        collective it was flying (the last power the pilot commanded; after a climb /
        height setpoint the idle or spin-up power), never above the setpoint's power.
        Climb / height: the vertical loop, never above the setpoint's power (its ceiling)
        nor motor_max.
        """
        vert = self.att.vertical
        pwm = self.pwm
        if flags & _HOLD:
            if not vert.airborne:
                # on the ground: what it was flying, never more (after a SETPOINT_V the
                # setpoint's power is the loop's ceiling, not a collective to fly)
                vert.stop_loop()
                return (power if power < self.power else self.power), 0.0, 0.0
            return vert.climb_power(0.0, pwm.motor_max, dt, 0.0), 0.0, 0.0
        vz_sp = vert.height_rate(self.vtarget) if vmode == _HEIGHT else self.vtarget
        cap = power if power < pwm.motor_max else pwm.motor_max
        return vert.climb_power(vz_sp, cap, dt, 0.0), sx, sy

    # ------------------------------------------------------------------ connection

    def note_bad_frames(self, t: float, count: int) -> None:
        """The serial decoder rejected ``count`` candidates (bad length/crc, truncated)."""
        if count > 0:
            self.checker.log(t, Module.CONNECTION, Event.BAD_FRAME)

    def handle_frame(self, frame: Frame, t: float) -> Frame | None:
        """Serve one received frame; the response frame, or None when none is due."""
        if frame.is_response:
            self.counters["responses_ignored"] += 1
            return None
        if is_relay_level(frame.cmd):
            self.counters["relay_ignored"] += 1
            self.checker.log(t, Module.CONNECTION, Event.RELAY_CMD_IGNORED)
            return None
        try:
            msg = from_frame(frame)
        except FrameError as exc:
            self.checker.log(t, Module.CONNECTION, Event.BAD_REQUEST)
            if frame.cmd in (Cmd.SETPOINT, Cmd.SETPOINT_V):
                self.counters["bad_setpoints"] += 1
                log.warning("bad SETPOINT dropped: %s", exc)
                return None
            self.counters["bad_requests"] += 1
            status = Status.UNKNOWN_CMD if exc.kind == RejectKind.UNKNOWN_CMD else Status.BAD_ARGS
            return to_frame(ErrorResponse(frame.cmd, status), frame.seq)
        if isinstance(msg, Setpoint):
            self.on_setpoint(msg, t)
            return None
        self.counters["requests"] += 1
        reply = self._serve(msg, t)
        if isinstance(reply, ErrorResponse) and reply.error in (
            Status.NOT_ALLOWED,
            Status.MODULE_DISABLED,
        ):
            self.checker.log(t, Module.CONNECTION, Event.REFUSED_COMMAND)
        return to_frame(reply, frame.seq)

    def _module(self, m: int) -> Module | None:
        return Module(m) if m in Module._value2member_map_ else None

    def _serve(self, msg: Message, t: float) -> Message:
        """The response to one request, from the handler table :data:`_HANDLERS`."""
        handler = _HANDLERS.get(type(msg))
        if handler is not None:
            return handler(self, msg, t)
        # the rest address a module: (handler, needs the module enabled)
        mod_handler, needs_enabled = _MODULE_HANDLERS[type(msg)]
        assert isinstance(
            msg, EnableDevice | DisableDevice | Output | CurrOutput | RequestMeasurement
        )
        mod = self._module(msg.module)
        if mod is None:
            return ErrorResponse(msg.cmd, Status.UNKNOWN_MODULE)
        if needs_enabled and mod not in self._enabled:
            return ErrorResponse(msg.cmd, Status.MODULE_DISABLED)
        return mod_handler(self, msg, mod, t)

    def _on_reset(self, msg: Message, t: float) -> Message:
        if self.armed:
            return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
        self.reset(t)
        return Ack(Cmd.RESET)

    def _on_list_active(self, msg: Message, t: float) -> Message:
        return ListActiveResponse(tuple(sorted(int(m) for m in self.enabled)))

    def _on_list_supported(self, msg: Message, t: float) -> Message:
        return ListSupportedResponse(tuple(ModuleInfo(int(m), _NAMES[m]) for m in Module))

    def _on_list_checker(self, msg: Message, t: float) -> Message:
        return ListCheckerResponse(tuple(CheckerEntry(*e) for e in self.checker.entries))

    def _on_set_config(self, msg: Message, t: float) -> Message:
        assert isinstance(msg, SetConfig)
        try:
            ptype = self.params.param_type(msg.module, msg.param)
            name = self.params.tunables(msg.module)[msg.param].name
            if self.armed and (Module(msg.module), name) in LOCKED_WHILE_ARMED:
                return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
            t_ = self.params.set(msg.module, msg.param, msg.value_as(ptype))
        except ParamError as exc:
            return ErrorResponse(msg.cmd, exc.status)
        log.info("SET_CONFIG %s.%s = %s", Module(msg.module).name, t_.name, msg.value_as(ptype))
        self.checker.log(t, Module.CONFIG_PARAM, Event.CONFIG_CHANGED)
        return Ack(Cmd.SET_CONFIG)

    def _on_list_param(self, msg: Message, t: float) -> Message:
        assert isinstance(msg, ListParam)
        try:
            return ListParamResponse.fill(self.params.infos(msg.module, msg.first))
        except ParamError as exc:
            return ErrorResponse(msg.cmd, exc.status)

    def _on_enable(self, msg: Message, mod: Module, t: float) -> Message:
        if mod not in self._enabled:
            self.set_enabled(mod, True)
            if mod == Module.IMU_HORIZON:
                self.imu.reset()
        return Ack(Cmd.ENABLE_DEVICE)

    def _on_disable(self, msg: Message, mod: Module, t: float) -> Message:
        if mod in ALWAYS_ON or self.armed:
            return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
        self.set_enabled(mod, False)
        if mod == Module.PWM_OUT:
            self.pwm.bench = None
            self.pwm.motors = OFF
        return Ack(Cmd.DISABLE_DEVICE)

    def _on_output(self, msg: Message, mod: Module, t: float) -> Message:
        assert isinstance(msg, Output)
        if mod != Module.PWM_OUT or self.armed:
            return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
        if len(msg.values) != 4:
            return ErrorResponse(msg.cmd, Status.BAD_ARGS)
        if not all(0.0 <= v <= 1.0 for v in msg.values):
            return ErrorResponse(msg.cmd, Status.OUT_OF_RANGE)
        v = msg.values
        self.pwm.bench = (v[0], v[1], v[2], v[3])
        self.pwm.bench_t = t
        self.pwm.motors = self.pwm.bench
        return Ack(Cmd.OUTPUT)

    def _on_curr_output(self, msg: Message, mod: Module, t: float) -> Message:
        return self._curr_output(mod)

    def _on_measurement(self, msg: Message, mod: Module, t: float) -> Message:
        return MeasurementResponse(int(mod), self._measurement(mod))

    def _curr_output(self, mod: Module) -> Message:
        if mod == Module.ATTITUDE_CTRL:
            return CurrOutputResponse(self.att.outputs)
        if mod == Module.PWM_OUT:
            return CurrOutputResponse(self.pwm.motors)
        return CurrOutputResponse(())

    def _measurement(self, mod: Module) -> tuple[float, ...]:
        if mod == Module.MPU6050:
            return self.mpu.gyro + self.mpu.accel
        if mod == Module.IMU_HORIZON:
            return self.imu.q
        if mod == Module.ATTITUDE_CTRL:
            v = self.att.vertical
            return (
                self.att.angles
                + self.att.rates
                + (v.height, v.vz, v.hover, 1.0 if v.airborne else 0.0)
            )
        return ()

    def reset(self, t: float) -> None:
        """RESET (disarmed only): the state of a fresh boot, with the configured defaults."""
        self.params.restore_defaults()
        for m in Module:
            self.set_enabled(m, True)
        self.imu.reset(IDENTITY)
        self.mpu.restart_calibration(t)
        self.att.reset()
        self.att.vertical.reset()
        self.pwm.bench = None
        self.pwm.motors = OFF
        self.failsafe = False
        self._descending = False
        self._arm_refused = False
        self.vmode = 0
        self.checker.clear()
        self.checker.log(t, Module.CONNECTION, Event.RESET)
        log.info("reset")


_Handler = Callable[[FlightController, Message, float], Message]
_ModuleHandler = Callable[[FlightController, Message, Module, float], Message]

_HANDLERS: dict[type[Message], _Handler] = {
    Reset: FlightController._on_reset,
    ListActive: FlightController._on_list_active,
    ListSupported: FlightController._on_list_supported,
    ListChecker: FlightController._on_list_checker,
    SetConfig: FlightController._on_set_config,
    ListParam: FlightController._on_list_param,
}
"""The Connection server's requests -> handler (SETPOINT is not a request: no answer)."""

_MODULE_HANDLERS: dict[type[Message], tuple[_ModuleHandler, bool]] = {
    EnableDevice: (FlightController._on_enable, False),
    DisableDevice: (FlightController._on_disable, False),
    Output: (FlightController._on_output, True),
    CurrOutput: (FlightController._on_curr_output, True),
    RequestMeasurement: (FlightController._on_measurement, True),
}
"""Requests that address a module -> (handler, whether the module must be enabled);
an unknown module is UNKNOWN_MODULE, a disabled one MODULE_DISABLED, before the handler."""
