"""Every Connection command and refusal, with its status code (PROTOCOL.md sections 2-4)."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.firmware import FlightController
from shared.checker import CHECKER_CAPACITY, Event
from shared.frame import Frame
from shared.ids import Cmd, Module, ParamType, SetpointFlag, Status
from shared.messages import (
    Ack,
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
    Output,
    RequestMeasurement,
    Reset,
    SetConfig,
    Setpoint,
    to_frame,
)

from .helpers import ask

ARM = int(SetpointFlag.ARM)


def arm(fc: FlightController, t: float = 0.0) -> None:
    fc.on_setpoint(Setpoint(0.0, 0, 0, 0, ARM), t)
    assert fc.armed


def status(msg: object) -> Status:
    if isinstance(msg, ErrorResponse):
        return msg.error
    return Status.OK


@pytest.fixture
def fc() -> FlightController:
    """A controller whose start-up gyro calibration is over (arming is refused before)."""
    fc = FlightController()
    fc.mpu.finish_calibration()
    return fc


def test_list_supported_names_every_module(fc: FlightController) -> None:
    r = ask(fc, ListSupported())
    assert isinstance(r, ListSupportedResponse)
    assert [(m.module, m.name) for m in r.modules] == [(int(m), m.name) for m in Module]


def test_list_active_enable_disable(fc: FlightController) -> None:
    r = ask(fc, ListActive())
    assert isinstance(r, ListActiveResponse) and r.modules == tuple(int(m) for m in Module)
    assert ask(fc, DisableDevice(Module.MPU6050)) == Ack(Cmd.DISABLE_DEVICE)
    r = ask(fc, ListActive())
    assert isinstance(r, ListActiveResponse) and int(Module.MPU6050) not in r.modules
    assert status(ask(fc, RequestMeasurement(Module.MPU6050))) == Status.MODULE_DISABLED
    assert ask(fc, EnableDevice(Module.MPU6050)) == Ack(Cmd.ENABLE_DEVICE)
    assert status(ask(fc, RequestMeasurement(Module.MPU6050))) == Status.OK


@pytest.mark.parametrize(
    "mod", [Module.I2C, Module.QUATERNION, Module.CONNECTION, Module.CONFIG_PARAM]
)
def test_disable_of_essential_modules_is_refused(fc: FlightController, mod: Module) -> None:
    assert status(ask(fc, DisableDevice(mod))) == Status.NOT_ALLOWED


@pytest.mark.parametrize(
    "mod", [Module.MPU6050, Module.IMU_HORIZON, Module.ATTITUDE_CTRL, Module.PWM_OUT]
)
def test_disable_while_armed_is_refused_and_disabled_module_blocks_arming(
    fc: FlightController, mod: Module
) -> None:
    arm(fc)
    assert status(ask(fc, DisableDevice(mod))) == Status.NOT_ALLOWED
    fc.on_setpoint(Setpoint(0.0), 0.1)
    assert not fc.armed
    assert status(ask(fc, DisableDevice(mod))) == Status.OK
    fc.on_setpoint(Setpoint(0.0, 0, 0, 0, ARM), 0.2)
    assert not fc.armed
    assert fc.checker.entries[-1][2] == Event.ARM_REFUSED


def test_unknown_module_everywhere(fc: FlightController) -> None:
    for msg in (
        EnableDevice(99),
        DisableDevice(0),
        CurrOutput(42),
        RequestMeasurement(9),
        ListParam(200),
        Output(77, (0.0,)),
        SetConfig.f32(50, 0, 1.0),
    ):
        assert status(ask(fc, msg)) == Status.UNKNOWN_MODULE, msg


def test_unknown_command_and_bad_args(fc: FlightController) -> None:
    r = fc.handle_frame(Frame(cmd=0x0F, seq=3), 0.0)
    assert r is not None and r.status == Status.UNKNOWN_CMD and r.cmd == 0x8F and r.seq == 3
    r = fc.handle_frame(Frame(cmd=Cmd.ENABLE_DEVICE, seq=4, args=b""), 0.0)
    assert r is not None and r.status == Status.BAD_ARGS
    r = fc.handle_frame(Frame(cmd=Cmd.RESET, seq=5, args=b"\x00"), 0.0)
    assert r is not None and r.status == Status.BAD_ARGS
    r = fc.handle_frame(Frame(cmd=Cmd.RESET, seq=6, status=3), 0.0)
    assert r is not None and r.status == Status.BAD_ARGS
    assert fc.counters["bad_requests"] == 4


def test_setpoint_is_never_answered_even_when_bad(fc: FlightController) -> None:
    assert fc.handle_frame(to_frame(Setpoint(0.0, 0, 0, 0, ARM)), 0.0) is None
    assert fc.armed
    bad = struct.pack("<ffffB", 2.0, 0.0, 0.0, 0.0, 1)  # power 2.0
    assert fc.handle_frame(Frame(cmd=Cmd.SETPOINT, args=bad), 0.1) is None
    assert fc.counters["bad_setpoints"] == 1
    assert fc.setpoint[0] == 0.0


def test_relay_level_and_responses_are_ignored_and_counted(fc: FlightController) -> None:
    assert fc.handle_frame(Frame(cmd=Cmd.HELLO), 0.0) is None
    assert fc.handle_frame(Frame(cmd=0x2F), 0.0) is None
    assert fc.handle_frame(Frame(cmd=0x81), 0.0) is None
    assert fc.counters["relay_ignored"] == 2
    assert fc.counters["responses_ignored"] == 1
    assert fc.checker.counts[Event.RELAY_CMD_IGNORED] == 2


def test_set_config_and_list_param(fc: FlightController) -> None:
    r = ask(fc, ListParam(Module.ATTITUDE_CTRL))
    assert isinstance(r, ListParamResponse)
    names = [p.name for p in r.params]
    assert names[0] == "angle_kp" and [p.param for p in r.params] == list(range(len(names)))
    kp = names.index("rate_kp")
    assert ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, kp, 0.002)) == Ack(Cmd.SET_CONFIG)
    assert fc.att.rate_kp == pytest.approx(0.002)
    assert fc.att.rate_x_pid.kp == pytest.approx(0.002)  # applied to the PIDs
    assert status(ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, kp, 5.0))) == Status.OUT_OF_RANGE
    assert status(ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, kp, float("nan")))) == (
        Status.OUT_OF_RANGE
    )
    assert status(ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, 200, 1.0))) == Status.UNKNOWN_PARAM
    assert status(ask(fc, SetConfig.f32(Module.I2C, 0, 1.0))) == Status.UNKNOWN_PARAM
    r = ask(fc, ListParam(Module.ATTITUDE_CTRL, kp))
    assert isinstance(r, ListParamResponse) and r.params[0].name == "rate_kp"
    assert r.params[0].value == pytest.approx(0.002)
    r = ask(fc, ListParam(Module.ATTITUDE_CTRL, 250))
    assert isinstance(r, ListParamResponse) and r.params == ()


def test_every_module_lists_its_tunables_by_paging(fc: FlightController) -> None:
    for mod in Module:
        first, seen = 0, []
        while True:
            r = ask(fc, ListParam(mod, first))
            assert isinstance(r, ListParamResponse)
            if not r.params:
                break
            seen += [p.param for p in r.params]
            first = r.params[-1].param + 1
        assert seen == list(range(len(fc.params.tunables(mod))))
    assert len(fc.params.tunables(Module.IMU_HORIZON)) >= 1
    assert len(fc.params.tunables(Module.CONNECTION)) == 3


def test_watchdog_parameters_exist_with_protocol_defaults(fc: FlightController) -> None:
    r = ask(fc, ListParam(Module.CONNECTION))
    assert isinstance(r, ListParamResponse)
    vals = {p.name: p.value for p in r.params}
    assert vals["watchdog_timeout"] == pytest.approx(1.0)
    assert vals["failsafe_power"] == pytest.approx(0.3)
    assert vals["failsafe_duration"] == pytest.approx(120.0)  # a backstop: it lands itself
    r = ask(fc, ListParam(Module.ATTITUDE_CTRL, 20))
    assert isinstance(r, ListParamResponse)
    vals = {p.name: p.value for p in r.params}
    assert vals["descent_rate"] == pytest.approx(1.0)  # PROTOCOL.md 7, "Failsafe descent"


def test_i32_parameter_type_check() -> None:
    from onboard.configparam import ConfigParam, ParamError
    from onboard.params import Tunable

    class M:
        TUNABLES = (Tunable("count", 3, 0, 10, type=ParamType.I32),)
        count = 3

    cp = ConfigParam({Module.I2C: M()})
    cp.set(Module.I2C, 0, 5)
    with pytest.raises(ParamError) as e:
        cp.set(Module.I2C, 0, 5.5)
    assert e.value.status == Status.OUT_OF_RANGE
    assert cp.infos(Module.I2C)[0].type == ParamType.I32


def test_output_bench_test_and_refusals(fc: FlightController) -> None:
    assert ask(fc, Output(Module.PWM_OUT, (0.1, 0.2, 0.3, 0.4))) == Ack(Cmd.OUTPUT)
    fc.step(0.01, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    r = ask(fc, CurrOutput(Module.PWM_OUT))
    assert isinstance(r, CurrOutputResponse)
    assert r.values == pytest.approx((0.1, 0.2, 0.3, 0.4))
    # bench output times out after watchdog_timeout without a repeat
    fc.step(1.5, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert fc.motors == (0.0, 0.0, 0.0, 0.0)
    assert status(ask(fc, Output(Module.PWM_OUT, (0.1, 0.2)))) == Status.BAD_ARGS
    assert status(ask(fc, Output(Module.PWM_OUT, (0.1, 0.2, 0.3, 1.5)))) == Status.OUT_OF_RANGE
    assert status(ask(fc, Output(Module.ATTITUDE_CTRL, (0.0,)))) == Status.NOT_ALLOWED
    arm(fc, 2.0)
    assert status(ask(fc, Output(Module.PWM_OUT, (0.1, 0.2, 0.3, 0.4)))) == Status.NOT_ALLOWED
    assert Event.REFUSED_COMMAND in fc.checker.counts


def test_output_on_disabled_pwm(fc: FlightController) -> None:
    ask(fc, DisableDevice(Module.PWM_OUT))
    assert status(ask(fc, Output(Module.PWM_OUT, (0.1,) * 4))) == Status.MODULE_DISABLED
    assert status(ask(fc, CurrOutput(Module.PWM_OUT))) == Status.MODULE_DISABLED


def test_curr_output_and_measurements(fc: FlightController) -> None:
    fc.step(0.0, (0.01, 0.02, 0.03), (0.0, 0.0, 1.0))
    r = ask(fc, CurrOutput(Module.ATTITUDE_CTRL))
    assert isinstance(r, CurrOutputResponse) and len(r.values) == 3
    r = ask(fc, CurrOutput(Module.IMU_HORIZON))
    assert isinstance(r, CurrOutputResponse) and r.values == ()
    m = ask(fc, RequestMeasurement(Module.MPU6050))
    assert isinstance(m, MeasurementResponse) and m.module == Module.MPU6050
    assert len(m.values) == 6 and m.values[5] == pytest.approx(1.0)
    m = ask(fc, RequestMeasurement(Module.IMU_HORIZON))
    assert isinstance(m, MeasurementResponse) and len(m.values) == 4
    m = ask(fc, RequestMeasurement(Module.ATTITUDE_CTRL))
    # angles, rates, then height, vertical speed, hover power, airborne (docs/PROTOCOL.md)
    assert isinstance(m, MeasurementResponse) and len(m.values) == 10
    assert m.values[6:] == pytest.approx((0.0, 0.0, 0.5, 0.0))
    m = ask(fc, RequestMeasurement(Module.I2C))
    assert isinstance(m, MeasurementResponse) and m.values == ()


def test_reset_refused_while_armed_then_restores(fc: FlightController) -> None:
    ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, 0, 9.0))
    ask(fc, DisableDevice(Module.MPU6050))
    ask(fc, EnableDevice(Module.MPU6050))
    arm(fc)
    assert status(ask(fc, Reset())) == Status.NOT_ALLOWED
    fc.on_setpoint(Setpoint(0.0), 0.5)
    assert ask(fc, Reset(), t=0.6) == Ack(Cmd.RESET)
    assert fc.att.angle_kp == pytest.approx(6.0) or fc.att.angle_kp == pytest.approx(
        fc.params.defaults[Module.ATTITUDE_CTRL]["angle_kp"]
    )
    r = ask(fc, ListChecker())
    assert isinstance(r, ListCheckerResponse)
    assert [(e.module, e.code) for e in r.entries] == [(Module.CONNECTION, Event.RESET)]
    assert r.entries[0].time_ms == 600


def test_list_checker_bounded_and_ordered(fc: FlightController) -> None:
    for i in range(CHECKER_CAPACITY + 20):
        fc.on_setpoint(Setpoint(0.0, 0, 0, 0, ARM), i * 0.01)
        fc.on_setpoint(Setpoint(0.0), i * 0.01 + 0.005)
    r = ask(fc, ListChecker())
    assert isinstance(r, ListCheckerResponse)
    assert len(r.entries) == CHECKER_CAPACITY
    times = [e.time_ms for e in r.entries]
    assert times == sorted(times)
    assert {e.code for e in r.entries} == {Event.ARMED, Event.DISARMED}


@settings(max_examples=2000)
@given(
    cmd=st.integers(0, 255),
    status=st.integers(0, 255),
    seq=st.integers(0, 0xFFFF),
    args=st.binary(max_size=64),
)
def test_fuzz_any_frame_is_answered_or_dropped_never_raises(
    cmd: int, status: int, seq: int, args: bytes
) -> None:
    fc = FlightController()
    reply = fc.handle_frame(Frame(cmd=cmd, seq=seq, status=status, args=args), 0.0)
    if reply is not None:
        assert reply.seq == seq and reply.cmd == (cmd | 0x80)
    assert not fc.armed or cmd == Cmd.SETPOINT


def test_module_tunables_matches_what_list_param_serves(fc: FlightController) -> None:
    from onboard.firmware import module_tunables

    table = module_tunables()
    for mod in Module:
        assert tuple(table.get(mod, ())) == fc.params.tunables(mod)


def test_motor_gating_parameters_are_locked_while_armed(fc: FlightController) -> None:
    from onboard.firmware import LOCKED_WHILE_ARMED

    arm(fc)
    for mod, name in LOCKED_WHILE_ARMED:
        pid, _ = fc.params.find(mod, name)
        assert status(ask(fc, SetConfig.f32(mod, pid, 0.1))) == Status.NOT_ALLOWED
    kp, _ = fc.params.find(Module.ATTITUDE_CTRL, "rate_kp")
    assert status(ask(fc, SetConfig.f32(Module.ATTITUDE_CTRL, kp, 0.0025))) == Status.OK
    fc.on_setpoint(Setpoint(0.0), 0.1)
    pid, _ = fc.params.find(Module.PWM_OUT, "motor_min")
    assert status(ask(fc, SetConfig.f32(Module.PWM_OUT, pid, 0.1))) == Status.OK
