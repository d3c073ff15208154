"""The active session's datagrams come first under a flood, against the real
`relay` on a real pty: junk from 64 source ports fills the relay's receive queue while
the relay is held (SIGSTOP, as a busy Pi would be), yet every valid setpoint of the
session is forwarded and no failsafe fires: the session has its own queue, read first,
also by the watchdog before it decides that no setpoint came."""

from __future__ import annotations

import asyncio
import os
import signal
import sys

from shared.messages import Setpoint
from tests.relay.conftest import Rig
from tests.relay.test_sessions import _stream

ARM = 1
FLOOD = """
import os, socket, sys, time
port, rate, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
socks = []
for _ in range(64):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    socks.append(s)
junk = [os.urandom(64 + (i * 37) % 500) for i in range(256)]
t0 = time.monotonic()
sent = 0
while (now := time.monotonic() - t0) < seconds:
    while sent < rate * now:
        try:
            socks[sent % 64].sendto(junk[sent % 256], ("127.0.0.1", port))
        except BlockingIOError:
            pass
        sent += 1
    time.sleep(0.001)
print(sent)
"""


async def test_session_setpoints_survive_a_flood_that_fills_the_queue(rig: Rig) -> None:
    await rig.relay.notify.wait_status("serial=up")
    pid = rig.relay.proc.pid
    flood = await asyncio.create_subprocess_exec(
        sys.executable, "-c", FLOOD, str(rig.relay.listen[1]), "10000", "4.0",
        stdout=asyncio.subprocess.PIPE,
    )  # fmt: skip

    async def hold_the_relay() -> None:
        for _ in range(2):
            await asyncio.sleep(0.8)
            os.kill(pid, signal.SIGSTOP)  # the queue fills with junk meanwhile
            await asyncio.sleep(0.6)
            os.kill(pid, signal.SIGCONT)

    try:
        holder = asyncio.create_task(hold_the_relay())
        await asyncio.sleep(0.3)
        sent = await _stream(rig.ground, Setpoint(0.3, 0.0, 0.0, 10.0, ARM), 30)
        rig.ground.send(Setpoint(0.0), 999)  # disarm in the next slot: no reason for a failsafe
        await holder
    finally:
        os.kill(pid, signal.SIGCONT)
        out, _ = await flood.communicate()
    assert int(out) > 20000  # 10,000/s for 4 s (a loaded machine sends less)
    await rig.ground.next_status()
    status = await rig.ground.next_status()
    seqs = [f.seq for _, f in rig.pty.frames if f.seq != 999]
    lost = sorted(set(range(len(sent))) - set(seqs))
    assert lost == [], f"valid setpoints lost or held under the flood: {lost}"
    assert status.failsafe_count == 0
