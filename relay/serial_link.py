"""The serial side: a link that comes and goes, and writes that never block.

* The device may be missing at start, vanish (USB replug, pty closed) and come
  back: :meth:`SerialLink.run` retries every :data:`RETRY_INTERVAL_S` and
  reports the link state through ``on_state``.
* Outgoing frames wait in a small queue of our own; bytes go to the transport
  only while its write buffer is below :data:`WRITE_HIGH_WATER_BYTES` (the
  transport calls ``pause_writing`` above it and ``resume_writing`` when it
  has drained). A newer SETPOINT replaces an older one that is still queued:
  at 115200 baud a backlog of stale setpoints is worse than a drop.
* Incoming bytes go through :class:`shared.stream.StreamDecoder`; after
  :data:`QUIET_FLUSH_S` without bytes the decoder is flushed, so a corrupted
  length field cannot hold good frames back.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import stat
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import serial
import serial_asyncio

from shared.frame import Frame
from shared.stream import StreamDecoder

log = logging.getLogger(__name__)

RETRY_INTERVAL_S = 0.2
"""How often a missing device is tried again (the relay reopens within 1 s of its return)."""
QUIET_FLUSH_S = 0.05
WRITE_HIGH_WATER_BYTES = 256
"""Transport buffer size above which no more bytes are handed over (~22 ms at 115200 baud)."""
FLAP_LOG_INTERVAL_S = 10.0
"""A device that keeps vanishing is reported at most once per this many seconds."""
MAX_QUEUE_FRAMES = 32
"""Our own queue; beyond it the oldest frame is dropped (and counted)."""


PTY_SLAVE_MAJORS = range(136, 144)
"""Linux device majors of UNIX 98 pty slaves (Documentation/admin-guide/devices.txt)."""


def is_pty(fd: int) -> bool:
    """True when ``fd`` is the slave side of a pseudo-terminal (Linux)."""
    if fd < 0:
        return False
    try:
        st = os.fstat(fd)
    except OSError:
        return False
    return stat.S_ISCHR(st.st_mode) and os.major(st.st_rdev) in PTY_SLAVE_MAJORS


class ByteDecoder(Protocol):
    """What the link needs of a stream decoder (:class:`shared.stream.StreamDecoder`,
    :class:`shared.msp.MspDecoder`)."""

    @property
    def buffered(self) -> int: ...
    def feed(self, data: bytes) -> Sequence[Any]: ...
    def flush(self) -> Sequence[Any]: ...
    def reset(self) -> None: ...


@dataclass(slots=True)
class _Out:
    data: bytes
    setpoint: bool
    t_in: float | None


class _Protocol(asyncio.Protocol):
    def __init__(self, link: SerialLink) -> None:
        self.link = link
        self.lost = asyncio.Event()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        pass

    def data_received(self, data: bytes) -> None:
        self.link._on_bytes(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()

    def pause_writing(self) -> None:
        self.link._paused = True

    def resume_writing(self) -> None:
        self.link._paused = False
        self.link._pump()


class SerialLink:
    """Owns the serial device: reconnects, decodes, and writes without blocking."""

    def __init__(
        self,
        path: str,
        baud: int,
        *,
        on_frames: Callable[[list[Frame]], None] | Callable[[list[Any]], None],
        on_state: Callable[[bool], None],
        on_written: Callable[[float | None], None],
        decoder: ByteDecoder | None = None,
    ) -> None:
        """``path`` is a device path or a pyserial URL (``socket://127.0.0.1:5761``);
        ``decoder`` defaults to the quadlink frame decoder."""
        self.path = path
        self.baud = baud
        self._on_frames: Callable[[list[Any]], None] = on_frames
        self._on_state = on_state
        self._on_written = on_written
        self.decoder: Any = StreamDecoder() if decoder is None else decoder
        self.dropped: Counter[str] = Counter()
        self.opens = 0
        self._transport: asyncio.Transport | None = None
        self._queue: deque[_Out] = deque()
        self._paused = False
        self._flush_handle: asyncio.TimerHandle | None = None
        self._fd = -1
        self._pty = False
        self._losses = 0
        self._last_loss_log = -FLAP_LOG_INTERVAL_S

    @property
    def up(self) -> bool:
        return self._transport is not None

    # ---------------------------------------------------------------- writing

    def send(self, data: bytes, *, setpoint: bool = False, t_in: float | None = None) -> bool:
        """Queue one frame for the serial link; False (and counted) when the link is down."""
        tr = self._transport
        if tr is None:
            self.dropped["serial_down"] += 1
            return False
        if (
            not self._queue
            and not self._paused
            and self._fd >= 0
            and not tr.get_write_buffer_size()
            and not tr.is_closing()
        ):
            self._write_now(tr, data)
            self._on_written(t_in)
            return True
        if setpoint:
            for i, item in enumerate(self._queue):
                if item.setpoint:
                    del self._queue[i]
                    self.dropped["superseded"] += 1
                    break
        if len(self._queue) >= MAX_QUEUE_FRAMES:
            self._queue.popleft()
            self.dropped["queue_full"] += 1
        self._queue.append(_Out(data, setpoint, t_in))
        self._pump()
        return True

    def _write_now(self, tr: asyncio.Transport, data: bytes) -> None:
        """Nothing queued or buffered: write to the (non-blocking) fd at once, not one
        loop turn later; the transport takes any remainder (and reports errors).

        On a pty (quad-sim, the benchmarks, the tests) the CPU is handed over after a
        complete write (``sched_yield``): a pty passes written bytes to its reader from
        a kernel worker on this CPU, which on Linux 6.x (EEVDF) waits until we sleep
        or yield, so every microsecond of bookkeeping after the write was added to
        the latency (measured: 200 µs of work after a write added ~150 µs; with the
        yield, ~30 µs). USB serial drivers submit the bytes within write() itself, so
        there is no yield there (it would only give the CPU to whatever else runs).
        """
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError:
            self._fd = -1  # the transport's own write reports the error
            n = 0
        if n == len(data):
            if self._pty:
                os.sched_yield()
        else:
            tr.write(data[n:])

    @property
    def queued(self) -> int:
        return len(self._queue)

    def _pump(self) -> None:
        tr = self._transport
        while self._queue and tr is not None and not self._paused and not tr.is_closing():
            item = self._queue.popleft()
            data = item.data
            if self._fd >= 0 and tr.get_write_buffer_size() == 0:
                # Nothing buffered: write now (non-blocking) instead of one loop turn later,
                # as asyncio's own transports do; the transport takes any remainder.
                try:
                    data = data[os.write(self._fd, data) :]
                except BlockingIOError:
                    pass
                except OSError:
                    self._fd = -1  # the transport's own write reports the error
            if data:
                tr.write(data)
            self._on_written(item.t_in)

    # ---------------------------------------------------------------- reading

    def _on_bytes(self, data: bytes) -> None:
        frames = list(self.decoder.feed(data))
        loop = asyncio.get_running_loop()
        if self._flush_handle is not None:
            self._flush_handle.cancel()
        self._flush_handle = (
            loop.call_later(QUIET_FLUSH_S, self._quiet) if self.decoder.buffered else None
        )
        if frames:
            self._on_frames(frames)

    def _quiet(self) -> None:
        self._flush_handle = None
        frames = list(self.decoder.flush())
        if frames:
            self._on_frames(frames)

    # ---------------------------------------------------------------- lifecycle

    async def run(self) -> None:
        """Open, wait for loss, reopen; forever (cancel to stop)."""
        loop = asyncio.get_running_loop()
        missing_since: float | None = None
        while True:
            proto = _Protocol(self)
            try:
                transport, _ = await serial_asyncio.create_serial_connection(
                    loop, lambda p=proto: p, self.path, baudrate=self.baud, exclusive=True
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                if missing_since is None:
                    missing_since = time.monotonic()
                    log.warning(
                        "serial %s: not available (%s); retrying every %.1f s",
                        self.path,
                        str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                        RETRY_INTERVAL_S,
                    )
                await asyncio.sleep(RETRY_INTERVAL_S)
                continue
            if missing_since is not None:
                log.log(
                    logging.INFO if self._losses == 0 else logging.DEBUG,  # quiet when flapping
                    "serial %s: open after %.1f s",
                    self.path,
                    time.monotonic() - missing_since,
                )
            else:
                log.info("serial %s: open at %d baud", self.path, self.baud)
            missing_since = None
            transport.set_write_buffer_limits(high=WRITE_HIGH_WATER_BYTES, low=0)
            ser = transport.get_extra_info("serial")
            fd = getattr(ser, "fd", None)  # a socket:// URL has no fd: the transport writes
            self._fd = fd if isinstance(fd, int) else -1
            if self._fd >= 0:
                os.set_blocking(self._fd, False)
            self._pty = is_pty(self._fd)
            self._transport = transport
            self._paused = False
            self.decoder.reset()
            self.opens += 1
            self._on_state(True)
            try:
                await proto.lost.wait()
            finally:
                self._drop_transport()
            self._losses += 1
            if self._flap_level() == logging.WARNING:
                more = self._losses - 1
                log.warning(
                    "serial %s: lost; reopening%s",
                    self.path,
                    f" ({more} more losses since the last report)" if more else "",
                )
                self._losses = 0
                self._last_loss_log = time.monotonic()
            else:
                log.debug("serial %s: lost; reopening", self.path)
            self._on_state(False)
            missing_since = time.monotonic()
            await asyncio.sleep(RETRY_INTERVAL_S)

    def _flap_level(self) -> int:
        """WARNING/INFO normally; DEBUG while the device flaps (a line per outage at most
        every FLAP_LOG_INTERVAL_S), so a bad cable cannot fill the disk with logs."""
        if time.monotonic() - self._last_loss_log < FLAP_LOG_INTERVAL_S:
            return logging.DEBUG
        return logging.WARNING

    def _drop_transport(self) -> None:
        tr = self._transport
        self._transport = None
        self._fd = -1
        self._paused = False
        if self._queue:
            self.dropped["serial_down"] += len(self._queue)
            self._queue.clear()
        if self._flush_handle is not None:
            self._flush_handle.cancel()
            self._flush_handle = None
        if tr is not None and not tr.is_closing():
            self._abort(tr)

    @staticmethod
    def _abort(tr: asyncio.Transport) -> None:
        # Discard unsent output first: the transport's close path calls tcdrain(),
        # which would block on a device that stopped reading.
        ser = tr.get_extra_info("serial")
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.reset_output_buffer()
        tr.abort()

    def close(self) -> None:
        """Drop the link now (shutdown)."""
        self._drop_transport()
