"""FlightSession in virtual time: exact setpoint counts of arming, rows, abort and disarm."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

import pytest

from groundstation.client import LinkClient
from groundstation.flight import FlightSession, Phase, Pilot, abort_power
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
FS = int(SetpointFlag.FAILSAFE)


T = TypeVar("T")


def run(coro_fn: Callable[[], Coroutine[Any, Any, T]]) -> T:
    loop = LockstepLoop()
    try:
        return loop.run_until_complete(coro_fn())
    finally:
        loop.close()


@contextlib.asynccontextmanager
async def linked_session(
    tmp_path: Path,
    pilot: Pilot,
    mode: str = "table",
    peer_kw: dict[str, Any] | None = None,
    **kw: Any,
) -> AsyncIterator[tuple[FakePeer, FlightSession]]:
    """A FakePeer (``peer_kw``), a checked link to it and a FlightSession for ``pilot``
    (``kw``), its log named ``mode``; all closed after."""
    key = generate_key()
    peer, beat = await start_peer(key, **(peer_kw or {}))
    client = LinkClient(HostPort(host="127.0.0.1", port=peer.port), key)
    try:
        await client.open()
        status = await client.check_link(2.0)
        flog = FlightLog(tmp_path, mode)
        try:
            yield peer, FlightSession(client, pilot, flog, baseline=status, **kw)
        finally:
            flog.close()
    finally:
        client.close()
        beat.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await beat
        assert peer.transport is not None
        peer.transport.close()


def table_session(
    tmp_path: Path, table: Table, **kw: Any
) -> contextlib.AbstractAsyncContextManager[tuple[FakePeer, FlightSession]]:
    """:func:`linked_session` for a table."""
    return linked_session(tmp_path, TablePilot(table), **kw)


def _events(session: FlightSession) -> list[str]:
    """The names of the flight log's events, in order."""
    recs = [json.loads(x) for x in session.flog.path.read_text().splitlines()]
    return [r["name"] for r in recs if r["type"] == "event"]


def test_table_then_abort_in_virtual_time(tmp_path: Path) -> None:
    table, errors = parse_table(
        "power,angle_x,angle_y,angle_z,duration\n20,0,0,10,2\n50,3,0,10,60\n"
    )
    assert table is not None and not errors

    async def main() -> tuple[list[tuple[float, Setpoint]], int, float]:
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
    # FAILSAFE setpoints at the last commanded power (0.5) raised to just above the hover
    # power the controller reports (its default estimate, 0.5: abort_power); this bench
    # controller never reports a touchdown, so the abort's backstop (failsafe_duration,
    # 10 s here) disarms
    assert abort == [(ARM | FS, 0.55)] * 100
    assert all(sp.angle_x == 0 and sp.angle_z == 10 for _, sp in sps[51:151])
    assert flags_power[151:] == [(0, 0.0)] * 5
    ts = [t for t, _ in sps]
    assert all(abs(t - 0.1 * k) < 1e-6 for k, t in enumerate(ts))  # exactly on the schedule
    assert 15.5 <= elapsed <= 15.7


def test_abort_waits_for_the_controller_to_report_itself_disarmed(tmp_path: Path) -> None:
    """The abort keeps sending FAILSAFE setpoints until LIST_CHECKER shows the controller
    disarmed itself on touchdown (LANDED_DISARMED), then disarms; the backstop (120 s by
    default) is not reached."""
    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n55,2,0,10,60\n")
    assert table is not None

    async def main() -> tuple[list[tuple[float, Setpoint]], int, list[str]]:
        async with table_session(tmp_path, table) as (peer, session):
            assert session.failsafe_duration == 120.0
            peer.land_after_s = 4.0
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            loop.call_at(t0 + 3.05, session.interrupt, "test")
            code = await session.run()
        events = _events(session)
        return [(t - peer.setpoints[0][0], sp) for t, sp in peer.setpoints], code, events

    sps, code, events = run(main)
    assert code == 1
    abort = [(t, sp) for t, sp in sps if sp.flags == ARM | FS]
    assert abort and all(sp.power == pytest.approx(0.55) and sp.angle_x == 0 for _, sp in abort)
    assert 3.9 <= abort[-1][0] - abort[0][0] <= 4.4  # until the controller said it is down
    assert [sp for _, sp in sps[-5:]] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    assert "controller_disarmed" in events and "abort_timeout" not in events


def test_abort_power_is_the_last_commanded_raised_to_the_hover() -> None:
    assert abort_power(0.55, None) == 0.55  # no telemetry: the pilot's last power
    assert abort_power(0.62, 0.5) == 0.62
    assert abort_power(0.3, 0.5) == pytest.approx(0.55)  # a ceiling under hover: a fall
    assert abort_power(0.3, 0.88) == 0.9


def test_relay_failsafe_in_virtual_time(tmp_path: Path) -> None:
    from shared.ids import RelayState

    # 60 %: above the controller's reported hover (0.5), so the abort keeps this power
    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n60,2,0,0,60\n")
    assert table is not None

    async def main() -> tuple[list[Setpoint], int, list[str]]:
        async with table_session(tmp_path, table, failsafe_duration=2.0) as (peer, session):
            loop = asyncio.get_running_loop()

            t0 = loop.time()
            loop.call_at(t0 + 3.02, peer.report, RelayState.FAILSAFE, 1)
            loop.call_at(t0 + 3.52, peer.report, RelayState.LINKED)
            code = await session.run()
        events = _events(session)
        return [sp for _, sp in peer.setpoints], code, events

    sps, code, events = run(main)
    assert code == 1
    assert [round(sp.power, 3) for sp in sps[:31]] == [0.0] * 10 + [0.6] * 21
    after = sps[31:]
    assert [round(sp.power, 3) for sp in after[:20]] == [0.6] * 20  # 2 s of descent
    assert all(sp.angle_x == 0 and sp.flags == ARM | FS for sp in after[:20])  # never resumed
    assert after[20:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    assert events == [
        "arm_requested",
        "armed",
        "failsafe",
        "abort",
        "control_back",
        "abort_timeout",  # the backstop (2 s here): this controller never reports touchdown
        "disarmed",
    ]


def test_slow_arming_extends_the_arming_phase_in_virtual_time(tmp_path: Path) -> None:
    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n40,0,0,0,1\n")
    assert table is not None

    async def main() -> tuple[list[tuple[float, Setpoint]], int]:
        async with table_session(tmp_path, table) as (peer, session):
            peer.arm_delay_s = 1.45  # refused until the ARM setpoint at 1.5 s
            code = await session.run()
        return [(t - peer.setpoints[0][0], sp) for t, sp in peer.setpoints], code

    sps, code = run(main)
    assert code == 0
    flags_power = [(sp.flags, round(sp.power, 3)) for _, sp in sps]
    # ARMED logged at 1.5 s, seen by the poll at 1.55 s: rows from the 1.6 s tick on
    assert flags_power[:16] == [(ARM, 0.0)] * 16
    assert flags_power[16:26] == [(ARM, 0.4)] * 10  # the whole 1 s row
    assert flags_power[26:] == [(0, 0.0)] * 5


def test_joystick_arm_not_confirmed_disarms_the_pilot_then_retry(tmp_path: Path) -> None:
    from groundstation.joystick import StickPilot, mapping_for
    from groundstation.joystick_flight import JoystickPilot

    sticks = StickPilot(mapping_for(""))
    sticks.added(1, "pad", {})
    pid = sticks.mapping.axes.power.id
    zero = 0.0
    for zero in (-1.0, 0.0):  # the power axis' zero: a trigger (full range) or a stick
        sticks.axis(1, pid, zero)
        if sticks.target_power() == 0.0:
            break
    said: list[str] = []

    async def main() -> tuple[list[tuple[float, Setpoint]], list[str]]:
        pilot = JoystickPilot(sticks)
        pilot.notify = said.append
        async with linked_session(tmp_path, pilot, "joystick", {"refuse_arm": True}) as (
            peer,
            session,
        ):
            loop = asyncio.get_running_loop()
            t0 = loop.time()

            def arm() -> None:
                sticks.axis(1, pid, zero)
                assert sticks.try_arm().action.value == "armed"
                sticks.axis(1, pid, 1.0)  # full power at once: held at 0 until confirmed

            def allow() -> None:
                peer.refuse_arm = False

            def kill() -> None:  # what JoystickInput does on the kill button
                sticks.button(1, sticks.mapping.buttons.kill)
                session.kill("kill button")

            loop.call_at(t0 + 0.25, arm)
            loop.call_at(t0 + 4.0, allow)
            loop.call_at(t0 + 5.05, arm)
            loop.call_at(t0 + 8.05, kill)
            loop.call_at(t0 + 8.55, session.interrupt, "test")
            await session.run()
        return [(t - peer.setpoints[0][0], sp) for t, sp in peer.setpoints], _events(session)

    sps, events = run(main)
    first = [(round(t, 2), sp) for t, sp in sps if t < 4.0]
    armed1 = [t for t, sp in first if sp.flags == ARM]
    assert armed1 and armed1[0] == 0.3 and armed1[-1] == 3.2  # 3 s of ARM ...
    assert all(sp.power == 0 and sp.angle_x == 0 for _, sp in first if sp.flags == ARM)  # at 0
    assert all(sp.flags == 0 for t, sp in first if t > 3.25)  # then disarmed, pilot too
    assert len([m for m in said if "did not" in m or "refused" in m]) == 1  # told once
    assert "refused to arm (ARM_REFUSED)" in said[0] and "arm again" in said[0]
    second = [(round(t, 2), sp) for t, sp in sps if 5.0 < t < 8.0]
    assert second[0][1].flags == ARM and second[0][1].power == 0  # the retry (5.1 s) arms
    powered = [t for t, sp in second if sp.power > 0]
    assert powered and powered[0] >= 5.1 + 0.5  # hold after the confirmation, then power
    assert events.count("arm_requested") == 2 and events.count("arm_failed") == 1
    assert events.count("armed") == 1
    assert events.index("arm_failed") < events.index("armed")


def test_serial_down_while_armed_aborts_for_good_in_virtual_time(tmp_path: Path) -> None:
    # 60 %: above the controller's reported hover (0.5), so the abort keeps this power
    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n60,2,0,0,60\n")
    assert table is not None

    async def main() -> tuple[list[Setpoint], int, list[str]]:
        async with table_session(tmp_path, table, failsafe_duration=2.0) as (peer, session):
            loop = asyncio.get_running_loop()

            def serial(up: bool) -> None:
                peer.serial_up = up
                peer.status()

            t0 = loop.time()
            loop.call_at(t0 + 3.02, serial, False)  # a USB glitch of 1.5 s
            loop.call_at(t0 + 4.52, serial, True)
            code = await session.run()
        return [sp for _, sp in peer.setpoints], code, _events(session)

    sps, code, events = run(main)
    assert code == 1
    assert [round(sp.power, 3) for sp in sps[:31]] == [0.0] * 10 + [0.6] * 21
    after = sps[31:]
    assert [round(sp.power, 3) for sp in after[:20]] == [0.6] * 20  # never resumed
    assert all(sp.angle_x == 0 and sp.flags == ARM | FS for sp in after[:20])
    assert after[20:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    # The fake controller never lands itself: the abort's backstop ends it.
    assert events == [
        "arm_requested",
        "armed",
        "serial_down",
        "abort",
        "serial_back",
        "abort_timeout",
        "disarmed",
    ]


def test_controller_that_disarmed_itself_ends_the_table_in_virtual_time(tmp_path: Path) -> None:
    from shared.checker import Event

    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n50,2,0,0,60\n")
    assert table is not None

    async def main() -> tuple[list[tuple[float, Setpoint]], float, int, list[str]]:
        async with table_session(tmp_path, table) as (peer, session):
            loop = asyncio.get_running_loop()

            t0 = loop.time()
            loop.call_at(t0 + 3.02, peer.self_disarm, Event.WATCHDOG_DISARMED)
            code = await session.run()
        return peer.setpoints, t0, code, _events(session)

    sps, t0, code, events = run(main)
    assert code == 1
    table_sps = [(t, sp) for t, sp in sps if sp.power > 0.4]
    assert table_sps and table_sps[-1][0] - t0 <= 3.02 + 0.6  # seen at the next 2 Hz poll
    rest = sps[sps.index(table_sps[-1]) + 1 :]
    assert [sp for _, sp in rest] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5  # disarm at once
    assert events[:3] == ["arm_requested", "armed", "controller_disarmed"]
    assert "abort" in events and "abort_disarm" in events


def test_joystick_pilot_is_disarmed_when_the_controller_disarms_itself(tmp_path: Path) -> None:
    from groundstation.joystick import StickPilot, mapping_for
    from groundstation.joystick_flight import JoystickPilot
    from shared.checker import Event

    sticks = StickPilot(mapping_for(""))
    sticks.added(1, "pad", {})
    pid = sticks.mapping.axes.power.id
    said: list[str] = []

    async def main() -> tuple[list[tuple[float, Setpoint]], list[str]]:
        pilot = JoystickPilot(sticks)
        pilot.notify = said.append
        async with linked_session(tmp_path, pilot, "joystick") as (peer, session):
            loop = asyncio.get_running_loop()
            t0 = loop.time()

            def arm() -> None:
                sticks.axis(1, pid, -1.0)
                assert sticks.try_arm().action.value == "armed"
                sticks.axis(1, pid, 0.2)  # some power once the hold is over

            loop.call_at(t0 + 0.25, arm)
            loop.call_at(t0 + 3.02, peer.self_disarm, Event.WATCHDOG_DISARMED)
            loop.call_at(t0 + 5.05, session.interrupt, "test")
            await session.run()
        return [(t - t0, sp) for t, sp in peer.setpoints], _events(session)

    sps, events = run(main)
    assert any(sp.power > 0 and sp.armed for t, sp in sps if t < 3.0)  # flying
    assert all(not sp.armed for t, sp in sps if t > 3.02 + 0.65)  # disarmed with it
    assert not sticks.armed
    assert "controller_disarmed" in events
    assert len([m for m in said if "disarmed itself" in m and "arm again" in m]) == 1


def test_a_crashed_telemetry_task_aborts_the_flight_and_says_why(tmp_path: Path) -> None:
    """Task supervision: the telemetry poller crashing mid-flight starts the abort at once
    (FAILSAFE setpoints from the next tick, not when the stream ends), names the task and
    the error, and the restarted poller still sees the controller disarm on touchdown."""
    table, _ = parse_table("power,angle_x,angle_y,angle_z,duration\n55,2,0,10,60\n")
    assert table is not None

    async def main() -> tuple[list[tuple[float, Setpoint]], int, list[str], str | None]:
        async with table_session(tmp_path, table) as (peer, session):
            peer.land_after_s = 2.0
            tick = session._poll_tick
            crashed = False

            def failing_tick(k: int) -> bool:
                nonlocal crashed
                if k == 30 and not crashed:  # 3.05 s into the stream, once
                    crashed = True
                    raise RuntimeError("boom")
                return tick(k)

            session.poller._tick = failing_tick
            code = await session.run()
        events = _events(session)
        sps = [(t - peer.setpoints[0][0], sp) for t, sp in peer.setpoints]
        return sps, code, events, session.abort_reason

    sps, code, events, reason = run(main)
    assert code == 1
    assert reason == "the telemetry task failed: RuntimeError: boom"
    abort = [t for t, sp in sps if sp.flags == ARM | FS]
    assert abort and 3.0 <= abort[0] <= 3.2  # the next setpoint tick after the crash
    assert "controller_disarmed" in events and "abort_timeout" not in events
    assert [sp for _, sp in sps[-5:]] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
