"""The relay with the simulated flight controller behind it: real `relay`, real `quad-sim`."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import time
from pathlib import Path

import pytest

from onboard.checker import Event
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


async def test_link_loss_lands_the_simulated_vehicle(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    truth = tmp_path / "truth.jsonl"
    sim = await QuadSim.start(tmp_path / "fc", "--truth-log", str(truth))
    relay = await RelayProc.start(
        tmp_path,
        *base_args(tmp_path, key_path),
        "--link-timeout",
        "0.3",
        "--failsafe-power",
        "0.3",
        "--failsafe-duration",
        "1.0",
    )
    g = await Ground.open(key, relay.listen)
    try:
        await relay.notify.wait_status("serial=up")
        assert await g.join()
        loop = asyncio.get_running_loop()

        # Arm at zero power (the normal way) at 10 Hz until the controller's checker
        # log shows it armed (it refuses while its start-up gyro calibration runs).
        def armed() -> bool:
            for _, f in g.frames():
                msg = from_frame(f)
                if isinstance(msg, ListCheckerResponse) and any(
                    e.code == Event.ARMED for e in msg.entries
                ):
                    return True
            return False

        k = 0
        start = loop.time()
        async with asyncio.timeout(5.0):
            while not armed():
                g.send(Setpoint(0.0, 0.0, 0.0, 30.0, ARM), seq=k)
                g.send(ListChecker(), seq=1000 + k)
                k += 1
                await asyncio.sleep(max(0.0, start + k * 0.1 - loop.time()))
        # Then fly at 0.5 for a second.
        start = loop.time()
        for j in range(10):
            g.send(Setpoint(0.5, 0.0, 0.0, 30.0, ARM), seq=k + j)
            await asyncio.sleep(max(0.0, start + (j + 1) * 0.1 - loop.time()))
        t_lost = time.monotonic()
        # The link goes silent: the relay flies the failsafe, then lands (disarms).
        await g.wait(lambda: any(s.state == RelayState.LANDED for _, s in g.statuses()), within=5)
        assert time.monotonic() - t_lost < 3.0
        await asyncio.sleep(0.3)
        await sim.stop()  # flushes the truth log
        records = [json.loads(line) for line in truth.read_text().splitlines() if line]
        flags_seen = [int(r["setpoint"][4]) for r in records]
        fs = [r for r in records if int(r["setpoint"][4]) == ARM | SetpointFlag.FAILSAFE]
        assert fs, set(flags_seen)
        for r in fs:
            assert r["setpoint"][0] <= 0.3 + 1e-6  # min(0.5, failsafe_power)
            assert r["setpoint"][1] == 0.0 and r["setpoint"][2] == 0.0
            assert abs(r["setpoint"][3] - 30.0) < 1e-4
        assert flags_seen[-1] == 0  # disarmed at the end
        assert max(records[-1]["motors"]) <= 0.05
        st = g.statuses()[-1][1]
        assert st.failsafe_count == 1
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
