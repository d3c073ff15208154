"""Protocol v3 against the real `relay` on a real pty and loopback UDP (PROTOCOL.md 8):
negotiation both ways, a v2 ground station that sees v2 bytes only, the link hold
(stage 1) and its end in FAILSAFE (stage 2), hold_timeout 1 s."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from pathlib import Path

from shared.frame import Frame
from shared.ids import PROTOCOL_V2, PROTOCOL_V3, Cmd, RelayState, SetpointFlag
from shared.messages import Challenge, Setpoint, f32, from_frame
from tests.relay.conftest import Rig, running_rig
from tests.relay.helpers import Ground
from tests.relay.test_sessions import _rejected

ARM = int(SetpointFlag.ARM)
ARM_HOLD = int(SetpointFlag.ARM | SetpointFlag.HOLD)
ARM_FS = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)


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
