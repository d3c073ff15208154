"""Real-time runner: the lockstep :class:`~onboard.sim.Simulation`, paced by the wall clock,
serving the Connection protocol on a serial link (a pty it creates, or a device).

One asyncio loop. A periodic tick (:class:`~shared.schedule.Periodic`, absolute
deadlines, :data:`TICK_HZ`) advances the simulation to the wall-clock time; bytes
from the link go through :class:`~shared.stream.StreamDecoder` and each frame is
served at the current simulated time; responses are written without blocking (a pty whose other end
nobody reads drops what does not fit, counted).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import os
import signal
import tty
from collections.abc import Callable
from pathlib import Path
from typing import IO, Protocol

from onboard.errors import OnboardError
from onboard.sim import Simulation
from shared.frame import Frame, encode_frame
from shared.schedule import Periodic
from shared.stream import StreamDecoder

log = logging.getLogger(__name__)

TICK_HZ = 200.0
"""Wall-clock ticks per second; each advances the simulation to the current time."""
TRUTH_HZ = 50.0
QUIET_FLUSH_S = 0.05
"""A partial frame older than this is given up (StreamDecoder.flush)."""
MAX_CATCH_UP_S = 0.5
"""When the simulation lags the wall clock by more than this, it slips instead of racing."""
TRUTH_FLUSH_S = 0.2
SERIAL_OPEN_TIMEOUT_S = 5.0


class SerialLinkError(OnboardError, OSError):
    """The serial link could not be set up; ``str()`` is one line."""


class Link(Protocol):
    def write(self, data: bytes) -> None: ...
    def close(self) -> None: ...


class PtyLink:
    """A pseudo-terminal in raw mode, with ``path`` a symbolic link to its slave end."""

    def __init__(
        self, path: Path, loop: asyncio.AbstractEventLoop, on_data: Callable[[bytes], None]
    ) -> None:
        self.path = path
        self.loop = loop
        self.on_data = on_data
        self.dropped_bytes = 0
        if path.exists() and not path.is_symlink():
            raise SerialLinkError(f"{path}: exists and is not a symbolic link; not replacing it")
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.slave_name = os.ttyname(self.slave)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, path)
        except OSError as exc:
            os.close(self.master)
            os.close(self.slave)
            raise SerialLinkError(f"{path}: cannot create symbolic link: {exc.strerror}") from None
        self._out = bytearray()
        self._writing = False
        loop.add_reader(self.master, self._readable)
        log.info("pty %s -> %s", path, self.slave_name)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        if data:
            self.on_data(data)

    def write(self, data: bytes) -> None:
        self._out += data
        self._flush()

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self.master, self._out)
            except BlockingIOError:
                break
            except OSError as exc:
                log.debug("pty write failed: %s", exc)
                self.dropped_bytes += len(self._out)
                self._out.clear()
                break
            del self._out[:n]
        if self._out and not self._writing:
            self._writing = True
            self.loop.add_writer(self.master, self._writable)
        if len(self._out) > 65536:
            # nobody reads the other end: keep the newest responses only
            self.dropped_bytes += len(self._out)
            self._out.clear()

    def _writable(self) -> None:
        self._flush()
        if not self._out and self._writing:
            self._writing = False
            self.loop.remove_writer(self.master)

    def close(self) -> None:
        self.loop.remove_reader(self.master)
        if self._writing:
            self.loop.remove_writer(self.master)
        with contextlib.suppress(OSError):
            if self.path.is_symlink() and os.readlink(self.path) == self.slave_name:
                self.path.unlink()
        os.close(self.master)
        os.close(self.slave)


class _SerialProtocol(asyncio.Protocol):
    def __init__(self, on_data: Callable[[bytes], None], lost: asyncio.Event) -> None:
        self.on_data = on_data
        self.lost = lost
        self.was_lost = False
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.is_set():
            log.warning("serial link lost: %s", exc)
            self.was_lost = True
        self.lost.set()


class SerialLink:
    """An existing serial device opened with pyserial-asyncio."""

    def __init__(self, proto: _SerialProtocol) -> None:
        self.proto = proto

    @classmethod
    async def open(
        cls, path: str, baud: int, on_data: Callable[[bytes], None], lost: asyncio.Event
    ) -> SerialLink:
        import serial_asyncio

        loop = asyncio.get_running_loop()
        proto = _SerialProtocol(on_data, lost)
        try:
            async with asyncio.timeout(SERIAL_OPEN_TIMEOUT_S):
                await serial_asyncio.create_serial_connection(
                    loop, lambda: proto, url=path, baudrate=baud
                )
        except TimeoutError:
            raise SerialLinkError(f"{path}: opening the serial device timed out") from None
        except Exception as exc:  # pyserial raises SerialException (an OSError subclass)
            raise SerialLinkError(f"{path}: cannot open serial device: {exc}") from None
        return cls(proto)

    def write(self, data: bytes) -> None:
        if self.proto.transport is not None and not self.proto.transport.is_closing():
            self.proto.transport.write(data)

    def close(self) -> None:
        if self.proto.transport is not None:
            self.proto.transport.close()


class Runner:
    """Serves one simulation on one link in real time."""

    def __init__(self, sim: Simulation, truth_log: IO[str] | None = None) -> None:
        self.sim = sim
        self.decoder = StreamDecoder()
        self.truth_log = truth_log
        self.link: Link | None = None
        self._last_rx = 0.0
        self._rejects_seen = 0
        self.frames_in = 0
        self.frames_out = 0

    def on_data(self, data: bytes) -> None:
        loop = asyncio.get_running_loop()
        self._last_rx = loop.time()
        self._serve(self.decoder.feed(data))

    def _serve(self, frames: list[Frame]) -> None:
        sim = self.sim
        for f in frames:
            self.frames_in += 1
            reply = sim.handle_frame(f)
            if reply is not None and self.link is not None:
                self.link.write(encode_frame(reply))
                self.frames_out += 1
        total = sum(self.decoder.rejects.values())
        if total != self._rejects_seen:
            sim.fc.note_bad_frames(sim.t, total - self._rejects_seen)
            self._rejects_seen = total

    async def run(self, stop: asyncio.Event) -> None:
        """Tick until ``stop`` is set (on the absolute schedule of :class:`Periodic`)."""
        loop = asyncio.get_running_loop()
        sim = self.sim
        period = 1.0 / TICK_HZ
        start = loop.time()
        offset = sim.t  # simulated time at ``start``
        truth_every = max(1, round(1.0 / (TRUTH_HZ * sim.dt)))
        next_truth = sim.k
        last_flush = start

        def tick(_k: int) -> bool:
            nonlocal offset, next_truth, last_flush
            # a tick is short (5 ms), so a signal is noticed within one
            if stop.is_set():
                return False
            now = loop.time()
            target = offset + (now - start)
            if target - sim.t > MAX_CATCH_UP_S:
                log.warning("simulation lags the wall clock by %.2f s: slipping", target - sim.t)
                offset -= target - sim.t - period
                target = offset + (now - start)
            if self.truth_log is None:
                sim.step_until(target)
            else:
                while sim.t < target - 1e-9:
                    if sim.k >= next_truth:
                        self.truth_log.write(json.dumps(sim.truth()) + "\n")
                        next_truth = sim.k + truth_every
                    sim.step()
                if now - last_flush >= TRUTH_FLUSH_S:
                    self.truth_log.flush()
                    last_flush = now
            if self.decoder.buffered and now - self._last_rx > QUIET_FLUSH_S:
                self._serve(self.decoder.flush())
            return True

        if not stop.is_set():
            await Periodic(period, tick, offset_s=period).run(start)
        if self.truth_log is not None:
            self.truth_log.flush()


async def serve(
    sim: Simulation,
    *,
    pty_path: Path | None = None,
    serial_path: str | None = None,
    baud: int = 115200,
    truth_log: IO[str] | None = None,
    on_ready: Callable[[str], None] | None = None,
) -> int:
    """Run until SIGINT/SIGTERM (exit status 0) or until the serial device goes away (1)."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    runner = Runner(sim, truth_log)
    link: Link
    serial: SerialLink | None = None
    if pty_path is not None:
        link = PtyLink(pty_path, loop, runner.on_data)
        name = str(pty_path)
    else:
        assert serial_path is not None
        serial = await SerialLink.open(serial_path, baud, runner.on_data, stop)
        link = serial
        name = serial_path
    runner.link = link
    try:
        if on_ready is not None:
            on_ready(name)
        await runner.run(stop)
    finally:
        link.close()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        log.info(
            "stopped: %d frames in, %d out, rejects %s, counters %s",
            runner.frames_in,
            runner.frames_out,
            dict(runner.decoder.rejects),
            sim.fc.counters,
        )
    return 1 if serial is not None and serial.proto.was_lost else 0
