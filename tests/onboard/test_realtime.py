"""quad-sim as a real subprocess on a real pty, driven through pyserial with protocol frames."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import random
import signal
import sys
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import serial_asyncio

from shared.checker import Event
from shared.frame import Frame, encode_frame
from shared.ids import Cmd, Module, SetpointFlag, Status
from shared.messages import (
    CurrOutput,
    CurrOutputResponse,
    ErrorResponse,
    ListChecker,
    ListCheckerResponse,
    ListParam,
    ListParamResponse,
    ListSupported,
    ListSupportedResponse,
    Message,
    SetConfig,
    Setpoint,
    encode,
    from_frame,
)
from shared.models import TruthRecord
from shared.stream import StreamDecoder

QUAD_SIM = str(Path(sys.executable).with_name("quad-sim"))
TIMEOUT_S = 10.0


def _present(path: Path) -> bool:
    return os.path.lexists(path)


@dataclass
class Link:
    reader: asyncio.StreamReader
    writer: asyncio.StreamWriter
    decoder: StreamDecoder
    seq: int = 0

    async def ask(self, msg: Message) -> Message:
        self.seq += 1
        seq = self.seq
        self.writer.write(encode(msg, seq))
        await self.writer.drain()
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                for f in self.decoder.feed(await self.reader.read(4096)):
                    if f.seq == seq and f.cmd == (msg.cmd | 0x80):
                        return from_frame(f)

    def send(self, msg: Message) -> None:
        self.writer.write(encode(msg, 0))


@pytest.fixture
async def quad_sim(tmp_path: Path) -> AsyncIterator[tuple[asyncio.subprocess.Process, Path]]:
    link = tmp_path / "ttyQUAD"
    proc = await asyncio.create_subprocess_exec(
        QUAD_SIM,
        "--pty-link",
        str(link),
        "--seed",
        "1",
        "--truth-log",
        str(tmp_path / "truth.jsonl"),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30.0):
            line = await proc.stdout.readline()
        assert line.decode().strip() == f"ready {link}"
        yield proc, link
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def open_link(path: Path) -> Link:
    reader, writer = await serial_asyncio.open_serial_connection(url=str(path), baudrate=115200)
    return Link(reader, writer, StreamDecoder())


async def test_pty_link_serves_the_protocol_and_flies(
    quad_sim: tuple[asyncio.subprocess.Process, Path], tmp_path: Path
) -> None:
    proc, path = quad_sim
    assert path.is_symlink()
    link = await open_link(path)
    try:
        r = await link.ask(ListSupported())
        assert isinstance(r, ListSupportedResponse) and len(r.modules) == 8
        r = await link.ask(ListParam(Module.ATTITUDE_CTRL))
        assert isinstance(r, ListParamResponse)
        names = [p.name for p in r.params]
        assert "rate_kp" in names
        ok = await link.ask(SetConfig.f32(Module.ATTITUDE_CTRL, names.index("yaw_kp"), 2.5))
        assert ok.status == Status.OK
        bad = await link.ask(SetConfig.f32(Module.ATTITUDE_CTRL, names.index("yaw_kp"), 1e6))
        assert isinstance(bad, ErrorResponse) and bad.error == Status.OUT_OF_RANGE
        # garbage in front of a frame does not hide it
        link.writer.write(b"\x00\x57\xc9\xb7\xa5\xff\xff junk")
        link.writer.write(random.Random(5).randbytes(8192))
        r = await link.ask(ListSupported())
        assert isinstance(r, ListSupportedResponse)

        # arm, then fly at 10 Hz on an absolute schedule
        arm = int(SetpointFlag.ARM)
        # ARM at power 0 at 10 Hz, as the ground station does, until the controller
        # has armed (it refuses while its start-up gyro calibration runs)
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                link.send(Setpoint(0.0, 0, 0, 0, arm))
                chk = await link.ask(ListChecker())
                assert isinstance(chk, ListCheckerResponse)
                if any(e.code == Event.ARMED for e in chk.entries):
                    break
                await asyncio.sleep(0.1)
        loop = asyncio.get_running_loop()
        start = loop.time()
        for k in range(15):
            link.send(Setpoint(0.6, 0, 0, 0, arm))
            await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))
        r = await link.ask(CurrOutput(Module.PWM_OUT))
        assert isinstance(r, CurrOutputResponse) and len(r.values) == 4
        assert min(r.values) > 0.3, r.values
        # link loss: the controller watchdog fires after 1 s
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                chk = await link.ask(ListChecker())
                assert isinstance(chk, ListCheckerResponse)
                codes = [e.code for e in chk.entries]
                if Event.WATCHDOG_FIRED in codes:
                    break
                await asyncio.sleep(0.2)
        assert Event.ARMED in codes
        assert Event.BAD_FRAME in codes  # the junk written above
        fired = next(e for e in chk.entries if e.code == Event.WATCHDOG_FIRED)
        armed = next(e for e in chk.entries if e.code == Event.ARMED)
        assert 1.2 <= (fired.time_ms - armed.time_ms) / 1000.0 <= 4.0
        r = await link.ask(CurrOutput(Module.PWM_OUT))
        assert isinstance(r, CurrOutputResponse) and max(r.values) < 0.45  # descending
        # relay-level commands are ignored (no answer); the link still answers after
        link.writer.write(encode_frame(Frame(cmd=Cmd.HELLO, seq=1)))
        r = await link.ask(ListSupported())
        assert isinstance(r, ListSupportedResponse)
    finally:
        link.writer.close()

    # a client may close the link and come back (a relay restart)
    link = await open_link(path)
    try:
        r = await link.ask(ListSupported())
        assert isinstance(r, ListSupportedResponse)
    finally:
        link.writer.close()

    # clean exit on SIGTERM within a second (generous here), symlink removed
    proc.send_signal(signal.SIGTERM)
    async with asyncio.timeout(5.0):
        rc = await proc.wait()
    assert rc == 0
    assert not _present(path)
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    assert len(lines) > 50
    recs = [TruthRecord.model_validate(json.loads(x)) for x in lines]
    assert max(max(r.motors) for r in recs) > 0.3
    dt = [b.t - a.t for a, b in itertools.pairwise(recs)]
    assert max(dt) <= 0.021


async def test_sigint_exits_quickly(quad_sim: tuple[asyncio.subprocess.Process, Path]) -> None:
    proc, path = quad_sim
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    proc.send_signal(signal.SIGINT)
    async with asyncio.timeout(5.0):
        rc = await proc.wait()
    assert rc == 0
    assert loop.time() - t0 < 2.0
    assert not _present(path)


async def test_bad_config_is_one_line_exit_2(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[plant]\nmass_kg = 'heavy'\n")
    proc = await asyncio.create_subprocess_exec(
        QUAD_SIM,
        "--pty-link",
        str(tmp_path / "l"),
        "--config",
        str(cfg),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    async with asyncio.timeout(30.0):
        out, err = await proc.communicate()
    assert proc.returncode == 2
    assert out == b""
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "plant.mass_kg" in lines[0]
    assert not _present(tmp_path / "l")


async def test_serial_mode_on_an_existing_device(tmp_path: Path) -> None:
    """--serial opens a device by path (here the slave end of a pty this test owns)."""
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    name = os.ttyname(slave)
    proc = await asyncio.create_subprocess_exec(
        QUAD_SIM,
        "--serial",
        name,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30.0):
            line = await proc.stdout.readline()
        assert line.decode().strip() == f"ready {name}"
        loop = asyncio.get_running_loop()
        got = asyncio.Queue[bytes]()
        os.set_blocking(master, False)
        loop.add_reader(master, lambda: got.put_nowait(os.read(master, 4096)))
        os.write(master, encode(ListSupported(), 42))
        dec = StreamDecoder()
        async with asyncio.timeout(TIMEOUT_S):
            frames: list[Frame] = []
            while not frames:
                frames = dec.feed(await got.get())
        loop.remove_reader(master)
        r = from_frame(frames[0])
        assert isinstance(r, ListSupportedResponse) and frames[0].seq == 42
        proc.send_signal(signal.SIGTERM)
        async with asyncio.timeout(5.0):
            assert await proc.wait() == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        os.close(master)
        os.close(slave)
