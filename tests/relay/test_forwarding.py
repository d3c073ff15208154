"""End to end: the `relay` script, a real pty and real UDP on loopback."""

from __future__ import annotations

import asyncio
import os
import re
import struct
import sys
import time
from pathlib import Path

from shared.envelope import Direction, generate_key, seal
from shared.frame import MAGIC_BYTES, Frame, encode_frame
from shared.ids import Cmd, Module, RelayState, is_relay_level
from shared.messages import (
    CurrOutput,
    Hello,
    Join,
    ListParam,
    MeasurementResponse,
    RelayStatus,
    RequestMeasurement,
    SetConfig,
    Setpoint,
    encode,
)
from tests.relay.conftest import Rig, base_args, running_rig
from tests.relay.helpers import Ground, Pty, RelayProc, http_get, make_key


def metric(text: str, name: str) -> float:
    m = re.search(rf"^{re.escape(name)} ([0-9.e+-]+)$", text, re.M)
    assert m, f"{name} not in metrics"
    return float(m.group(1))


async def healthcheck(hostport: str) -> int:
    env = dict(os.environ, QUADLINK_RELAY_HTTP=hostport)
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "relay.healthcheck", env=env, stderr=asyncio.subprocess.DEVNULL
    )
    return await asyncio.wait_for(proc.wait(), 10)


async def serial_up(rig: Rig) -> None:
    await rig.relay.notify.wait_status("serial=up")


async def test_forwarding_is_byte_exact(rig: Rig) -> None:
    await serial_up(rig)
    frames = [
        rig.ground.send(Setpoint(0.0, 0.0, 0.0, 12.5, 1), seq=1),
        rig.ground.send(RequestMeasurement(Module.MPU6050), seq=2),
        rig.ground.send(SetConfig.f32(Module.ATTITUDE_CTRL, 3, 1.25), seq=3),
        rig.ground.send(ListParam(Module.ATTITUDE_CTRL, 4), seq=4),
        rig.ground.send(CurrOutput(Module.PWM_OUT), seq=65535),
    ]
    want = b"".join(frames)
    got = await rig.pty.wait_bytes(len(want))
    assert got == want


async def test_every_rejection_is_counted_and_never_on_serial(rig: Rig) -> None:
    await serial_up(rig)
    g = rig.ground
    good = encode(RequestMeasurement(Module.IMU_HORIZON), 9)
    assert g.session is not None
    sealed = g.sealed(good)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    bad_len = bytearray(sealed)
    bad_len[4] += 1
    bad_magic = bytearray(sealed)
    bad_magic[0] ^= 0x01
    bad_tag = bytearray(sealed)
    bad_tag[-1] ^= 0x01
    power_too_high = encode_frame(
        Frame(int(Cmd.SETPOINT), 0, 0, struct.pack("<ffffB", 2.0, 0, 0, 0, 1))
    )
    junk = [
        (b"\x00" * 5, "bad_size"),
        (b"\x00" * 2000, "bad_size"),
        (bytes(bad_magic), "bad_magic"),
        (bytes(bad_len), "bad_length"),
        (bytes(bad_tag), "bad_tag"),
        (seal(g.session.key, Direction.DOWNLINK, good, 10**9), "bad_tag"),  # direction
        (seal(generate_key(), Direction.UPLINK, good, 10**9), "bad_tag"),  # key
        (seal(rig.key, Direction.UPLINK, good, 10**9), "bad_tag"),  # K instead of S
        (g.sealed(encode(Hello(bytes(16)))), "handshake_in_session"),
        (
            seal(rig.key, Direction.UPLINK, encode(Join(bytes(16), bytes(16))), 0),
            "unknown_challenge",
        ),
        (
            seal(rig.key, Direction.UPLINK, encode(RelayStatus(RelayState.LINKED, True)), 0),
            "not_handshake",
        ),
        (g.sealed(bytes(bad_crc)), "bad_crc"),
        (g.sealed(encode_frame(Frame(0x33))), "unknown_cmd"),
        (g.sealed(encode_frame(Frame(int(Cmd.RESET), 0, 1))), "bad_status"),
        (g.sealed(encode_frame(Frame(int(Cmd.CURR_OUTPUT)))), "short_args"),
        (g.sealed(power_too_high), "bad_value"),
        # HOLD is relay -> controller only: from a ground station it is a bad value, as in v2
        (g.sealed(encode(Setpoint(0.5, flags=0x05))), "bad_value"),
        (g.sealed(encode(MeasurementResponse(2, (1.0,)))), "unexpected_response"),
    ]
    g.send_raw(sealed)  # the only good one
    g.send_raw(sealed)  # replay of it
    g.send_raw(g.sealed(good, counter=1))  # old counter
    for data, _ in junk:
        g.send_raw(data)
    stale = g.sealed(good)  # held back 1.3 s: stale (counter above all others)
    await asyncio.sleep(1.3)  # the hold-back itself: the relay's clock must move
    g.send_raw(stale)
    expected: dict[str, int] = {"replay": 2, "stale": 1}
    for _, kind in junk:
        expected[kind] = expected.get(kind, 0) + 1
    async with asyncio.timeout(5):
        while True:
            _, text = await http_get(rig.relay.http, "/metrics")
            total = sum(
                metric(text, f'quadlink_relay_datagrams_rejected_total{{reason="{k}"}}')
                for k in expected
                if f'reason="{k}"' in text
            )
            if total >= sum(expected.values()):
                break
            await asyncio.sleep(0.05)
    for kind, n in expected.items():
        assert metric(text, f'quadlink_relay_datagrams_rejected_total{{reason="{kind}"}}') == n
    assert metric(text, "quadlink_relay_datagrams_accepted_total") == 2  # JOIN + good
    status = await g.next_status()
    assert status.rx_rejected == sum(expected.values())
    assert bytes(rig.pty.raw) == good
    # The flood of warnings is one summary line, not one per datagram.
    assert 1 <= rig.relay.log().count("rejected datagrams") <= 2  # not one per datagram


async def test_downlink_is_sealed_and_byte_exact(rig: Rig) -> None:
    await serial_up(rig)
    g = rig.ground
    g.send(RequestMeasurement(Module.MPU6050), seq=77)
    g.send(RequestMeasurement(Module.MPU6050), seq=78)
    await rig.pty.wait_frames(2)
    answer = encode(MeasurementResponse(Module.MPU6050, (0.1, 0.2, 0.3, 0.0, 0.0, 1.0)), 77)
    answer2 = encode(MeasurementResponse(Module.MPU6050, (0.1, 0.2, 0.3, 0.0, 0.0, 1.0)), 78)
    unasked = encode(MeasurementResponse(Module.MPU6050, (9.0,)), 79)
    # Garbage and a corrupted frame on the serial side do not hide the good ones.
    corrupt = bytearray(answer)
    corrupt[12] ^= 0xFF
    spoofed_status = encode(RelayStatus(RelayState.LINKED, True))
    rig.pty.write(b"\x00\xff" + MAGIC_BYTES + bytes(corrupt) + answer + b"noise" + spoofed_status)
    rig.pty.write(unasked + answer + answer2)  # nobody asked for 79, 77 was answered

    def answers() -> list[Frame]:
        return [f for _, f in g.frames() if not is_relay_level(f.cmd)]

    await g.wait(lambda: len(answers()) >= 2)
    assert [encode_frame(f) for f in answers()] == [answer, answer2]
    assert g.bad == 0
    session = [c for c in g.down_counters if c]  # after CHALLENGE and JOIN's answer (0)
    assert g.down_counters[:2] == [0, 0] and session == sorted(set(session))  # rising
    # The spoofed RELAY_STATUS from the serial side never reaches the ground station.
    await asyncio.sleep(0.1)
    assert all(s.serial_rx_frames <= 3 for _, s in g.statuses())


async def test_join_answered_at_once_with_a_status_and_then_twice_a_second(
    tmp_path: Path,
) -> None:
    async with running_rig(tmp_path, join=False) as rig:
        g = rig.ground
        t0 = time.monotonic()
        assert await g.join(within=2)
        assert time.monotonic() - t0 < 0.3
        first = g.session_statuses()[0]
        assert first.state == RelayState.LINKED
        await asyncio.sleep(2.2)
        times = [t for t, _ in g.statuses() if t > t0 + 0.05]
        assert 3 <= len(times) <= 6, times
        # Silence while disarmed: back to WAITING.
        assert g.statuses()[-1][1].state == RelayState.WAITING
        assert rig.pty.raw == b""


async def test_dial_mode_sends_status_to_peer_from_start(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    pty = Pty(tmp_path / "fc")
    peer = await Ground.open(key)
    relay = await RelayProc.start(
        tmp_path, *base_args(tmp_path, key_path), "--peer", f"127.0.0.1:{peer.addr[1]}"
    )
    try:
        t0 = time.monotonic()
        await peer.wait(lambda: len(peer.statuses()) >= 3, within=5)
        assert time.monotonic() - t0 < 2.5
        assert peer.statuses()[0][1].state == RelayState.WAITING
        assert set(peer.down_counters) == {0}  # pre-session: sealed with K, counter 0
        # The peer answers from the address it was dialled at: it is the ground station.
        peer.relay = relay.listen
        assert await peer.join()
        assert peer.session_statuses()[-1].state == RelayState.LINKED
        n = len(peer.statuses())
        await peer.wait(lambda: len(peer.statuses()) >= n + 2, within=3)
        assert peer.down_counters[-2:] != [0, 0]  # in a session: sealed with S
        assert relay.log().count("dial mode") == 1
    finally:
        await relay.stop()
        peer.close()
        pty.close()


async def test_healthz_and_metrics(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    try:
        code, body = await http_get(relay.http, "/healthz")  # no device yet
        assert code == 503 and '"serial_up": false' in body
        assert await healthcheck(relay.http) == 1  # the container's HEALTHCHECK command
        pty = Pty(tmp_path / "fc")
        await relay.notify.wait_status("serial=up", within=3)
        code, body = await http_get(relay.http, "/healthz")
        assert code == 200 and '"serial_up": true' in body
        assert await healthcheck(relay.http) == 0
        g = await Ground.open(key, relay.listen)
        assert await g.join()
        g.send(Setpoint(0.0, flags=1))
        await pty.wait_frames(1)
        _, text = await http_get(relay.http, "/metrics")
        for name in (
            "quadlink_relay_datagrams_accepted_total 2",
            "quadlink_relay_sessions_total 1",
            "quadlink_relay_serial_up 1",
            "quadlink_relay_state 1",
            'quadlink_relay_serial_frames_total{direction="uplink"} 1',
            "quadlink_relay_failsafe_total 0",
            'quadlink_relay_forward_latency_seconds_bucket{le="+Inf"} 1',
        ):
            assert name in text, name
        g.close()
        pty.close()
    finally:
        await relay.stop()


async def test_insecure_accepts_bare_frames_with_a_warning(tmp_path: Path) -> None:
    pty = Pty(tmp_path / "fc")
    relay = await RelayProc.start(
        tmp_path,
        "--serial",
        str(tmp_path / "fc"),
        "--listen",
        "127.0.0.1:0",
        "--insecure",
    )
    try:
        await relay.notify.wait_status("serial=up")
        g = await Ground.open(None, relay.listen)
        frame = g.send(Setpoint(0.0, flags=0))
        assert await pty.wait_bytes(len(frame)) == frame
        g.send(Hello(bytes(16)))  # no sessions: answered with a bare status
        await g.wait(lambda: len(g.statuses()) >= 1)
        assert "WARNING" in relay.log() and "INSECURE" in relay.log()
        g.close()
    finally:
        await relay.stop()
        pty.close()


async def test_garbage_flood_does_not_stop_valid_setpoints(rig: Rig) -> None:
    await serial_up(rig)
    g = rig.ground
    loop = asyncio.get_running_loop()
    junk = [b"\x57\xc9\xb7\xa5" + bytes(40), bytes(range(64)), b"x" * 600]
    sent: list[bytes] = []
    start = loop.time()
    for k in range(25):  # 2.5 s of 10 Hz setpoints, ~2000 junk datagrams between each
        sent.append(g.send(Setpoint(0.2, 0.0, 0.0, float(k), 1), seq=k))
        for i in range(200):
            g.send_raw(junk[i % 3])
            if i % 50 == 0:
                await asyncio.sleep(0)
        await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))
    sent.append(g.send(Setpoint(0.0), seq=99))  # disarm: no failsafe afterwards
    await rig.pty.wait_frames(len(sent))
    assert [encode_frame(f) for _, f in rig.pty.frames] == sent
    status = await g.next_status()
    assert status.failsafe_count == 0
    assert status.rx_rejected >= 4000
