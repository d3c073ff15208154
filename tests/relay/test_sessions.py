"""Protocol v2 sessions against the real `relay` on a real pty and loopback UDP:
freshness, another session's counters, one ground station at a time, takeover."""

from __future__ import annotations

import asyncio
from pathlib import Path

from shared.envelope import Direction, new_nonce, seal, seal_handshake, session_key
from shared.ids import Cmd, Module, RelayState, is_relay_level
from shared.messages import (
    Hello,
    Join,
    JoinResponse,
    MeasurementResponse,
    RequestMeasurement,
    Setpoint,
    encode,
    from_frame,
)
from tests.relay.conftest import Rig, running_rig
from tests.relay.helpers import Ground, http_get
from tests.relay.test_forwarding import metric

ARM = 1


async def _rejected(rig: Rig, reason: str) -> float:
    _, text = await http_get(rig.relay.http, "/metrics")
    name = f'quadlink_relay_datagrams_rejected_total{{reason="{reason}"}}'
    return metric(text, name) if name in text else 0.0


async def _stream(g: Ground, sp: Setpoint, n: int, seq0: int = 0) -> list[bytes]:
    """``n`` setpoints at 10 Hz on an absolute schedule; their frames."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    out = []
    for k in range(n):
        out.append(g.send(sp, seq=seq0 + k))
        await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))
    return out


async def test_held_back_arm_setpoint_is_dropped_as_stale(rig: Rig) -> None:
    """A sealed ARM setpoint captured and withheld longer than max_age never flies."""
    await rig.relay.notify.wait_status("serial=up")
    g = rig.ground
    sent = await _stream(g, Setpoint(0.0), 5)  # disarmed, on the ground
    held = g.sealed(encode(Setpoint(0.0, flags=ARM), 99))  # captured, never delivered
    await asyncio.sleep(1.3)  # the attacker holds it back 1.3 s (> --max-age 1.0)
    g.send_raw(held)
    await g.next_status()  # the relay has handled it by its next status
    await g.next_status()
    assert [f.seq for _, f in rig.pty.frames] == list(range(5))
    assert b"".join(sent) == bytes(rig.pty.raw)  # nothing armed on serial
    assert await _rejected(rig, "stale") == 1


async def test_max_age_option_sets_the_window(tmp_path: Path) -> None:
    async with running_rig(tmp_path, "--max-age", "3") as rig:
        await rig.relay.notify.wait_status("serial=up")
        g = rig.ground
        await _stream(g, Setpoint(0.0), 3)
        held = g.sealed(encode(Setpoint(0.0), 50))
        await asyncio.sleep(1.3)  # within 3 s: still fresh
        g.send_raw(held)
        await rig.pty.wait_frames(4)
        assert rig.pty.frames[-1][1].seq == 50
        assert "max_age 3 s" in rig.relay.log()


async def test_far_future_counter_of_another_session_locks_nobody_out(rig: Rig) -> None:
    """One datagram with a counter an hour ahead (another ground station's clock, or an
    attacker) does not stop a single setpoint of the ground station that is flying."""
    await rig.relay.notify.wait_status("serial=up")
    a = rig.ground
    b = await Ground.open(rig.key, rig.relay.listen)
    try:
        flying = asyncio.create_task(_stream(a, Setpoint(0.02, flags=ARM), 20))
        await asyncio.sleep(0.35)
        hour_us = 3_600_000_000
        frame = encode(Setpoint(0.9, flags=ARM), 7)
        b.handshake(Hello(new_nonce()))  # a second ground station says HELLO
        assert not await b.join()  # ... and is answered BUSY
        other_s = session_key(rig.key, new_nonce(), new_nonce())
        for data in (
            seal(rig.key, Direction.UPLINK, frame, hour_us),  # v1 style: K, an hour ahead
            seal(other_s, Direction.UPLINK, frame, hour_us),  # another session's key
            seal(other_s, Direction.UPLINK, frame, 2**64 - 1),
            seal_handshake(rig.key, Direction.UPLINK, frame),  # a setpoint as a handshake
        ):
            b.send_raw(data)
        sent = await flying
        sent.append(a.send(Setpoint(0.0), seq=20))  # lands and disarms: no failsafe after
        await rig.pty.wait_frames(len(sent))
        assert [f.seq for _, f in rig.pty.frames] == list(range(21))  # every one, in order
        assert await _rejected(rig, "bad_tag") == 3
        assert await _rejected(rig, "not_handshake") == 1
        status = await a.next_status()
        assert status.state != RelayState.FAILSAFE and status.failsafe_count == 0
    finally:
        b.close()


async def test_second_ground_station_busy_then_takes_over(tmp_path: Path) -> None:
    """One session at a time: BUSY while the first flies (nothing of the second on serial,
    the first keeps its status and replies); a takeover once the first has been silent
    for link_timeout, with control handed over like a returning link (3 setpoints)."""
    async with running_rig(tmp_path, "--failsafe-duration", "30") as rig:
        a = rig.ground
        b = await Ground.open(rig.key, rig.relay.listen)
        try:
            await rig.relay.notify.wait_status("serial=up")
            flying = asyncio.create_task(_stream(a, Setpoint(0.3, 0.0, 0.0, 10.0, ARM), 15))
            await asyncio.sleep(0.3)
            assert not await b.join()
            assert b.joins[-1].busy and isinstance(b.joins[-1], JoinResponse)
            assert b.session is None
            # B goes on anyway with the key it would have derived: nothing reaches serial.
            busy = b.joins[-1]
            would_be = session_key(rig.key, busy.nonce_g, busy.nonce_r)
            for k in range(5):
                forged = encode(Setpoint(0.9, flags=ARM), 500 + k)
                b.send_raw(seal(would_be, Direction.UPLINK, forged, k + 1))
            a.send(RequestMeasurement(Module.MPU6050), seq=1000)
            await rig.pty.wait_frames(1)
            asked = [f for _, f in rig.pty.frames if f.seq == 1000]
            async with asyncio.timeout(5):
                while not asked:
                    await rig.pty.wait_frames(len(rig.pty.frames) + 1)
                    asked = [f for _, f in rig.pty.frames if f.seq == 1000]
            rig.pty.write(encode(MeasurementResponse(Module.MPU6050, (1.0,) * 6), 1000))
            await a.wait(
                lambda: any(f.seq == 1000 and not is_relay_level(f.cmd) for _, f in a.frames())
            )
            sent = await flying
            setpoint_seqs = [f.seq for _, f in rig.pty.frames if f.seq < 1000]
            assert setpoint_seqs == list(range(len(sent)))  # A's only: no interleaving
            assert not [f for _, f in b.frames() if not is_relay_level(f.cmd)]  # no reply to B
            assert {f.cmd for _, f in b.frames()} == {Cmd.CHALLENGE, Cmd.JOIN | 0x80}
            assert not b.session_statuses()
            n_a = len(a.session_statuses())
            await a.wait(lambda: len(a.session_statuses()) > n_a)  # A keeps its status
            # A falls silent (armed): FAILSAFE after link_timeout; then B may take over.
            await rig.relay.notify.wait_status("FAILSAFE", within=3)
            assert await b.join()
            assert b.session_statuses()[-1].state == RelayState.FAILSAFE
            n = len(rig.pty.frames)
            await _stream(b, Setpoint(0.3, 0.0, 0.0, 20.0, ARM), 3, seq0=700)
            async with asyncio.timeout(3):
                while 702 not in [f.seq for _, f in rig.pty.frames[n:]]:
                    await rig.pty.wait_frames(len(rig.pty.frames) + 1)
            ours = [
                f.seq for _, f in rig.pty.frames[n:] if not Setpoint.decode_args(f.args).failsafe
            ]
            assert ours == [702]  # the first two held back: the hysteresis of a returning link
            # A's datagrams are of an old session now: never on serial again.
            m = len(rig.pty.frames)
            a.send(Setpoint(0.9, flags=ARM), seq=900)
            await b.next_status()
            assert 900 not in [f.seq for _, f in rig.pty.frames[m:]]
            log = rig.relay.log()
            assert "answered BUSY" in log and "replacing session 1" in log
            _, text = await http_get(rig.relay.http, "/metrics")
            assert metric(text, "quadlink_relay_joins_busy_total") == 1
            assert metric(text, "quadlink_relay_sessions_total") == 2
        finally:
            b.close()


async def test_handshake_limits_against_the_real_relay(rig: Rig) -> None:
    """A replayed JOIN is refused (single use), a flood of HELLOs is rate limited."""
    g = await Ground.open(rig.key, rig.relay.listen)
    try:
        ch = await g.challenge()
        join = g.handshake(Join(ch.nonce_g, ch.nonce_r))
        await g.wait(lambda: any(isinstance(from_frame(f), JoinResponse) for _, f in g.frames()))
        g.send_raw(join)  # replayed: the challenge is gone
        for _ in range(60):  # a burst of HELLOs: at most 20 challenges in a second
            g.handshake(Hello(new_nonce()))
        await rig.ground.next_status()
        await rig.ground.next_status()
        challenges = [f for _, f in g.frames() if f.cmd == Cmd.CHALLENGE]
        assert 19 <= len(challenges) <= 1 + 20 + 2
        assert await _rejected(rig, "unknown_challenge") == 1
        assert await _rejected(rig, "challenge_rate") >= 35
    finally:
        g.close()


async def test_status_and_replies_follow_the_session_to_its_new_address(rig: Rig) -> None:
    """A NAT rebinding: the same session heard from a new source address. Status and
    answers go where the session was last heard from, never to where it used to be."""
    await rig.relay.notify.wait_status("serial=up")
    a = rig.ground
    moved = await Ground.open(rig.key, rig.relay.listen)  # the same ground station, new port
    try:
        moved.session = a.session  # same session key and counters: only the address changed
        moved.send(RequestMeasurement(Module.MPU6050), seq=31)
        await rig.pty.wait_frames(1)
        rig.pty.write(encode(MeasurementResponse(Module.MPU6050, (2.0,) * 6), 31))
        await moved.wait(lambda: any(f.seq == 31 for _, f in moved.frames()))
        n_a = len(a.frames())
        await moved.next_status()
        await moved.next_status()
        assert len(a.frames()) == n_a  # nothing more to the old address
    finally:
        moved.close()
