"""A second key-holder during FAILSAFE, two ground stations against the
real `relay` on a real pty.

Ground station A flies; its link drops (FAILSAFE); B joins and only sends requests.
When A's link returns, A must get the vehicle back: a session that never sent a
setpoint does not hold the relay while the vehicle is armed, and it is named in the
relay's log. A session that does fly (B sends setpoints) keeps it.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from groundstation.client import LinkClient
from shared.ids import Module, RelayState
from shared.messages import RequestMeasurement, Setpoint
from shared.models import HostPort
from tests.relay.conftest import running_rig
from tests.relay.helpers import Ground, http_get
from tests.relay.test_sessions import _stream

ARM = 1


async def _requests(g: Ground, stop: asyncio.Event) -> None:
    seq = 2000
    while not stop.is_set():
        g.send(RequestMeasurement(Module.IMU_HORIZON), seq)
        seq += 1
        await asyncio.sleep(0.1)


async def test_a_session_that_never_flew_does_not_hold_out_the_pilot_in_failsafe(
    tmp_path: Path,
) -> None:
    async with running_rig(tmp_path, "--failsafe-duration", "30") as rig:
        a = rig.ground
        b = await Ground.open(rig.key, rig.relay.listen)
        stop = asyncio.Event()
        watcher: asyncio.Task[None] | None = None
        try:
            await rig.relay.notify.wait_status("serial=up")
            await _stream(a, Setpoint(0.4, 0.0, 0.0, 10.0, ARM), 5)
            await rig.relay.notify.wait_status("FAILSAFE", within=3)  # A's link is down
            assert await b.join()  # B joins during the failsafe (A silent > link_timeout)
            watcher = asyncio.create_task(_requests(b, stop))
            await b.next_status()
            # A's link returns: its old session is gone, it joins again at once.
            assert await a.join(), "A was answered BUSY by a session that never flew"
            n = len(rig.pty.frames)
            await _stream(a, Setpoint(0.4, 0.0, 0.0, 33.0, ARM), 4, seq0=300)
            async with asyncio.timeout(3):
                while 302 not in [f.seq for _, f in rig.pty.frames[n:]]:
                    await rig.pty.wait_frames(len(rig.pty.frames) + 1)
            status = await a.next_status()
            assert status.state == RelayState.LINKED  # A has the vehicle again
            log = rig.relay.log()
            assert "replacing session 2" in log and "never sent a setpoint" in log, log
        finally:
            stop.set()
            if watcher is not None:
                await watcher
            b.close()


async def test_a_session_that_flies_keeps_the_relay_and_both_operators_are_told(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """B rescued the vehicle (its setpoints have control): A's rejoin is BUSY, A's
    ground station says another one holds the relay, the relay's log and /healthz
    name the session that holds it."""
    async with running_rig(tmp_path, "--failsafe-duration", "30", join=False) as rig:
        b = rig.ground
        host, port = rig.relay.listen
        await rig.relay.notify.wait_status("serial=up")
        async with LinkClient(HostPort(host=host, port=port), rig.key) as a:
            await a.check_link(5.0)
            a.keep_session()
            for _ in range(5):
                a.send_setpoint(Setpoint(0.4, 0.0, 0.0, 10.0, ARM))
                await asyncio.sleep(0.1)
            await rig.relay.notify.wait_status("FAILSAFE", within=3)  # A's link is down
            assert await b.join()
            flying = asyncio.create_task(_stream(b, Setpoint(0.4, 0.0, 0.0, 20.0, ARM), 30))
            async with asyncio.timeout(5):  # A's keeper tries again after 1.6 s
                while not a.held_out:
                    await a.wait_status(0.2)  # A is held out: no status comes; a tick
            _, body = await http_get(rig.relay.http, "/healthz")
            await flying
        warned = [r.getMessage() for r in caplog.records if "answered BUSY" in r.msg]
        assert warned and "another ground station holds it" in warned[0]
        log = rig.relay.log()
        assert "answered BUSY: session 2" in log and "flying" in log, log
        session = json.loads(body)["session"]
        assert session["number"] == 2 and session["setpoints"] > 0
        assert session["from"] == f"127.0.0.1:{b.addr[1]}"
