"""The replay mark's invariant with the reservation refreshed off the forwarding path:
the mark on disk is >= every counter before the relay acts on it, at every moment, so
a SIGKILL at any moment leaves no accepted datagram that could be replayed."""

from __future__ import annotations

import asyncio
import random
import signal
from pathlib import Path

import pytest

from relay.config import RelayConfig
from relay.daemon import Relay
from relay.notify import Notifier
from relay.replay import RESERVE_US, STATE_FILE
from shared.envelope import Direction, seal, write_key_file
from shared.ids import Module
from shared.messages import RequestMeasurement, encode
from tests.relay.conftest import close_rig, make_rig
from tests.relay.helpers import RelayProc

ADDR = ("127.0.0.1", 40000)
LOOP_TURNS_S = 0.01
"""Long enough for the loop to run the deferred refresh (a call_soon)."""


def _relay(tmp: Path) -> tuple[Relay, bytes]:
    key_path = tmp / "k"
    key = write_key_file(key_path)
    cfg = RelayConfig(
        serial=str(tmp / "absent"),
        listen="127.0.0.1:0",  # type: ignore[arg-type]
        key=key_path,
        state_dir=tmp,
    )
    return Relay(cfg, key, Notifier({})), key


async def test_disk_covers_every_counter_before_it_is_forwarded(tmp_path: Path) -> None:
    relay, key = _relay(tmp_path)
    mark_file = tmp_path / STATE_FILE
    current = [0]
    covered: list[bool] = []
    writes_in_path: list[int] = []

    def send(data: bytes, *, setpoint: bool = False, t_in: float | None = None) -> bool:
        covered.append(int(mark_file.read_text()) >= current[0])
        return True

    relay.serial.send = send  # type: ignore[method-assign]
    rnd = random.Random(7)
    counter = 1_000
    frame = encode(RequestMeasurement(Module.MPU6050), 1)
    for _ in range(300):
        # Steady steps, bursts, and the sender's clock jumping (past the reservation).
        counter += rnd.choice([1, 20_000, 100_000, 100_000, 100_000, 900_000, 5_000_000])
        current[0] = counter
        before = relay.replay.writes
        relay.on_datagram(seal(key, Direction.UPLINK, frame, counter), ADDR)
        writes_in_path.append(relay.replay.writes - before)
        # Sometimes the loop runs (the deferred refresh with it), sometimes not.
        pause = rnd.choice([None, None, 0.0, LOOP_TURNS_S])
        if pause is not None:
            await asyncio.sleep(pause)
    assert len(covered) == 300
    assert all(covered)
    assert relay.metrics.rx_accepted == 300

    # Steady 10 Hz flight: after the first datagram none waits for the disk in the path;
    # the reservation moves ahead from the deferred refresh.
    writes_in_path.clear()
    for _ in range(40):
        counter += 100_000
        current[0] = counter
        before = relay.replay.writes
        relay.on_datagram(seal(key, Direction.UPLINK, frame, counter), ADDR)
        writes_in_path.append(relay.replay.writes - before)
        await asyncio.sleep(LOOP_TURNS_S)
    assert sum(writes_in_path[1:]) == 0, writes_in_path
    assert int(mark_file.read_text()) > counter + RESERVE_US // 2
    assert all(covered)
    await relay.shutdown()  # its watchdog timer too (tests/conftest.py fails a leak)


async def test_shutdown_cancels_a_pending_refresh(tmp_path: Path) -> None:
    relay, key = _relay(tmp_path)
    relay.serial.send = lambda data, **kw: True  # type: ignore[method-assign]
    frame = encode(RequestMeasurement(Module.MPU6050), 1)
    counter = 10_000
    for _ in range(15):  # past half of the reservation: a refresh is due
        counter += 100_000
        relay.on_datagram(seal(key, Direction.UPLINK, frame, counter), ADDR)
    assert relay.replay.wants_refresh
    await relay.shutdown()
    await asyncio.sleep(LOOP_TURNS_S)
    assert int((tmp_path / STATE_FILE).read_text()) == counter  # exact, nothing after it


@pytest.mark.parametrize("kill_after_s", [0.0, 0.001, 0.03])
async def test_sigkill_at_any_moment_replays_nothing(tmp_path: Path, kill_after_s: float) -> None:
    """A stream whose counters advance fast enough that refreshes are due (and pending)
    all the time, with clock jumps; SIGKILL right after it, or a little later; all
    of it replayed after the restart: no frame reaches the serial link twice."""
    rig = await make_rig(tmp_path)
    try:
        await rig.relay.notify.wait_status("serial=up")
        g = rig.ground
        counter = g.counter.next()
        captured = []
        for seq in range(40):
            # 0.15 s of sender time per datagram (a refresh due every ~7), and every
            # tenth a jump of the sender's clock past the reservation (the last one too).
            counter += 3_000_000 if seq % 10 == 9 else 150_000
            d = g.sealed(encode(RequestMeasurement(Module.MPU6050), seq), counter)
            captured.append(d)
            g.send_raw(d)
            await asyncio.sleep(0.002)
        await asyncio.sleep(kill_after_s)
        assert await rig.relay.stop(signal.SIGKILL) == -signal.SIGKILL
        before = [f.seq for _, f in rig.pty.frames]
        assert before, "nothing was forwarded before the kill"
        rig.relay = await RelayProc.start(tmp_path, *rig.args(), log_name="relay2.log")
        g.relay = rig.relay.listen
        await rig.relay.notify.wait_status("serial=up")
        for d in captured:
            g.send_raw(d)
        g.counter = type(g.counter)(start=counter + RESERVE_US + 1)  # past any reservation
        g.send(RequestMeasurement(Module.PWM_OUT), seq=999)
        await rig.pty.wait_frames(len(before) + 1)
        await asyncio.sleep(0.1)
        seqs = [f.seq for _, f in rig.pty.frames]
        assert len(seqs) == len(set(seqs)), f"replayed after restart: {seqs}"
        assert seqs[-1] == 999
    finally:
        await close_rig(rig)
