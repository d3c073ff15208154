"""Protocol v3 against the real `relay` on a real pty and loopback UDP (PROTOCOL.md 8):
negotiation both ways, a v2 ground station that sees v2 bytes only, the link hold
(stage 1) and its end in FAILSAFE (stage 2), hold_timeout 1 s."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
from collections.abc import AsyncIterator
from pathlib import Path

from shared.frame import Frame
from shared.ids import (
    PROTOCOL_V2,
    PROTOCOL_V3,
    Cmd,
    PlayerState,
    RelayState,
    SetpointFlag,
    Status,
    VerticalMode,
)
from shared.messages import (
    Ack,
    Challenge,
    ErrorResponse,
    Heartbeat,
    Message,
    Setpoint,
    TableChunk,
    TableChunkResponse,
    TableLoad,
    TableStart,
    TableStartResponse,
    f32,
    from_frame,
)
from shared.onboard_table import encode_rows, setpoint_row, table_digest
from tests.relay.conftest import Rig, running_rig
from tests.relay.helpers import Ground
from tests.relay.test_sessions import _rejected

ARM = int(SetpointFlag.ARM)
ARM_HOLD = int(SetpointFlag.ARM | SetpointFlag.HOLD)
ARM_FS = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)
HEIGHT_SP = Setpoint(1.0, 5.0, 0.0, 12.5, ARM, VerticalMode.HEIGHT, 3.0)


def _challenges(g: Ground) -> list[Challenge]:
    return [m for _, f in g.frames() if isinstance(m := from_frame(f), Challenge)]


async def _join(g: Ground, rig: Rig) -> None:
    """Join, retrying BUSY (at the next status of the rig's own ground station) while
    that session is still live (it goes quiet link_timeout after its last datagram)."""
    for _ in range(6):
        if await g.join():
            return
        await rig.ground.next_status()
    raise AssertionError("BUSY for too long")


async def test_negotiation_v2_and_v3_with_the_real_relay(rig: Rig) -> None:
    """The rig's v2 ground station got a 32-byte CHALLENGE and 26-byte statuses in a v2
    session; a v3 ground station gets the version echoed and a v3 session (-v3 key)."""
    v2 = rig.ground
    ch2 = [f for _, f in v2.frames() if f.cmd == Cmd.CHALLENGE]
    assert [len(f.args) for f in ch2] == [32]
    assert all(len(f.args) == 26 for _, f in v2.frames() if f.cmd == Cmd.RELAY_STATUS)
    assert v2.session is not None and v2.session.version == PROTOCOL_V2
    assert "session 1 (v2) started" in rig.relay.log()
    v2.send(Setpoint(0.0, flags=int(SetpointFlag.HOLD)), seq=7)  # HOLD is the relay's own
    await v2.next_status()
    assert 7 not in [f.seq for _, f in rig.pty.frames]
    assert await _rejected(rig, "bad_value") == 1  # as in v2: a reserved bit, dropped
    v2.send(TableLoad(len(TABLE), table_digest(TABLE)), seq=8)  # v3 only: unknown in v2
    await v2.next_status()
    assert not [f for _, f in v2.frames() if f.base_cmd == Cmd.TABLE_LOAD]
    assert await _rejected(rig, "unknown_cmd") == 1
    v2.send(HEIGHT_SP, seq=9)  # SETPOINT_V is v3's too: unknown in v2, never flown
    await v2.next_status()
    assert 9 not in [f.seq for _, f in rig.pty.frames]
    assert await _rejected(rig, "unknown_cmd") == 2
    v3 = await Ground.open(rig.key, rig.relay.listen, version=PROTOCOL_V3)
    try:
        await _join(v3, rig)
        assert v3.session is not None and v3.session.version == PROTOCOL_V3
        assert {c.version for c in _challenges(v3)} == {PROTOCOL_V3}
        assert v3.session_statuses()  # opened with the -v3 session key
        assert "session 2 (v3) started" in rig.relay.log()
    finally:
        v3.close()


@contextlib.asynccontextmanager
async def v3_rig(tmp_path: Path, *extra: str) -> AsyncIterator[tuple[Rig, Ground]]:
    """The rig with ``--hold-timeout 1`` and a v3 ground station joined (not the rig's)."""
    async with running_rig(tmp_path, "--hold-timeout", "1", *extra, join=False) as rig:
        g = await Ground.open(rig.key, rig.relay.listen, version=PROTOCOL_V3)
        try:
            assert await g.join()
            await rig.relay.notify.wait_status("serial=up")
            yield rig, g
        finally:
            g.close()


async def test_setpoint_v_is_forwarded_byte_for_byte_in_a_v3_session(tmp_path: Path) -> None:
    async with v3_rig(tmp_path) as (rig, g):
        want = g.send(HEIGHT_SP, seq=5)
        async with asyncio.timeout(5):  # the frame exactly, among what else the relay writes
            while want not in bytes(rig.pty.raw):
                await rig.pty.wait_bytes(len(rig.pty.raw) + 1)


def _own(pty_frames: list[tuple[float, Frame]], flags: int) -> list[tuple[float, Setpoint]]:
    out = []
    for t, f in pty_frames:
        sp = Setpoint.decode_args(f.args)
        if sp.flags == flags:
            out.append((t, sp))
    return out


async def test_hold_resume_and_a_disarm_during_a_hold(tmp_path: Path) -> None:
    """v3 through the real process: HOLD (level, last power and heading, 10 Hz) after
    link_timeout; the first fresh setpoint resumes at once; a disarm during the next
    hold reaches serial at once and nothing armed follows it."""
    async with v3_rig(tmp_path) as (rig, g):
        pty = rig.pty
        t_last = time.monotonic()
        g.send(Setpoint(0.5, 3.0, 0.0, 45.0, ARM), seq=1)
        await pty.wait_frames(4)  # ours, then HOLD setpoints
        holds = _own(pty.frames, ARM_HOLD)
        assert holds and all(sp == Setpoint(f32(0.5), 0.0, 0.0, 45.0, ARM_HOLD) for _, sp in holds)
        assert holds[0][0] - t_last >= 0.45
        st = await g.next_status()
        assert st.state == RelayState.HOLD and st.hold is not None
        assert st.hold.hold_count == 1 and st.hold.hold_timeout_ms == 1000
        g.send(Setpoint(0.5, 0.0, 2.0, 45.0, ARM), seq=2)  # resumes at once
        async with asyncio.timeout(3):
            while 2 not in [f.seq for _, f in pty.frames]:
                await pty.wait_frames(len(pty.frames) + 1)
        await g.wait(lambda: "state HOLD -> LINKED: setpoint after a hold of" in rig.relay.log())
        n = len(pty.frames)
        await pty.wait_frames(n + 2)  # the second hold
        assert Setpoint.decode_args(pty.frames[-1][1].args).hold
        g.send(Setpoint(0.0, flags=0), seq=3)  # a disarm during the hold
        async with asyncio.timeout(3):
            while 3 not in [f.seq for _, f in pty.frames]:
                await pty.wait_frames(len(pty.frames) + 1)
        i = [f.seq for _, f in pty.frames].index(3)
        assert not any(Setpoint.decode_args(f.args).armed for _, f in pty.frames[i:])
        st = await g.next_status()
        assert st.state == RelayState.LINKED and st.failsafe_count == 0


async def test_a_hold_becomes_failsafe_after_hold_timeout(tmp_path: Path) -> None:
    async with v3_rig(tmp_path) as (rig, g):
        pty = rig.pty
        g.send(Setpoint(0.6, 0.0, 0.0, -30.0, ARM), seq=1)
        async with asyncio.timeout(5):
            while not _own(pty.frames, ARM_FS):
                await pty.wait_frames(len(pty.frames) + 1)
        t0 = pty.frames[0][0]
        holds, fs = _own(pty.frames, ARM_HOLD), _own(pty.frames, ARM_FS)
        assert 8 <= len(holds) <= 11  # 1 s of HOLD at 10 Hz
        assert 1.4 <= fs[0][0] - t0 <= 1.5 + 0.3  # link_timeout 0.5 + hold_timeout 1
        assert fs[0][1] == Setpoint(f32(0.6), 0.0, 0.0, -30.0, ARM_FS)
        st = await g.next_status()
        assert st.state == RelayState.FAILSAFE and st.failsafe_count == 1
        assert st.hold is not None and st.hold.hold_ms == 1000


# ---------------------------------------------------------------------- tables onboard


TABLE = encode_rows(
    [
        setpoint_row(0.6, Setpoint(0.5, 0.0, 0.0, 10.0, ARM)),
        setpoint_row(1.4, Setpoint(0.55, 4.0, 0.0, 10.0, ARM)),
    ]
)


async def _ask(g: Ground, msg: Message, seq: int) -> Message:
    """A relay-level request of the v3 session and the relay's answer to it."""
    g.send(msg, seq=seq)

    def answer() -> Message | None:
        for _, f in g.frames():
            if f.is_response and f.seq == seq and f.base_cmd == msg.cmd:
                return from_frame(f)
        return None

    await g.wait(lambda: answer() is not None, 3.0)
    got = answer()
    assert got is not None
    return got


async def _upload_and_start(g: Ground) -> TableStartResponse:
    digest = table_digest(TABLE)
    assert await _ask(g, TableLoad(len(TABLE), digest), 10) == Ack(Cmd.TABLE_LOAD)
    half = len(TABLE) // 2
    assert await _ask(g, TableChunk(0, TABLE[:half]), 11) == TableChunkResponse(half)
    assert await _ask(g, TableChunk(0, TABLE[:half]), 12) == TableChunkResponse(half)  # dup
    assert await _ask(g, TableChunk(half, TABLE[half:]), 13) == TableChunkResponse(len(TABLE))
    started = await _ask(g, TableStart(digest), 14)
    assert isinstance(started, TableStartResponse), started
    return started


async def _heartbeats(g: Ground, seconds: float, seq0: int = 100) -> None:
    loop = asyncio.get_running_loop()
    start = loop.time()
    for k in range(round(seconds * 10)):
        g.send(Heartbeat(), seq=seq0 + k)
        await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))


def _table_frames(pty_frames: list[tuple[float, Frame]]) -> list[tuple[float, Setpoint]]:
    return [(t, sp) for t, sp in _own(pty_frames, ARM) if sp.power > 0.4]


async def test_table_upload_refusals_then_play_through_a_short_supervision_gap(
    tmp_path: Path,
) -> None:
    """Upload (a duplicated chunk, a bad hash refused and the upload dropped), play: the
    rows on serial at 10 Hz on the relay's own schedule, row reports in the status; 0.8 s
    without heartbeats (a hold shorter than hold_timeout 1 s): the table goes on; its
    end: the relay disarms."""
    async with v3_rig(tmp_path) as (rig, g):
        g.send(Setpoint(0.0, 0.0, 0.0, 10.0, ARM), seq=1)  # armed at zero power
        await rig.pty.wait_frames(1)
        digest = table_digest(TABLE)
        assert await _ask(g, TableLoad(len(TABLE), digest), 2) == Ack(Cmd.TABLE_LOAD)
        assert await _ask(g, TableChunk(0, TABLE), 3) == TableChunkResponse(len(TABLE))
        refused = await _ask(g, TableStart(bytes(32)), 4)  # not the hash announced
        assert refused == ErrorResponse(Cmd.TABLE_START, Status.BAD_ARGS)
        assert await _ask(g, TableStart(digest), 5) == ErrorResponse(
            Cmd.TABLE_START, Status.NOT_ALLOWED
        )  # the refused upload is gone
        n = len(rig.pty.frames)
        started = await _upload_and_start(g)
        assert started == TableStartResponse(2, 2000)
        await _heartbeats(g, 0.8)
        await asyncio.sleep(0.8)  # the stimulus: 0.8 s without heartbeats
        await _heartbeats(g, 0.6, seq0=200)
        async with asyncio.timeout(5):
            while not any(sp.flags == 0 for _, sp in _own(rig.pty.frames[n:], 0)):
                await rig.pty.wait_frames(len(rig.pty.frames) + 1)
        played = _table_frames(rig.pty.frames[n:])
        assert 18 <= len(played) <= 21  # 2 s at 10 Hz, through the gap
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(played)]
        assert max(gaps) < 0.25
        assert not _own(rig.pty.frames[n:], ARM_HOLD) and not _own(rig.pty.frames[n:], ARM_FS)
        statuses = [s.hold for s in g.session_statuses() if s.hold is not None]
        assert {h.row for h in statuses if h.player == PlayerState.PLAYING} <= {0, 1}
        assert any(s.hold_count >= 1 for s in statuses)  # the supervision hold
        st = await g.next_status()
        assert st.hold is not None and st.hold.player == PlayerState.DONE
        assert st.failsafe_count == 0


async def test_abort_during_play_and_supervision_lost_mid_table(tmp_path: Path) -> None:
    """A ground-station setpoint (the abort's FAILSAFE) stops the table at once and is
    forwarded; a second table with no heartbeats for the whole hold: FAILSAFE (land)
    after link_timeout + hold_timeout, the player stopped."""
    async with v3_rig(tmp_path) as (rig, g):
        g.send(Setpoint(0.0, 0.0, 0.0, 10.0, ARM), seq=1)
        await rig.pty.wait_frames(1)
        await _upload_and_start(g)
        await _heartbeats(g, 0.3)
        g.send(Setpoint(0.5, 0.0, 0.0, 10.0, ARM_FS), seq=50)  # abort = land
        async with asyncio.timeout(3):
            while 50 not in [f.seq for _, f in rig.pty.frames]:
                await rig.pty.wait_frames(len(rig.pty.frames) + 1)
        i = [f.seq for _, f in rig.pty.frames].index(50)
        assert not _table_frames(rig.pty.frames[i + 1 :])
        st = await g.next_status()
        assert st.hold is not None and st.hold.player == PlayerState.STOPPED
        # control back (3 setpoints, the gs's own FAILSAFE set none: LINKED), a new table
        for seq in (51, 52, 53):
            g.send(Setpoint(0.0, 0.0, 0.0, 10.0, ARM), seq=seq)
        await g.wait(lambda: "table stopped" in rig.relay.log())
        await _upload_and_start(g)
        n = len(rig.pty.frames)
        t0 = time.monotonic()
        async with asyncio.timeout(5):  # no heartbeat at all from now on
            while not _own(rig.pty.frames[n:], ARM_FS):
                await rig.pty.wait_frames(len(rig.pty.frames) + 1)
        fs = _own(rig.pty.frames[n:], ARM_FS)
        assert 1.3 <= fs[0][0] - t0 <= 1.5 + 0.4  # 0.5 + 1.0 s
        st = await g.next_status()
        assert st.state == RelayState.FAILSAFE
        assert st.hold is not None and st.hold.player == PlayerState.STOPPED
        assert "supervision lost" in rig.relay.log()
