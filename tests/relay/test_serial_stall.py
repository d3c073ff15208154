"""A controller that stops reading for 3 s, against the real `relay` on a
real pty: nothing armed that is older than the freshness window is flown after the
stall, and a disarm sent during the stall arrives first.

The stall is the controller's side pushing back, as a busy or stuck USB CDC device
does (its driver's buffer fills and writes stop being accepted): the test turns on
IXON on the pty and sends XOFF, so the relay's writes return EAGAIN until XON.
"""

from __future__ import annotations

import asyncio
import termios
import time

from shared.ids import Cmd, Module
from shared.messages import RequestMeasurement, Setpoint, from_frame
from tests.relay.conftest import Rig
from tests.relay.helpers import http_get
from tests.relay.test_forwarding import metric

ARM = 1
XOFF, XON = b"\x13", b"\x11"
MAX_AGE_S = 1.0  # the relay's default --max-age
RATE_HZ = 50.0


def _flow_control(master: int, on: bool) -> None:
    """IXON on the slave's termios (set through the master: it is the slave's)."""
    attr = termios.tcgetattr(master)
    attr[0] = attr[0] | termios.IXON if on else attr[0] & ~termios.IXON
    termios.tcsetattr(master, termios.TCSANOW, attr)


async def test_stalled_controller_gets_no_stale_armed_setpoint_and_the_disarm_first(
    rig: Rig,
) -> None:
    await rig.relay.notify.wait_status("serial=up")
    g, pty = rig.ground, rig.pty
    loop = asyncio.get_running_loop()
    sent_at: dict[int, float] = {}
    seq = 0

    async def stream(sp: Setpoint, duration_s: float) -> None:
        nonlocal seq
        start = loop.time()
        k = 0
        while loop.time() - start < duration_s:
            sent_at[seq] = time.monotonic()
            g.send(sp, seq)
            seq += 1
            k += 1
            await asyncio.sleep(max(0.0, start + k / RATE_HZ - loop.time()))

    def late_armed(since: int) -> list[tuple[int, float]]:
        out = []
        for t, f in pty.frames[since:]:
            m = from_frame(f)
            if isinstance(m, Setpoint) and m.armed and t - sent_at[f.seq] > MAX_AGE_S + 0.3:
                out.append((f.seq, round(t - sent_at[f.seq], 2)))
        return out

    armed = Setpoint(0.4, 2.0, 0.0, 10.0, ARM)
    await stream(armed, 0.5)
    await pty.wait_frames(5)
    _flow_control(pty.master, True)

    # 1. A stall of 1.5 s while flying: the newest setpoint replaced the queued ones,
    # and a request that waited longer than the window is never written.
    pty.write(XOFF)
    await stream(armed, 0.2)
    g.send(RequestMeasurement(Module.IMU_HORIZON), 9999)
    await stream(armed, 1.3)
    n_before = len(pty.frames)
    pty.write(XON)
    await stream(armed, 0.3)
    assert len(pty.frames) > n_before, "nothing arrived after the stall"
    assert late_armed(n_before) == [], "armed setpoints flown late (seq, age s)"
    assert all(f.cmd == Cmd.SETPOINT for _, f in pty.frames[n_before:])

    # 2. A stall of 3 s with the pilot's kill in it: the disarm is the first thing after.
    pty.write(XOFF)
    stall_at = time.monotonic()
    await stream(armed, 2.0)  # the controller reads nothing of this
    disarm_seq = seq
    await stream(Setpoint(0.0), 0.06)
    await asyncio.sleep(max(0.0, stall_at + 3.0 - time.monotonic()))
    n_before = len(pty.frames)
    pty.write(XON)
    _flow_control(pty.master, False)
    await stream(Setpoint(0.0), 0.3)
    await asyncio.sleep(0.3)
    assert late_armed(n_before) == [], "armed setpoints flown late (seq, age s)"
    sps = [(f, from_frame(f)) for _, f in pty.frames[n_before:] if f.cmd == Cmd.SETPOINT]
    assert sps, "nothing arrived after the stall"
    first = sps[0][1]
    assert isinstance(first, Setpoint) and not first.armed, (
        f"first frame after the stall: {first} (seq {sps[0][0].seq}, disarm was {disarm_seq})"
    )
    assert all(isinstance(m, Setpoint) and not m.armed for _, m in sps)
    _, text = await http_get(rig.relay.http, "/metrics")
    dropped = 'quadlink_relay_serial_tx_dropped_total{reason="%s"}'
    assert metric(text, dropped % "stale") >= 1
    assert metric(text, dropped % "superseded") > 50
