"""FlightSession in virtual time: exact setpoint counts of arming, rows, abort and disarm."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

from groundstation.client import LinkClient
from groundstation.flight import FlightSession, Phase
from groundstation.flightlog import FlightLog
from groundstation.table_pilot import TablePilot
from groundstation.tables import Table, parse_table
from shared.envelope import generate_key
from shared.ids import SetpointFlag
from shared.messages import Setpoint
from shared.models import HostPort

from .fakepeer import FakePeer, start_peer
from .lockstep import LockstepLoop

ARM = int(SetpointFlag.ARM)


T = TypeVar("T")


def run(coro_fn: Callable[[], Coroutine[Any, Any, T]]) -> T:
    loop = LockstepLoop()
    try:
        return loop.run_until_complete(coro_fn())
    finally:
        loop.close()


@contextlib.asynccontextmanager
async def table_session(
    tmp_path: Path, table: Table, **kw: Any
) -> AsyncIterator[tuple[FakePeer, FlightSession]]:
    """A FakePeer, a checked link to it and a table FlightSession; all closed after."""
    key = generate_key()
    peer, beat = await start_peer(key)
    client = LinkClient(HostPort(host="127.0.0.1", port=peer.port), key)
    await client.open()
    status = await client.check_link(2.0)
    flog = FlightLog(tmp_path, "table")
    try:
        yield peer, FlightSession(client, TablePilot(table), flog, baseline=status, **kw)
    finally:
        flog.close()
        client.close()
        beat.cancel()
        assert peer.transport is not None
        peer.transport.close()


def test_table_then_abort_in_virtual_time(tmp_path: Path) -> None:
    table, errors = parse_table(
        "power,angle_x,angle_y,angle_z,duration\n20,0,0,10,2\n50,3,0,10,60\n"
    )
    assert table is not None and not errors

    async def main() -> tuple[list[tuple[float, Setpoint]], int, float]:
        import asyncio

        async with table_session(tmp_path, table, failsafe_power=0.3, failsafe_duration=10.0) as (
            peer,
            session,
        ):
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            loop.call_at(t0 + 5.05, session.interrupt, "test")  # during row 2 (starts at 3 s)
            code = await session.run()
            elapsed = loop.time() - t0
            assert session.phase == Phase.DONE
        return [(t - peer.setpoints[0][0], sp) for t, sp in peer.setpoints], code, elapsed

    sps, code, elapsed = run(main)
    assert code == 1
    flags_power = [(sp.flags, round(sp.power, 3)) for _, sp in sps]
    assert flags_power[:10] == [(ARM, 0.0)] * 10  # arming, 1 s
    assert flags_power[10:30] == [(ARM, 0.2)] * 20  # row 1, 2 s, repeated every tick
    assert flags_power[30:51] == [(ARM, 0.5)] * 21  # row 2 until the abort at 5.05 s
    abort = flags_power[51:151]
    assert abort == [(ARM, 0.3)] * 100  # level descent: 10 s at 10 Hz
    assert all(sp.angle_x == 0 and sp.angle_z == 10 for _, sp in sps[51:151])
    assert flags_power[151:] == [(0, 0.0)] * 5
    ts = [t for t, _ in sps]
    assert all(abs(t - 0.1 * k) < 1e-6 for k, t in enumerate(ts))  # exactly on the schedule
    assert 15.5 <= elapsed <= 15.7


def test_relay_failsafe_in_virtual_time(tmp_path: Path) -> None:
    from shared.ids import RelayState

    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n50,2,0,0,60\n")
    assert table is not None

    async def main() -> tuple[list[Setpoint], int, list[str]]:
        import asyncio

        async with table_session(tmp_path, table, failsafe_duration=2.0) as (peer, session):
            loop = asyncio.get_running_loop()

            t0 = loop.time()
            loop.call_at(t0 + 3.02, peer.report, RelayState.FAILSAFE, 1)
            loop.call_at(t0 + 3.52, peer.report, RelayState.LINKED)
            code = await session.run()
        import json

        events = [
            json.loads(x)["name"]
            for x in session.flog.path.read_text().splitlines()
            if '"type":"event"' in x
        ]
        return [sp for _, sp in peer.setpoints], code, events

    sps, code, events = run(main)
    assert code == 1
    assert [round(sp.power, 3) for sp in sps[:31]] == [0.0] * 10 + [0.5] * 21
    after = sps[31:]
    assert [round(sp.power, 3) for sp in after[:20]] == [0.3] * 20  # 2 s of descent
    assert all(sp.angle_x == 0 and sp.flags == ARM for sp in after[:20])  # never resumed
    assert after[20:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    assert events == ["arm_requested", "armed", "failsafe", "abort", "control_back", "disarmed"]
