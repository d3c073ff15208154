"""Unit tests of the Betaflight backend's pure parts: RC mapping, MSP payloads, the MSP
client over a real TCP socket (pyserial's socket:// URL, as the relay opens the SITL),
against the scripted controller of tests/relay/scripted_fc.py."""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from relay import rc_map
from relay.serial_link import SerialLink
from shared.msp import (
    MspCmd,
    MspDecoder,
    MspPayloadError,
    Rates,
    arming_disable_names,
    encode_multiple,
    encode_rc,
    euler_to_quat,
    parse_analog,
    parse_attitude,
    parse_multiple,
    parse_rates,
    parse_status_ex,
    switches_problem,
)
from shared.msp_client import MspClient, MspError, MspLinkDown, MspTimeout
from shared.quaternion import attitude_angles
from tests.relay.scripted_fc import ScriptedFc, backend, until

LINEAR = Rates(45.0, (67, 67, 20), (67, 67, 20))
DEFAULT_BF = Rates(60.0, (7, 7, 7), (67, 67, 67))


def test_linear_rates_give_the_linear_angle_mapping() -> None:
    # angle = angle_limit * (us - 1500) / 500 (docs/BETAFLIGHT.md)
    assert rc_map.tilt_us(0.0, 0, LINEAR) == 1500
    assert rc_map.tilt_us(9.0, 0, LINEAR) == 1600
    assert rc_map.tilt_us(-22.5, 1, LINEAR) == 1250
    assert rc_map.tilt_us(90.0, 1, LINEAR) == 2000  # clamped at angle_limit


def test_nonlinear_rates_are_inverted_exactly() -> None:
    for angle in (1.0, 5.0, 20.0, -7.0):
        us = rc_map.tilt_us(angle, 0, DEFAULT_BF)
        x = (us - 1500) / 500
        c, m = 70.0, 670.0
        rate = c * x + (m - c) * x * abs(x)
        assert DEFAULT_BF.angle_limit_deg * rate / m == pytest.approx(angle, abs=0.15)


def test_rates_problems_are_named() -> None:
    assert rc_map.rates_problem(LINEAR) is None
    assert "not ACTUAL" in str(rc_map.rates_problem(Rates(45, (1, 1, 1), (1, 1, 1), rates_type=0)))
    assert "expo" in str(rc_map.rates_problem(Rates(45, (1, 1, 1), (1, 1, 1), expo=(5, 0, 0))))


def test_heading_signs_and_limits() -> None:
    # quadlink heading +90 (counter-clockwise) is Betaflight's compass 270
    assert rc_map.bf_heading(90.0) == 270.0
    assert rc_map.bf_heading(-45.0) == 45.0
    # target clockwise of the vehicle: positive (clockwise) rate, limited
    assert rc_map.heading_rate(10.0, 0.0) == pytest.approx(10.0 * rc_map.HEADING_KP_PER_S)
    assert rc_map.heading_rate(350.0, 10.0) < 0  # the short way round
    assert rc_map.heading_rate(180.0, 0.0) in (rc_map.MAX_YAW_RATE_DPS, -rc_map.MAX_YAW_RATE_DPS)
    assert rc_map.yaw_rate_us(0.0, LINEAR) == 1500
    assert rc_map.yaw_rate_us(20.0, LINEAR) == 1550  # 200 deg/s full stick, linear


def test_channels_layout_and_safe_frame() -> None:
    ch = rc_map.channels(
        power=0.5, angle_x=0, angle_y=0, yaw_rate_dps=None, arm_switch=True, rates=LINEAR
    )
    assert ch == (1500, 1500, 1500, 1500, 2000, 2000, 1500, 1500)  # AETR, AUX1 arm, AUX2 angle
    safe = rc_map.channels(
        power=0.9, angle_x=20, angle_y=20, yaw_rate_dps=30, arm_switch=False, rates=None
    )
    assert safe == (1500, 1500, 1000, 1500, 1000, 2000, 1500, 1500)
    assert rc_map.throttle_us(float("nan")) == 1000
    assert rc_map.throttle_us(-1.0) == 1000 and rc_map.throttle_us(2.0) == 2000


@given(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e6, 1e6),
    st.floats(-1e6, 1e6),
    st.floats(-1e6, 1e6) | st.none(),
    st.booleans(),
)
def test_channels_always_in_range(
    p: float, ax: float, ay: float, yaw: float | None, arm: bool
) -> None:
    ch = rc_map.channels(
        power=p, angle_x=ax, angle_y=ay, yaw_rate_dps=yaw, arm_switch=arm, rates=DEFAULT_BF
    )
    assert len(ch) >= 8 and all(1000 <= c <= 2000 for c in ch)
    assert len(encode_rc(ch)) == 6 + 2 * len(ch)


def test_status_ex_and_arming_flags() -> None:
    # measured layout of Betaflight 4.6 SITL (25 bytes): ARM mode bit set, flags RXLOSS|ARM_SWITCH
    p = bytearray(25)
    struct.pack_into("<I", p, 6, 1)
    p[15] = 0  # no extra mode bytes
    p[16] = 29
    struct.pack_into("<I", p, 17, (1 << 2) | (1 << 28))
    s = parse_status_ex(bytes(p))
    assert s.mode_flags == 1 and s.arming_flag_count == 29
    assert arming_disable_names(s.arming_disable_flags, s.arming_flag_count) == [
        "RXLOSS",
        "ARM_SWITCH",
    ]
    # an older firmware with fewer flags: its top bit is still ARM_SWITCH
    assert arming_disable_names(1 << 24, 25) == ["ARM_SWITCH"]
    with pytest.raises(MspPayloadError):
        parse_status_ex(bytes(10))


def test_attitude_analog_and_rates_payloads() -> None:
    a = parse_attitude(struct.pack("<hhh", 100, -50, 270))
    assert (a.roll_deg, a.pitch_deg, a.yaw_deg) == (10.0, -5.0, 270.0)
    an = parse_analog(struct.pack("<BHHhH", 120, 300, 0, 1234, 1187))
    assert an.voltage_v == pytest.approx(11.87) and an.current_a == pytest.approx(12.34)
    assert parse_analog(struct.pack("<BHHh", 120, 300, 0, 50)).voltage_v == pytest.approx(12.0)
    t = bytearray(24)
    t[0], t[12], t[11], t[2], t[3], t[4], t[22] = 67, 67, 20, 67, 67, 20, 3
    pa = bytearray(30)
    pa[17] = 45
    r = parse_rates(bytes(t), bytes(pa))
    assert r == LINEAR
    with pytest.raises(MspPayloadError):
        parse_rates(bytes(10), bytes(pa))


def test_multiple_msp_request_and_reply() -> None:
    cmds = (MspCmd.ATTITUDE, MspCmd.STATUS_EX, MspCmd.MOTOR)
    assert encode_multiple(cmds) == bytes([108, 150, 104])
    att = struct.pack("<hhh", 100, -50, 270)
    reply = bytes([6]) + att + bytes([0]) + bytes([4]) + b"\xe8\x03\xe8\x03"
    assert parse_multiple(reply, cmds) == {
        MspCmd.ATTITUDE: att,
        MspCmd.STATUS_EX: b"",
        MspCmd.MOTOR: b"\xe8\x03\xe8\x03",
    }
    # Betaflight leaves out what did not fit its reply buffer: those are missing
    assert parse_multiple(bytes([6]) + att, cmds) == {MspCmd.ATTITUDE: att}
    with pytest.raises(MspPayloadError):
        parse_multiple(bytes([6]) + att[:3], cmds)


@given(st.binary(max_size=64))
def test_payload_parsers_never_fail_otherwise(data: bytes) -> None:
    for fn in (parse_attitude, parse_analog, parse_status_ex):
        with contextlib.suppress(MspPayloadError):
            fn(data)
    with contextlib.suppress(MspPayloadError):
        parse_multiple(data, (MspCmd.ATTITUDE, MspCmd.STATUS_EX))
    switches_problem(data)


def test_switch_ranges() -> None:
    ok = bytes([0, 0, 32, 48, 1, 1, 32, 48]) + bytes(72)
    assert switches_problem(ok) is None
    assert "ANGLE on AUX2" in str(switches_problem(bytes([0, 0, 32, 48]) + bytes(76)))
    clash = ok[:8] + bytes([13, 0, 32, 48]) + bytes(68)
    assert "also uses AUX1" in str(switches_problem(clash))


def test_attitude_quaternion_round_trip() -> None:
    w, x, y, z = euler_to_quat(10.0, -5.0, 270.0)  # Betaflight: roll right, nose up, 270
    q = (w, x, y, z)
    ax, ay, heading = attitude_angles(q)
    # quadlink's angle_x is asin of the tilted Y axis, Betaflight's roll an Euler angle:
    # equal to within 0.05 deg at these tilts
    assert ax == pytest.approx(10.0, abs=0.05)
    assert ay == pytest.approx(-5.0, abs=1e-6)
    assert heading == pytest.approx(90.0, abs=1e-6)  # quadlink: counter-clockwise
    assert math.isclose(sum(v * v for v in q), 1.0)


async def test_msp_client_over_a_tcp_serial_url() -> None:
    """A real TCP server plays the controller: replies by cmd, $M! errors, silence, unplug."""
    fc = ScriptedFc({MspCmd.FC_VARIANT: b"BTFL"})  # EEPROM_WRITE: $M!
    fc.respond = lambda f: b"" if f.cmd == MspCmd.ATTITUDE else None  # never answered
    url = await fc.start()
    up = asyncio.Event()
    client: MspClient

    def on_state(s: bool) -> None:  # as BetaflightBackend does
        if s:
            up.set()
        else:
            up.clear()
            client.link_lost()

    link = SerialLink(
        url,
        115200,
        on_frames=lambda fs: client.on_frames(fs),
        on_state=on_state,
        on_written=lambda _t: None,
        decoder=MspDecoder(),
    )
    client = MspClient(link.send)
    task = asyncio.create_task(link.run())
    try:
        await asyncio.wait_for(up.wait(), 5)
        assert await client.request(MspCmd.FC_VARIANT) == b"BTFL"
        with pytest.raises(MspError):
            await client.request(MspCmd.EEPROM_WRITE)
        with pytest.raises(MspTimeout):
            await client.request(MspCmd.ATTITUDE, timeout=0.1)
        # two requests of one command: one at a time, both answered
        a, b = await asyncio.gather(
            client.request(MspCmd.FC_VARIANT), client.request(MspCmd.FC_VARIANT)
        )
        assert a == b == b"BTFL"
        # unplug: the request in flight fails at once, the link comes back by itself
        pending = asyncio.create_task(client.request(MspCmd.ATTITUDE, timeout=5))
        await asyncio.sleep(0.05)
        fc.writers[-1].close()
        with pytest.raises(MspLinkDown):
            await asyncio.wait_for(pending, 2)
        await asyncio.wait_for(up.wait(), 5)
        assert await client.request(MspCmd.FC_VARIANT) == b"BTFL"
        assert link.opens == 2
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        link.close()
        await fc.close()


@pytest.mark.parametrize(
    ("variant", "api", "version", "message"),
    [
        (
            b"BTFL",
            bytes([0, 1, 44]),
            bytes([4, 3, 2]),
            "Betaflight 4.3.2 (MSP API 1.44) is too old",
        ),
        (b"INAV", bytes([0, 2, 5]), bytes([7, 1, 0]), "not Betaflight"),
    ],
)
async def test_fc_setup_refuses_other_or_old_firmware(
    variant: bytes, api: bytes, version: bytes, message: str
) -> None:
    from relay.fc_setup import SetupError, SetupOptions, fc_setup

    fc = ScriptedFc(
        {MspCmd.FC_VARIANT: variant, MspCmd.API_VERSION: api, MspCmd.FC_VERSION: version}
    )
    url = await fc.start()
    said: list[str] = []
    try:
        with pytest.raises(SetupError, match=re.escape(message)):
            await fc_setup(url, 115200, SetupOptions(), said.append)
        assert not said  # nothing was changed or claimed
    finally:
        await fc.close()


async def test_polls_are_one_command_and_the_level_frame_does_not_wait() -> None:
    """The backend against a controller on a real TCP socket (answers as Betaflight 4.6):
    telemetry comes in MSP_MULTIPLE_MSP polls only; the relay's level frame (a FAILSAFE
    setpoint, its watchdog) goes out at once, on an idle link and with an RC frame
    unacknowledged (never on a later RC tick or after an acknowledgement)."""
    from relay.arm_switch import ArmPhase
    from shared.ids import SetpointFlag
    from shared.messages import Setpoint

    fc = ScriptedFc()
    url = await fc.start()
    bf = backend(url)
    task = asyncio.create_task(bf.run())

    arm = int(SetpointFlag.ARM)
    level_us = (1500, 1500)  # roll, pitch centred (the throttle: the relay's landing's)
    try:
        await until(lambda: bf.rates_problem is None)
        bf.on_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, arm))
        await until(lambda: bf.phase == ArmPhase.ARMED)
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm))
        # idle link (the last frame acknowledged): the level frame leaves in on_setpoint
        await until(lambda: bf.rc_acks == bf.rc_frames and bf.rc_last[0] != 1500)
        n = bf.rc_frames
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm | int(SetpointFlag.FAILSAFE)))
        assert bf.rc_frames == n + 1 and bf.rc_last[:2] == level_us
        # back to flying; then a frame in flight whose acknowledgement is held back
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm))
        fc.hold_acks = True
        await until(lambda: bool(fc.held))
        n = bf.rc_frames
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm | int(SetpointFlag.FAILSAFE)))
        assert bf.rc_frames == n + 1, "the level frame waited for an acknowledgement"
        assert bf.rc_last[:2] == level_us
        # still in FAILSAFE: the next frames are paced by the acknowledgements again
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm | int(SetpointFlag.FAILSAFE)))
        assert bf.rc_frames == n + 1, "a repeated FAILSAFE setpoint jumped the pacing"
        fc.release_acks()
        # v3 HOLD (PROTOCOL.md 8): level at the last throttle, its first frame at once
        bf.on_setpoint(Setpoint(0.5, 5.0, 0.0, 0.0, arm))
        n = bf.rc_frames
        bf.on_setpoint(Setpoint(0.5, 0.0, 0.0, 0.0, arm | int(SetpointFlag.HOLD)))
        assert bf.rc_frames == n + 1 and bf.rc_last[:3] == (1500, 1500, 1500)
        # polls: one MSP_MULTIPLE_MSP each, never the single telemetry commands
        assert fc.cmds[MspCmd.MULTIPLE_MSP] >= 1
        assert not any(fc.cmds[c] for c in (MspCmd.ATTITUDE, MspCmd.STATUS_EX, MspCmd.MOTOR))
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        bf.close()
        await fc.close()


async def test_a_crashed_task_ends_the_backend_and_says_which(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A task that dies (here the poller, with a bug) ends run() with its error, the log
    names the task; the RC stream stops with it (Betaflight's own failsafe lands)."""

    fc = ScriptedFc()
    url = await fc.start()
    bf = backend(url)

    async def broken() -> None:
        raise RuntimeError("a bug in the poller")

    bf._poll_once = broken  # type: ignore[method-assign]
    try:
        with pytest.raises(ExceptionGroup) as got:
            await asyncio.wait_for(bf.run(), 10)
        assert got.group_contains(RuntimeError, match="a bug in the poller")
        assert "task bf-poll crashed" in caplog.text
        n = len(fc.rc)
        await asyncio.sleep(0.1)
        assert len(fc.rc) == n, "RC went on after the backend ended"
    finally:
        bf.close()
        await fc.close()


async def test_an_echoed_request_is_never_its_answer() -> None:
    """Issue 20.10: a ``$M<`` frame read back (the wire echoing our request) does not
    answer the request; the real ``$M>`` reply does."""
    from shared.msp import MspDirection, MspFrame

    client = MspClient(lambda _data: True)
    pending = asyncio.create_task(client.request(MspCmd.FC_VARIANT, timeout=2))
    await asyncio.sleep(0)
    client.on_frames([MspFrame(MspDirection.TO_FC, MspCmd.FC_VARIANT, b"")])
    await asyncio.sleep(0.01)
    assert not pending.done() and client.unmatched[MspCmd.FC_VARIANT] == 1
    client.on_frames([MspFrame(MspDirection.FROM_FC, MspCmd.FC_VARIANT, b"BTFL")])
    assert await pending == b"BTFL"


async def test_a_board_without_a_barometer_is_not_armed() -> None:
    """No barometer (MSP_STATUS_EX sensors): no controlled descent on an abort or a link
    loss, so the relay refuses the arm, with its own NO_BARO entry after ARM_REFUSED
    (the ground station names it: shared.bf_arming.HINTS)."""
    from relay.arm_switch import ArmPhase
    from shared.bf_arming import NO_BARO_CODE, flag_name
    from shared.ids import CheckerEvent, SetpointFlag
    from shared.messages import Setpoint

    fc = ScriptedFc()
    fc.sensors = 0b100001  # ACC and GYRO only
    url = await fc.start()
    bf = backend(url, failsafe_duration=120.0)
    task = asyncio.create_task(bf.run())
    try:
        async with asyncio.timeout(5):
            while bf.telemetry.has_baro is not False:  # noqa: ASYNC110
                await asyncio.sleep(0.01)
        bf.on_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, int(SetpointFlag.ARM)))
        assert bf.phase == ArmPhase.REFUSED
        codes = [e[2] for e in bf.checker.entries]
        assert codes[-2:] == [int(CheckerEvent.ARM_REFUSED), NO_BARO_CODE], codes
        assert flag_name(NO_BARO_CODE) == "NO_BARO"
        assert "barometer" in bf.arm.last_refusal
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        bf.close()
        await fc.close()


async def test_a_failsafe_without_altitude_disarms_after_betaflights_landing_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """No fresh altitude (the barometer stopped answering): the relay cannot see a
    touchdown, so its FAILSAFE flies level at the failsafe power and, like Betaflight's
    own AUTO-LAND, disarms after BETAFLIGHT_LANDING_TIME_S (0.6 s here), not after the
    120 s backstop of a landing it can see."""
    import relay.betaflight as rb
    from relay.arm_switch import ArmPhase
    from shared.ids import SetpointFlag
    from shared.messages import Setpoint

    monkeypatch.setattr(rb, "BETAFLIGHT_LANDING_TIME_S", 0.6)
    fc = ScriptedFc()
    url = await fc.start()
    bf = backend(url, failsafe_duration=120.0)
    task = asyncio.create_task(bf.run())

    arm = int(SetpointFlag.ARM)
    try:
        await until(lambda: bf.rates_problem is None, step_s=0.01)
        bf.on_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, arm))
        await until(lambda: bf.phase == ArmPhase.ARMED, step_s=0.01)
        bf.on_setpoint(Setpoint(0.5, 0.0, 0.0, 0.0, arm))
        del fc.answers[MspCmd.ALTITUDE]  # the barometer stops answering
        await asyncio.sleep(0.7)  # the last altitude is stale (> 0.5 s)
        t0 = asyncio.get_running_loop().time()
        bf.on_setpoint(Setpoint(0.5, 0.0, 0.0, 0.0, arm | int(SetpointFlag.FAILSAFE)))
        await until(lambda: bf.landed, within=3.0, step_s=0.01)
        assert asyncio.get_running_loop().time() - t0 >= 0.55
        assert bf.phase != ArmPhase.ARMED
        await until(lambda: not fc.armed, step_s=0.01)  # the switch low reached the controller
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        bf.close()
        await fc.close()
