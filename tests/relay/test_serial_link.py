"""SerialLink in process on a real pty: writes never block, newer setpoints supersede."""

from __future__ import annotations

import asyncio
import os
import tty
from pathlib import Path

from relay.serial_link import SerialLink, is_pty
from shared.frame import Frame
from shared.messages import RequestMeasurement, Setpoint, encode, from_frame
from shared.stream import StreamDecoder


async def test_newer_setpoint_supersedes_unsent_one_and_loop_never_blocks(tmp_path: Path) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    link_path = tmp_path / "fc"
    link_path.symlink_to(os.ttyname(slave))
    states: list[bool] = []
    up = asyncio.Event()

    def on_state(s: bool) -> None:
        states.append(s)
        up.set()

    received: list[Frame] = []
    got = asyncio.Event()

    def on_frames(frames: list[Frame]) -> None:
        received.extend(frames)
        got.set()

    link = SerialLink(
        str(link_path),
        115200,
        on_frames=on_frames,
        on_state=on_state,
        on_written=lambda t: None,
    )
    task = asyncio.create_task(link.run())
    try:
        await asyncio.wait_for(up.wait(), 5)
        loop = asyncio.get_running_loop()
        # Nobody reads the master: the pty fills, the transport pauses us, our queue holds.
        last = b""
        t0 = loop.time()
        for k in range(20000):
            last = encode(Setpoint(0.1, 0.0, 0.0, (k % 3600) / 20.0, 1), k & 0xFFFF)
            link.send(last, setpoint=True)
            if k % 100 == 0:
                await asyncio.sleep(0)
        link.send(encode(RequestMeasurement(2), 1))  # non-setpoints are kept, in order
        assert loop.time() - t0 < 5.0  # never blocked on the full pty
        assert link.dropped["superseded"] > 0
        assert link.queued <= 2
        # Drain the master now: everything written so far, then the newest setpoint.
        dec = StreamDecoder()
        frames: list[Frame] = []
        done = asyncio.Event()

        def readable() -> None:
            frames.extend(dec.feed(os.read(master, 65536)))
            if frames and frames[-1].cmd == 0x0B:
                done.set()

        loop.add_reader(master, readable)
        try:
            await asyncio.wait_for(done.wait(), 10)
        finally:
            loop.remove_reader(master)
        sps = [from_frame(f) for f in frames if f.cmd == 0x10]
        assert encode(sps[-1], frames[-2].seq) == last
        assert dec.rejects.total() == 0  # whole frames only, never torn
        # The serial side also decodes what the controller sends.
        os.write(master, encode(RequestMeasurement(4), 5))
        await asyncio.wait_for(got.wait(), 5)
        assert received[0].seq == 5
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        link.close()
        await asyncio.sleep(0)
        os.close(master)
        os.close(slave)
    assert states == [True]


def test_is_pty_tells_a_pty_slave_from_other_files() -> None:
    """The yield after a write is for ptys only (see SerialLink._write_now)."""
    master, slave = os.openpty()
    r, w = os.pipe()
    null = os.open(os.devnull, os.O_RDONLY)
    try:
        assert is_pty(slave)
        assert not is_pty(master)  # the master side is not a device we write to
        assert not is_pty(null)
        assert not is_pty(r)
        assert not is_pty(-1)
    finally:
        for fd in (master, slave, r, w, null):
            os.close(fd)
