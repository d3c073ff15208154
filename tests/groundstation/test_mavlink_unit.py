"""The MAVLink endpoint's pure parts: names, translation, the MANUAL_CONTROL pilot, URLs.

pymavlink is the real codec here too: every message built is packed into MAVLink 2 bytes
and parsed back by a second pymavlink instance, as a GCS would.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from groundstation.mavlink_params import (
    MAX_NAME_LEN,
    SHORT_NAMES,
    ParamTable,
    doc_rows,
    mavlink_name,
)
from groundstation.mavlink_pilot import (
    MANUAL_CONTROL_TIMEOUT_S,
    MANUAL_HOLD_S,
    MavlinkPilot,
    mavlink_mapping,
)
from groundstation.mavlink_translate import (
    ALERT,
    CRITICAL,
    INFO,
    Arm,
    Disarm,
    MavCodec,
    ParamRead,
    ParamSet,
    Source,
    Sticks,
    Translator,
    Unsupported,
)
from groundstation.mavlink_udp import MavlinkUrlError, parse_mavlink_url
from onboard.firmware import module_tunables
from relay.betaflight import BF_PARAMS, CONNECTION_PARAMS
from shared.ids import ParamType, SetpointFlag
from shared.messages import ParamInfo
from shared.quaternion import from_axis_angle, mul

from .helpers import REPO

m = pytest.importorskip("pymavlink.dialects.v20.common")


def known_params() -> list[tuple[str, str]]:
    """Every parameter of the project's controller and of the relay's Betaflight backend."""
    out = [(mod.name, t.name) for mod, rows in module_tunables().items() for t in rows]
    out += [("ATTITUDE_CTRL", p.name) for p in BF_PARAMS]
    out += [("CONNECTION", n) for n in CONNECTION_PARAMS]
    return list(dict.fromkeys(out))


# ---------------------------------------------------------------------- names


def test_every_known_parameter_has_a_short_unique_stable_name() -> None:
    known = known_params()
    names = {k: mavlink_name(*k) for k in known}
    assert all(len(n) <= MAX_NAME_LEN and n == n.upper() and n.isascii() for n in names.values())
    quadlink = [
        k for k in known if (k[0], k[1]) not in {("ATTITUDE_CTRL", p.name) for p in BF_PARAMS}
    ]
    assert len({names[k] for k in quadlink}) == len(quadlink)  # one controller: no clash
    bf = [("ATTITUDE_CTRL", p.name) for p in BF_PARAMS] + [
        ("CONNECTION", n) for n in CONNECTION_PARAMS
    ]
    assert len({names[k] for k in bf}) == len(bf)
    assert mavlink_name("ATTITUDE_CTRL", "angle_kp") == "ATC_ANGLE_KP"
    assert mavlink_name("attitude_ctrl", "angle_kp") == "ATC_ANGLE_KP"  # any case of module
    assert mavlink_name("CONNECTION", "failsafe_duration") == "CON_FS_DURATION"
    assert set(SHORT_NAMES) <= set(known), "no spelling for a parameter nobody has"


def test_an_unknown_long_name_is_still_short_and_stable() -> None:
    a = mavlink_name("NEW_MODULE", "a_very_long_parameter_name", 9)
    b = mavlink_name("NEW_MODULE", "a_very_long_parameter_namf", 9)
    assert len(a) == MAX_NAME_LEN and a.startswith("M9_A_VERY_LO") and a != b
    assert a == mavlink_name("NEW_MODULE", "a_very_long_parameter_name", 9)


def test_the_operator_guide_has_the_whole_name_table() -> None:
    doc = (REPO / "docs" / "OPERATOR.md").read_text(encoding="utf-8")
    missing = [row for row in doc_rows(known_params()) if row not in doc]
    assert not missing, "docs/OPERATOR.md lacks:\n" + "\n".join(missing)


def test_param_table_order_and_lookup() -> None:
    t = ParamTable(
        [
            (7, "CONNECTION", [ParamInfo(1, ParamType.F32, 0.3, "failsafe_power")]),
            (
                5,
                "ATTITUDE_CTRL",
                [
                    ParamInfo(1, ParamType.F32, 0.0, "angle_ki"),
                    ParamInfo(0, ParamType.F32, 10.0, "angle_kp"),
                ],
            ),
        ]
    )
    assert [r.name for r in t.rows] == ["ATC_ANGLE_KP", "ATC_ANGLE_KI", "CON_FS_POWER"]
    row = t.by_name(" atc_angle_kp ")
    assert row is not None and row.index == 0 and row.value == 10.0
    assert t.by_index(2) is not None and t.by_index(3) is None and t.by_name("NOPE") is None
    new = t.updated(row, ParamInfo(0, ParamType.F32, 7.5, "angle_kp"))
    assert t.by_name("ATC_ANGLE_KP") == new and t.rows[0].value == 7.5


# ---------------------------------------------------------------------- translator


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def roundtrip(msgs: list[Any]) -> list[Any]:
    """Pack with the vehicle's codec, parse as a GCS would."""
    codec = MavCodec(1)
    gcs = m.MAVLink(None)
    out: list[Any] = []
    for msg in msgs:
        data = codec.encode(msg)
        assert data[0] == 0xFD, "MAVLink 2"
        out += gcs.parse_buffer(data) or []
    return out


def quat_record(q: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"type": "quat", "w": q[0], "x": q[1], "y": q[2], "z": q[3]}


@pytest.mark.parametrize(
    ("axis", "deg", "want"),
    [
        ((1.0, 0.0, 0.0), 10.0, (10.0, 0.0, 0.0)),  # angle_x +: roll right
        ((0.0, 1.0, 0.0), 10.0, (0.0, -10.0, 0.0)),  # angle_y +: pitch forward (nose down)
        ((0.0, 0.0, 1.0), 30.0, (0.0, 0.0, -30.0)),  # heading towards world Y: yaw left
    ],
)
def test_attitude_in_mavlink_frames(
    axis: tuple[float, float, float], deg: float, want: tuple[float, float, float]
) -> None:
    tr = Translator(1, Clock())
    tr.on_record({"type": "attitude", "rate_x": 10.0, "rate_y": 20.0, "rate_z": 30.0})
    att, attq, hud = roundtrip(tr.on_record(quat_record(from_axis_angle(axis, math.radians(deg)))))
    assert att.get_type() == "ATTITUDE" and attq.get_type() == "ATTITUDE_QUATERNION"
    got = (math.degrees(att.roll), math.degrees(att.pitch), math.degrees(att.yaw))
    assert got == pytest.approx(want, abs=1e-4)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx(
        (math.radians(10), -math.radians(20), -math.radians(30)), rel=1e-5
    )
    from groundstation.mavlink_translate import euler_ned

    assert euler_ned((attq.q1, attq.q2, attq.q3, attq.q4)) == pytest.approx(
        (att.roll, att.pitch, att.yaw), abs=1e-5
    )
    assert hud.get_type() == "VFR_HUD" and math.isnan(hud.alt)  # no height reported yet


def test_a_combined_tilt_keeps_roll_and_pitch_apart() -> None:
    q = mul(from_axis_angle((0.0, 0.0, 1.0), 0.5), from_axis_angle((1.0, 0.0, 0.0), 0.2))
    (att, _, _) = roundtrip(Translator(1, Clock()).on_record(quat_record(q)))
    assert att.roll == pytest.approx(0.2, abs=1e-4) and att.yaw == pytest.approx(-0.5, abs=1e-4)


def test_vfr_hud_height_climb_throttle() -> None:
    tr = Translator(1, Clock())
    tr.on_record({"type": "vertical", "height": 1.5, "vz": -0.4, "hover": 0.5, "airborne": True})
    tr.on_record(
        {"type": "setpoint", "power": 0.55, "angle_x": 0, "angle_y": 0, "angle_z": 0, "flags": 1}
    )
    (_, _, hud) = roundtrip(tr.on_record(quat_record((1.0, 0.0, 0.0, 0.0))))
    assert (hud.alt, hud.climb, hud.throttle) == pytest.approx((1.5, -0.4, 55))


def heartbeat_state(tr: Translator) -> tuple[int, bool]:
    hb, sys_status = roundtrip(tr.heartbeat())
    assert hb.type == m.MAV_TYPE_QUADROTOR and hb.autopilot == m.MAV_AUTOPILOT_GENERIC
    assert sys_status.get_type() == "SYS_STATUS"
    return hb.system_status, bool(hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)


def test_heartbeat_follows_the_records() -> None:
    tr = Translator(1, Clock())
    assert heartbeat_state(tr) == (m.MAV_STATE_STANDBY, False)
    tr.on_record({"type": "event", "name": "armed", "detail": "controller confirmed"})
    assert heartbeat_state(tr) == (m.MAV_STATE_ACTIVE, True)
    tr.on_record({"type": "event", "name": "mavlink_hold", "detail": ""})
    assert heartbeat_state(tr) == (m.MAV_STATE_CRITICAL, True)
    tr.on_record({"type": "event", "name": "mavlink_control_back", "detail": ""})
    tr.on_record({"type": "relay_status", "state": "HOLD"})  # protocol v3's link hold
    assert heartbeat_state(tr) == (m.MAV_STATE_CRITICAL, True)
    tr.on_record({"type": "relay_status", "state": "FAILSAFE"})
    assert heartbeat_state(tr) == (m.MAV_STATE_EMERGENCY, True)
    tr.on_record({"type": "relay_status", "state": "LINKED"})
    tr.on_record(
        {"type": "setpoint", "power": 0.5, "angle_x": 0, "angle_y": 0, "angle_z": 0, "flags": 3}
    )
    assert heartbeat_state(tr) == (m.MAV_STATE_EMERGENCY, True)  # our own abort: landing
    tr.on_record({"type": "event", "name": "disarmed", "detail": "disarm"})
    assert heartbeat_state(tr) == (m.MAV_STATE_STANDBY, False)


def test_sys_status_reports_the_link_loss() -> None:
    tr = Translator(1, Clock())
    tr.on_record({"type": "link", "loss_pct": 12.5, "timeouts": 7})
    _, st = roundtrip(tr.heartbeat())
    assert st.drop_rate_comm == 1250 and st.errors_comm == 7


def test_events_become_statustext_with_severities() -> None:
    tr = Translator(1, Clock())
    (t,) = roundtrip(tr.on_record({"type": "event", "name": "failsafe", "detail": "relay #1"}))
    assert t.severity == ALERT and t.text == "failsafe: relay #1" and t.id == 0
    (t,) = roundtrip(tr.on_record({"type": "event", "name": "something_new", "detail": "x"}))
    assert t.severity == INFO
    (t,) = roundtrip(tr.on_record({"type": "event", "name": "disarmed", "detail": "arm_wait"}))
    assert t.text == "disarmed"  # not the setpoint source's name
    (t,) = roundtrip(tr.on_record({"type": "event", "name": "link_lost", "detail": ""}))
    assert t.severity == CRITICAL and t.text == "link_lost"
    (t,) = roundtrip(tr.on_record({"type": "error", "message": "arm refused: power"}))
    assert t.severity == m.MAV_SEVERITY_ERROR
    # the session's arm_failed event repeats its error record: one STATUSTEXT, not two
    assert (
        tr.on_record({"type": "event", "name": "arm_failed", "detail": "arm refused: power"}) == []
    )
    assert not tr.view.armed


@pytest.mark.parametrize("n", [49, 50, 51, 100, 120])
def test_long_statustext_is_chunked(n: int) -> None:
    text = "".join(chr(ord("a") + i % 26) for i in range(n))
    msgs = roundtrip(Translator(1, Clock()).statustext(INFO, text))
    assert "".join(x.text for x in msgs) == text
    if n <= 50:
        assert len(msgs) == 1 and msgs[0].id == 0
    else:
        assert len({x.id for x in msgs}) == 1 and msgs[0].id != 0
        assert [x.chunk_seq for x in msgs] == list(range(len(msgs)))
        assert len(msgs[-1].text) < 50  # the receiver knows the last chunk


def test_the_codec_counts_junk() -> None:
    codec = MavCodec(1)
    good = MavCodec(255).encode(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    assert [x.get_type() for x in codec.decode(good)] == ["HEARTBEAT"]
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF
    assert codec.decode(bytes(corrupt)) == [] and codec.bad >= 1


def gcs_message(msg: Any) -> Any:
    """As it arrives from a GCS (system 255, component 190)."""
    (parsed,) = MavCodec(1).decode(MavCodec(255, 190).encode(msg))
    return parsed


def test_incoming_intents() -> None:
    tr = Translator(1, Clock())
    gcs = Source(255, 190)

    def cmd(command: int, p1: float, p2: float = 0.0, target: int = 1) -> Any:
        return gcs_message(
            m.MAVLink_command_long_message(target, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)
        )

    assert tr.incoming(cmd(400, 1)) == Arm(gcs, False)
    assert tr.incoming(cmd(400, 1, 21196)) == Arm(gcs, True)
    assert tr.incoming(cmd(400, 0)) == Disarm(gcs)
    assert tr.incoming(cmd(520, 1)) == Unsupported(gcs, 520)
    assert tr.incoming(cmd(400, 0, target=2)) is None  # another vehicle's
    mc = gcs_message(m.MAVLink_manual_control_message(1, 500, -2000, 1000, -250, 0))
    assert tr.incoming(mc) == Sticks(gcs, 0.5, -1.0, 1.0, -0.25)
    pr = gcs_message(m.MAVLink_param_request_read_message(1, 1, b"ATC_ANGLE_KP", -1))
    assert tr.incoming(pr) == ParamRead(gcs, "ATC_ANGLE_KP", -1)
    ps = gcs_message(m.MAVLink_param_set_message(1, 1, b"CON_FS_POWER", 0.25, 9))
    it = tr.incoming(ps)
    assert isinstance(it, ParamSet) and it.name == "CON_FS_POWER"
    assert it.value == pytest.approx(0.25)
    assert tr.incoming(gcs_message(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))) is None


# ---------------------------------------------------------------------- the MANUAL_CONTROL pilot

GCS = Source(255, 190)
NO_SESSION: Any = None
"""The pilot's callbacks without a session (the unit tests fly it alone)."""


def pilot_at(clock: Clock) -> MavlinkPilot:
    return MavlinkPilot(mavlink_mapping(30.0), clock=clock)


def fly(p: MavlinkPilot, clock: Clock, seconds: float, z: float, y: float = 0.0) -> Any:
    """MANUAL_CONTROL at 20 Hz and setpoints at 10 Hz for ``seconds``; the last setpoint."""
    sp = None
    for k in range(round(seconds * 20)):
        clock.t += 0.05
        p.manual_control(GCS, 0.0, y, z, 0.0)
        if k % 2:
            cmd = p.command(clock.t)
            assert cmd is not None
            sp = cmd.setpoint
    return sp


def test_arming_rules_are_the_joysticks() -> None:
    clock = Clock()
    p = pilot_at(clock)
    assert p.arm() == ("denied", "no MANUAL_CONTROL: enable the GCS's joystick, power at zero")
    fly(p, clock, 0.5, z=0.5)
    result, why = p.arm()
    assert result == "denied" and "power is not at zero" in why
    fly(p, clock, 0.5, z=0.0, y=0.6)
    assert p.arm() == ("denied", "sticks are not centred")
    fly(p, clock, 0.5, z=0.0)
    assert p.arm() == ("in_progress", "")
    sp = fly(p, clock, 0.5, z=0.0)
    assert sp.armed and sp.power == 0.0
    p.disarm()  # at once, whatever the power
    assert not p.sticks.armed


def test_the_sticks_fly_through_the_mapping() -> None:
    clock = Clock()
    p = pilot_at(clock)
    fly(p, clock, 0.3, z=0.0)
    assert p.arm()[0] == "in_progress"
    p.arm_result(NO_SESSION, True, "")
    sp = fly(p, clock, 3.0, z=0.7, y=1.0)  # right stick full right, thrust 70 %
    assert sp.angle_x == pytest.approx(20.0)  # the default mapping's 20 deg, full deflection
    assert sp.angle_y == 0.0
    assert sp.power == pytest.approx((0.7 - 0.03) / 0.97 * 0.8, abs=1e-6)
    sp = fly(p, clock, 0.2, z=-1.0)  # negative thrust is no power: slews down
    assert sp.power < 0.5


def test_silence_holds_then_lands_and_never_resumes_the_landing() -> None:
    clock = Clock()
    p = pilot_at(clock)
    fly(p, clock, 0.3, z=0.0)
    p.arm()
    p.arm_result(NO_SESSION, True, "")
    fly(p, clock, 2.0, z=0.7, y=0.8)
    power = p.sticks.power
    clock.t += MANUAL_CONTROL_TIMEOUT_S + 0.05
    cmd = p.command(clock.t)
    assert cmd is not None and cmd.source == "mavlink_hold"
    assert (cmd.setpoint.angle_x, cmd.setpoint.angle_y) == (0.0, 0.0)  # never the last stick
    assert cmd.setpoint.power == power and cmd.setpoint.armed
    # sticks back during the hold: they fly again
    sp = fly(p, clock, 0.2, z=0.7, y=0.8)
    assert not p.holding and sp.angle_x > 0.0
    clock.t += MANUAL_CONTROL_TIMEOUT_S + MANUAL_HOLD_S + 0.05
    cmd = p.command(clock.t)
    assert cmd is not None and cmd.source == "mavlink_land" and p.landing
    assert cmd.setpoint.flags == int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)
    assert (cmd.setpoint.angle_x, cmd.setpoint.angle_y) == (0.0, 0.0)
    # MANUAL_CONTROL back: the landing goes on, arming is refused
    sp = fly(p, clock, 0.5, z=0.7, y=0.8)
    assert sp.failsafe and p.arm()[0] == "denied"
    # touchdown (the controller's LANDED_DISARMED, through the session's fault watch)
    p.disarm()
    sp = fly(p, clock, 0.2, z=0.0)
    assert not sp.armed and not p.landing


def test_silence_before_the_controller_confirmed_or_on_the_ground_disarms() -> None:
    clock = Clock()
    p = pilot_at(clock)
    fly(p, clock, 0.3, z=0.0)
    assert p.arm() == ("in_progress", "")
    fly(p, clock, 0.3, z=0.5)  # not confirmed yet: nothing flies (the session holds power 0)
    clock.t += MANUAL_CONTROL_TIMEOUT_S + 0.05
    cmd = p.command(clock.t)
    assert cmd is not None and not cmd.setpoint.armed and not p.landing
    fly(p, clock, 0.3, z=0.0)
    p.arm()
    p.arm_result(NO_SESSION, True, "")
    fly(p, clock, 1.0, z=0.0)  # confirmed, at zero power on the ground
    clock.t += MANUAL_CONTROL_TIMEOUT_S + 0.05
    cmd = p.command(clock.t)
    assert cmd is not None and not cmd.setpoint.armed and not p.holding


def test_one_gcs_flies() -> None:
    clock = Clock()
    p = pilot_at(clock)
    assert p.manual_control(GCS, 0.0, 0.0, 0.0, 0.0)
    assert not p.manual_control(Source(254, 1), 0.0, 1.0, 1.0, 0.0)
    # the first goes silent while disarmed: the next one may take the sticks
    clock.t += MANUAL_CONTROL_TIMEOUT_S + 0.1
    p.command(clock.t)
    assert p.manual_control(Source(254, 1), 0.0, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------- URLs


def test_urls_as_pymavlink_writes_them() -> None:
    u = parse_mavlink_url("udpout:127.0.0.1:14550")
    assert (u.mode, u.addr.host, u.addr.port) == ("udpout", "127.0.0.1", 14550)
    assert parse_mavlink_url("udpin:0.0.0.0:14551").mode == "udpin"
    assert parse_mavlink_url("udp:0.0.0.0:14551").mode == "udpin"  # pymavlink's alias
    assert str(parse_mavlink_url("UDPOUT:localhost:14550")) == "udpout:localhost:14550"
    for bad in ("tcp:127.0.0.1:5760", "udpout:127.0.0.1", "udpout:127.0.0.1:0", "14550", ""):
        with pytest.raises(MavlinkUrlError):
            parse_mavlink_url(bad)


def test_a_missing_extra_names_the_pip_command() -> None:
    from shared.extras import EXTRA_OF, MissingExtra, require

    assert EXTRA_OF["pymavlink"] == "mavlink"
    with pytest.raises(MissingExtra, match=r"pip install 'quadlink\[mavlink\]'"):
        require("pymavlink.no_such_dialect", "mavlink")


# ---------------------------------------------------------------------- the socket


async def test_udpin_answers_the_last_sender_and_udpout_its_gcs() -> None:
    import asyncio
    import socket

    from groundstation.mavlink_udp import MavlinkUdp

    loop = asyncio.get_running_loop()
    got: asyncio.Queue[bytes] = asyncio.Queue()
    ep = MavlinkUdp(parse_mavlink_url("udpin:127.0.0.1:0"), got.put_nowait)
    await ep.open()
    gcs = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    out = MavlinkUdp(parse_mavlink_url("udpout:127.0.0.1:9"), got.put_nowait)
    try:
        assert ep.local is not None
        ep.send(b"before anyone")  # nowhere to send yet: counted, not sent
        assert (ep.sent, ep.unsent) == (0, 1)
        for i, g in enumerate(gcs):
            g.bind(("127.0.0.1", 0))
            g.setblocking(False)
            await loop.sock_sendto(g, b"hello %d" % i, ep.local.pair)
            assert await asyncio.wait_for(got.get(), 5) == b"hello %d" % i
            ep.send(b"answer %d" % i)  # to the last sender
            assert await asyncio.wait_for(loop.sock_recv(g, 100), 5) == b"answer %d" % i
        port = gcs[0].getsockname()[1]
        out = MavlinkUdp(parse_mavlink_url(f"udpout:127.0.0.1:{port}"), got.put_nowait)
        await out.open()
        out.send(b"to the gcs")
        data, addr = await asyncio.wait_for(loop.sock_recvfrom(gcs[0], 100), 5)
        assert data == b"to the gcs"
        await loop.sock_sendto(gcs[1], b"not the gcs", addr)  # a connected socket: dropped
        await loop.sock_sendto(gcs[0], b"reply", addr)  # to where it came from
        assert await asyncio.wait_for(got.get(), 5) == b"reply"
        assert got.empty()
    finally:
        out.close()
        ep.close()
        for g in gcs:
            g.close()


async def test_a_udpin_beyond_loopback_is_warned_about() -> None:
    from groundstation.mavlink import MavlinkEndpoint

    def warning(url: str) -> str | None:
        return MavlinkEndpoint(parse_mavlink_url(url), 1).exposure_warning()

    assert warning("udpin:127.0.0.1:14551") is None
    assert warning("udpout:192.168.1.20:14550") is None  # connected: only the GCS's datagrams
    text = warning("udpin:0.0.0.0:14551")
    assert text is not None and "not authenticated" in text and "udpin:0.0.0.0:14551" in text
