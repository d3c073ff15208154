"""The relay with the simulated flight controller behind it: real `relay`, real `quad-sim`."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from shared.checker import Event
from shared.ids import Module, RelayState, SetpointFlag
from shared.messages import (
    CurrOutput,
    CurrOutputResponse,
    ListChecker,
    ListCheckerResponse,
    ListSupported,
    ListSupportedResponse,
    MeasurementResponse,
    Output,
    RequestMeasurement,
    Setpoint,
    from_frame,
)
from shared.schedule import Periodic, TickFn
from tests.relay.conftest import base_args
from tests.relay.helpers import QUAD_SIM, Ground, RelayProc, make_key

pytestmark = pytest.mark.skipif(not os.path.exists(QUAD_SIM), reason="quad-sim not installed")

ARM = int(SetpointFlag.ARM)


class QuadSim:
    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc

    @classmethod
    async def start(cls, link: Path, *extra: str) -> QuadSim:
        proc = await asyncio.create_subprocess_exec(
            QUAD_SIM,
            "--pty-link",
            str(link),
            "--seed",
            "1",
            *extra,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.DEVNULL,
        )
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), 20)
        assert line.decode().startswith("ready "), line
        return cls(proc)

    async def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                await asyncio.wait_for(self.proc.wait(), 5)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()


async def test_requests_and_answers_through_relay_and_quad_sim(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    sim = await QuadSim.start(tmp_path / "fc")
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    g = await Ground.open(key, relay.listen)
    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()
        g.send(ListSupported(), seq=11)
        g.send(RequestMeasurement(Module.MPU6050), seq=12)

        def answered() -> bool:
            seqs = {f.seq for _, f in g.frames() if f.is_response}
            return {11, 12} <= seqs

        await g.wait(answered)
        by_seq = {f.seq: from_frame(f) for _, f in g.frames() if f.is_response}
        mods = by_seq[11]
        assert isinstance(mods, ListSupportedResponse)
        assert Module.CONNECTION in {m.module for m in mods.modules}
        meas = by_seq[12]
        assert isinstance(meas, MeasurementResponse) and len(meas.values) == 6
        assert g.bad == 0
    finally:
        g.close()
        await relay.stop()
        await sim.stop()


def touchdown(records: list[dict[str, object]]) -> tuple[float, float, float]:
    """(highest z, time of the first touchdown after the peak, the vertical speed just
    before it) from truth-log records with ``pos``/``vel`` (world, z up, z = 0 ground)."""
    zs = [float(r["pos"][2]) for r in records]  # type: ignore[index]
    peak = max(range(len(zs)), key=zs.__getitem__)
    down = next(i for i in range(peak, len(zs)) if zs[i] == 0.0)
    speed = -min(float(records[i]["vel"][2]) for i in range(max(peak, down - 5), down))  # type: ignore[index]
    return zs[peak], float(records[down]["t"]), speed  # type: ignore[arg-type]


def _arming(g: Ground, heading: float, armed: Callable[[], bool]) -> TickFn:
    """A 10 Hz tick: ARM at zero power and ask LIST_CHECKER, until ``armed()``."""

    def tick(k: int) -> bool:
        if armed():
            return False
        g.send(Setpoint(0.0, 0.0, 0.0, heading, ARM), seq=k)
        g.send(ListChecker(), seq=1000 + k)
        return True

    return tick


def _climb(g: Ground, heading: float) -> TickFn:
    """20 ticks at 10 Hz: climb, brake, then a little above hover (lockstep: ~3.7 m)."""

    def tick(j: int) -> bool:
        if j >= 20:
            return False
        p = 0.6 if j < 8 else (0.4 if j < 14 else 0.52)
        g.send(Setpoint(p, 0.0, 0.0, heading, ARM), seq=500 + j)
        return True

    return tick


async def test_link_loss_lands_the_simulated_vehicle(tmp_path: Path) -> None:
    """The ground station goes silent in the air: the relay's FAILSAFE setpoints (power =
    the last commanded one) make the controller land itself and disarm on touchdown, long
    before the relay's failsafe_duration backstop."""
    key_path, key = make_key(tmp_path)
    truth = tmp_path / "truth.jsonl"
    sim = await QuadSim.start(tmp_path / "fc", "--truth-log", str(truth))
    relay = await RelayProc.start(
        tmp_path,
        *base_args(tmp_path, key_path),
        "--link-timeout",
        "0.3",
        "--failsafe-duration",
        "60",
    )
    g = await Ground.open(key, relay.listen)
    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()

        def logged(code: Event) -> bool:
            for _, f in g.frames():
                msg = from_frame(f)
                if isinstance(msg, ListCheckerResponse) and any(
                    e.code == code for e in msg.entries
                ):
                    return True
            return False

        # Arm at zero power (the normal way) at 10 Hz until the controller's checker
        # log shows it armed (it refuses while its start-up gyro calibration runs).
        async with asyncio.timeout(5.0):
            await Periodic(0.1, _arming(g, 30.0, lambda: logged(Event.ARMED))).run()
        # Climb, brake, then a little above hover (lockstep: ~3.7 m high).
        await Periodic(0.1, _climb(g, 30.0)).run()
        # The link goes silent: the relay flies the failsafe, the controller lands itself.
        n = 0
        async with asyncio.timeout(20.0):
            while not logged(Event.LANDED_DISARMED):
                g.send(ListChecker(), seq=5000 + n)
                n += 1
                await asyncio.sleep(0.2)
        st = await g.next_status()
        assert st.state == RelayState.FAILSAFE and st.failsafe_count == 1  # not its backstop
        await asyncio.sleep(0.3)
        await sim.stop()  # flushes the truth log
        records = [json.loads(line) for line in truth.read_text().splitlines() if line]
        fs = [r for r in records if int(r["setpoint"][4]) == ARM | SetpointFlag.FAILSAFE]
        assert fs
        for r in fs:
            assert r["setpoint"][0] == pytest.approx(0.52, abs=1e-6)  # the last commanded
            assert r["setpoint"][1] == 0.0 and r["setpoint"][2] == 0.0
            assert abs(r["setpoint"][3] - 30.0) < 1e-4
        peak, t_down, speed = touchdown(records)
        assert peak > 1.0
        assert speed < 1.5, speed  # the bar (target 1.0: docs/PERFORMANCE.md)
        t_disarm = next(float(r["t"]) for r in records if r["t"] > t_down and not r["armed"])
        assert t_disarm - t_down < 2.0
        assert max(records[-1]["motors"]) == 0.0
    finally:
        g.close()
        await relay.stop()
        await sim.stop()


async def test_pulled_relay_the_controller_watchdog_lands_it(tmp_path: Path) -> None:
    """The relay dies in the air (SIGKILL: nothing more on serial): the controller's own
    watchdog (1 s) levels it and lands it the same way, disarming on touchdown."""
    key_path, key = make_key(tmp_path)
    truth = tmp_path / "truth.jsonl"
    sim = await QuadSim.start(tmp_path / "fc", "--truth-log", str(truth))
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    g = await Ground.open(key, relay.listen)
    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()

        def armed() -> bool:
            return any(
                isinstance(m := from_frame(f), ListCheckerResponse)
                and any(e.code == Event.ARMED for e in m.entries)
                for _, f in g.frames()
            )

        async with asyncio.timeout(5.0):
            await Periodic(0.1, _arming(g, 0.0, armed)).run()
        await Periodic(0.1, _climb(g, 0.0)).run()
        relay.proc.kill()  # the cable is pulled
        await relay.proc.wait()

        def disarmed() -> bool:
            lines = truth.read_text().splitlines()
            return bool(lines) and not json.loads(lines[-1])["armed"]

        # the relay is gone, so nothing answers on the link: the truth log (a file
        # quad-sim flushes every second) is the only witness, polled at 2 Hz
        async with asyncio.timeout(25.0):
            while not disarmed():  # noqa: ASYNC110
                await asyncio.sleep(0.5)
        await sim.stop()
        records = [json.loads(line) for line in truth.read_text().splitlines() if line]
        peak, t_down, speed = touchdown(records)
        assert peak > 1.0
        assert speed < 1.5, speed
        t_disarm = next(float(r["t"]) for r in records if r["t"] > t_down and not r["armed"])
        assert 0.0 < t_disarm - t_down < 2.0
        fs = [r for r in records if r["failsafe"]]
        assert fs and all(r["setpoint"][0] == pytest.approx(0.52, abs=1e-6) for r in fs)
    finally:
        g.close()
        await relay.stop()
        await sim.stop()


async def test_quad_sim_restart_is_a_replug(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    sim = await QuadSim.start(tmp_path / "fc")
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    g = await Ground.open(key, relay.listen)
    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()
        n = len(relay.notify.messages)
        await sim.stop()
        await relay.notify.wait_status("serial=down", since=n, within=3)
        n = len(relay.notify.messages)
        t0 = time.monotonic()
        sim = await QuadSim.start(tmp_path / "fc")
        t_ready = time.monotonic()
        await relay.notify.wait_status("serial=up", since=n, within=3)
        assert time.monotonic() - t_ready < 1.0, time.monotonic() - t0
        g.send(RequestMeasurement(Module.IMU_HORIZON), seq=5)
        await g.wait(lambda: any(f.seq == 5 and f.is_response for _, f in g.frames()))
    finally:
        g.close()
        await relay.stop()
        await sim.stop()


async def test_one_disarm_setpoint_ends_a_bench_motor_test(tmp_path: Path) -> None:
    """OUTPUT 0.5 on the real quad-sim through the real relay; one disarm: motors 0 at once."""
    key_path, key = make_key(tmp_path)
    sim = await QuadSim.start(tmp_path / "fc")
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    g = await Ground.open(key, relay.listen)

    async def motors(seq: int) -> tuple[float, ...]:
        g.send(CurrOutput(Module.PWM_OUT), seq=seq)
        await g.wait(lambda: any(f.seq == seq and f.is_response for _, f in g.frames()))
        msg = next(from_frame(f) for _, f in g.frames() if f.seq == seq and f.is_response)
        assert isinstance(msg, CurrOutputResponse)
        return msg.values

    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()
        g.send(Output(Module.PWM_OUT, (0.5, 0.5, 0.5, 0.5)), seq=1)
        await g.wait(lambda: any(f.seq == 1 and f.is_response for _, f in g.frames()))
        assert await motors(2) == (0.5, 0.5, 0.5, 0.5)
        g.send(Setpoint(0.0, 0.0, 0.0, 0.0, 0), seq=3)  # one disarm, nothing else
        # Well inside the controller's 1 s bench timeout: the disarm stopped them.
        assert await motors(4) == (0.0, 0.0, 0.0, 0.0)
    finally:
        g.close()
        await relay.stop()
        await sim.stop()
