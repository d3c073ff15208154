"""The link-loss watchdog through the real relay process and a real pty."""

from __future__ import annotations

import asyncio
import itertools
import statistics
from pathlib import Path

from shared.ids import RelayState, SetpointFlag
from shared.messages import Setpoint, f32
from tests.relay.conftest import running_rig

ARM_FS = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)


async def test_failsafe_timing_values_and_landing(tmp_path: Path) -> None:
    async with running_rig(
        tmp_path, "--link-timeout", "0.5", "--failsafe-power", "0.3", "--failsafe-duration", "1.0"
    ) as rig:
        await rig.relay.notify.wait_status("serial=up")
        g, pty = rig.ground, rig.pty
        loop = asyncio.get_running_loop()
        start = loop.time()
        for k in range(5):
            g.send(Setpoint(0.6, 5.0, -3.0, 45.0, 1), seq=k)
            await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))
        await pty.wait_frames(5)
        t_last = pty.frames[4][0]
        # 0.5 s of failsafe at 10 Hz, then the disarm repeated at 10 Hz.
        await pty.wait_frames(5 + 10 + 5, within=5)
        msgs = pty.messages()
        relay_sps = [(t, m) for (t, _), m in zip(pty.frames, msgs, strict=True)][5:]
        fs = [(t, m) for t, m in relay_sps if isinstance(m, Setpoint) and m.flags == ARM_FS]
        disarm = [(t, m) for t, m in relay_sps if isinstance(m, Setpoint) and m.flags == 0]
        assert fs and disarm
        assert [m for _, m in relay_sps[: len(fs)]] == [m for _, m in fs]  # failsafe first
        first_delay = fs[0][0] - t_last
        assert 0.4 <= first_delay <= 0.9, first_delay
        for _, m in fs:
            assert isinstance(m, Setpoint)
            assert m.power == f32(0.6)  # the last commanded power (PROTOCOL.md 7)
            assert m.angle_x == 0.0 and m.angle_y == 0.0
            assert m.angle_z == 45.0
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(fs)]
        assert 0.07 <= statistics.median(gaps) <= 0.13, gaps
        assert 7 <= len(fs) <= 13  # failsafe_duration 1.0 s at 10 Hz
        landed_after = disarm[0][0] - fs[0][0]
        assert 0.8 <= landed_after <= 1.4, landed_after
        for _, m in disarm:
            assert isinstance(m, Setpoint) and m.power == 0.0 and m.flags == 0
        dgaps = [b[0] - a[0] for a, b in itertools.pairwise(disarm)]
        assert 0.07 <= statistics.median(dgaps) <= 0.13, dgaps
        st = await g.next_status()
        assert st.state == RelayState.LANDED and st.failsafe_count == 1
        log = rig.relay.log()
        assert "LINKED -> FAILSAFE" in log and "FAILSAFE -> LANDED" in log


async def test_power_below_failsafe_power_is_kept(tmp_path: Path) -> None:
    async with running_rig(tmp_path, "--failsafe-power", "0.5", "--link-timeout", "0.3") as rig:
        await rig.relay.notify.wait_status("serial=up")
        rig.ground.send(Setpoint(0.2, 0.0, 0.0, -90.0, 1))
        await rig.pty.wait_frames(2)
        m = rig.pty.messages()[1]
        assert isinstance(m, Setpoint)
        assert m.power == f32(0.2) and m.angle_z == -90.0 and m.flags == ARM_FS


async def test_recovery_needs_three_consecutive_setpoints(tmp_path: Path) -> None:
    async with running_rig(tmp_path, "--link-timeout", "0.3", "--failsafe-duration", "30") as rig:
        await rig.relay.notify.wait_status("serial=up")
        g, pty = rig.ground, rig.pty
        g.send(Setpoint(0.5, 0.0, 0.0, 10.0, 1), seq=1)
        await pty.wait_frames(3)  # ours, then failsafe ones
        assert all(isinstance(m, Setpoint) and m.failsafe for m in pty.messages()[1:])
        # One setpoint, then a gap longer than link_timeout: the count starts again.
        g.send(Setpoint(0.4, 0.0, 0.0, 20.0, 1), seq=2)
        await asyncio.sleep(0.45)
        for seq in (3, 4):
            g.send(Setpoint(0.4, 0.0, 0.0, 20.0, 1), seq=seq)
            await asyncio.sleep(0.1)
        ours = [f.seq for _, f in pty.frames if not Setpoint.decode_args(f.args).failsafe]
        assert ours == [1], ours  # none of 2, 3, 4 forwarded yet
        g.send(Setpoint(0.4, 0.0, 0.0, 20.0, 1), seq=5)  # third in a row
        await pty.wait_frames(len(pty.frames) + 1)
        async with asyncio.timeout(3):
            while 5 not in [f.seq for _, f in pty.frames]:
                await pty.wait_frames(len(pty.frames) + 1)
        ours = [f.seq for _, f in pty.frames if not Setpoint.decode_args(f.args).failsafe]
        assert ours == [1, 5]
        n = len(pty.frames)
        g.send(Setpoint(0.0, flags=0), seq=6)  # disarm: silence now writes nothing
        await pty.wait_frames(n + 1)
        await asyncio.sleep(0.6)
        assert len(pty.frames) == n + 1
        assert "FAILSAFE -> LINKED: 3 consecutive setpoints" in rig.relay.log()


async def test_landed_hands_back_only_after_three(tmp_path: Path) -> None:
    async with running_rig(tmp_path, "--link-timeout", "0.2", "--failsafe-duration", "0.2") as rig:
        await rig.relay.notify.wait_status("serial=up")
        g, pty = rig.ground, rig.pty
        g.send(Setpoint(0.5, flags=1), seq=1)
        async with asyncio.timeout(5):
            while not any(not Setpoint.decode_args(f.args).armed for _, f in pty.frames[1:]):
                await pty.wait_frames(len(pty.frames) + 1)
        loop = asyncio.get_running_loop()
        start = loop.time()
        for k in range(3):
            g.send(Setpoint(0.02, flags=1), seq=10 + k)
            await asyncio.sleep(max(0.0, start + (k + 1) * 0.08 - loop.time()))
        async with asyncio.timeout(3):
            while 12 not in [f.seq for _, f in pty.frames]:
                await pty.wait_frames(len(pty.frames) + 1)
        seqs = [f.seq for _, f in pty.frames]
        assert 10 not in seqs and 11 not in seqs
        assert "LANDED -> LINKED" in rig.relay.log()


async def test_disarm_during_failsafe_is_forwarded_at_once(tmp_path: Path) -> None:
    """One disarm on a marginal link gets through: no 3-setpoint hysteresis for a kill."""
    async with running_rig(tmp_path, "--link-timeout", "0.3", "--failsafe-duration", "30") as rig:
        await rig.relay.notify.wait_status("serial=up")
        g, pty = rig.ground, rig.pty
        g.send(Setpoint(0.5, 0.0, 0.0, 10.0, 1), seq=1)
        await pty.wait_frames(3)  # ours, then the relay's failsafe setpoints
        assert all(isinstance(m, Setpoint) and m.failsafe for m in pty.messages()[1:])
        n = len(pty.frames)
        g.send(Setpoint(0.0, flags=0), seq=7)  # one kill, alone
        async with asyncio.timeout(3):
            while 7 not in [f.seq for _, f in pty.frames]:
                await pty.wait_frames(len(pty.frames) + 1)
        t_kill = next(t for t, f in pty.frames if f.seq == 7)
        # From then on only disarms: the relay's failsafe setpoints end with the kill.
        await pty.wait_frames(len(pty.frames) + 3)
        after = [m for (t, _), m in zip(pty.frames, pty.messages(), strict=True) if t >= t_kill]
        assert all(isinstance(m, Setpoint) and not m.armed for m in after), after
        assert len(pty.frames) > n
        await g.wait(lambda: any(s.state == RelayState.LANDED for _, s in g.statuses()))
        assert "FAILSAFE -> LANDED: disarm from the ground station" in rig.relay.log()
