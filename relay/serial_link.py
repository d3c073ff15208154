"""The serial side: a link that comes and goes, and writes that never block.

* The device may be missing at start, vanish (USB replug, pty closed) and come
  back: :meth:`SerialLink.run` retries every :data:`RETRY_INTERVAL_S` and
  reports the link state through ``on_state``.
* Outgoing frames wait in a small queue of our own, bounded by age: a
  frame older than ``max_age_s`` (the freshness window) is never written, a newer
  SETPOINT replaces the armed ones still queued, a disarm goes first. On a device
  (an fd) bytes go to the OS only while it holds less than
  :data:`WRITE_HIGH_WATER_BYTES` for the device (TIOCOUTQ) and only as much as the
  fd takes (the rest of a torn frame waits for writability); nothing waits in the
  transport's buffer, where no age could be checked. What the OS held for a device
  that took nothing for ``max_age_s`` is discarded (TCOFLUSH). A pty cannot say what
  its reader has not read yet (TIOCOUTQ is 0): there the bound holds from the moment
  the pty stops taking bytes. ``socket://`` URLs (no fd) write through the transport
  (``pause_writing`` / ``resume_writing``).
* Incoming bytes go through :class:`shared.stream.StreamDecoder`; after
  :data:`QUIET_FLUSH_S` without bytes the decoder is flushed, so a corrupted
  length field cannot hold good frames back.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import os
import stat
import struct
import termios
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import serial
import serial_asyncio

from shared.defaults import MAX_AGE_S
from shared.frame import Frame
from shared.ids import Cmd, SetpointFlag
from shared.stream import StreamDecoder

log = logging.getLogger(__name__)

RETRY_INTERVAL_S = 0.2
"""How often a missing device is tried again (the relay reopens within 1 s of its return)."""
QUIET_FLUSH_S = 0.05
WRITE_HIGH_WATER_BYTES = 256
"""Bytes the OS may hold for a device (TIOCOUTQ), or a ``socket://`` transport may buffer,
before no more are handed over (~22 ms at 115200 baud)."""
FLAP_LOG_INTERVAL_S = 10.0
"""A device that keeps vanishing is reported at most once per this many seconds."""
MAX_QUEUE_FRAMES = 32
"""Our own queue; beyond it the oldest frame is dropped (and counted)."""
OS_POLL_S = 0.005
"""While the OS holds WRITE_HIGH_WATER_BYTES for the device, look again this often."""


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
    disarm: bool
    t_in: float | None
    born: float
    """When the frame's datagram arrived (``t_in``) or, for the relay's own frames, when
    it was queued (``time.perf_counter``): its age is counted from here."""


SETPOINT_FRAME_BYTES = 12 + 17
SETPOINT_V_FRAME_BYTES = 12 + 22
_SETPOINT_FLAGS_AT = 10 + 16
_ARM_BIT = int(SetpointFlag.ARM)


def is_quadlink_disarm(data: bytes) -> bool:
    """A quadlink SETPOINT (or v3 SETPOINT_V) frame with ARM clear (flags byte at offset
    26 in both, see docs/PROTOCOL.md sections 1, 2 and 8)."""
    n, cmd = len(data), data[6] if len(data) > 6 else -1
    return (
        (n == SETPOINT_FRAME_BYTES and cmd == Cmd.SETPOINT)
        or (n == SETPOINT_V_FRAME_BYTES and cmd == Cmd.SETPOINT_V)
    ) and not data[_SETPOINT_FLAGS_AT] & _ARM_BIT


def _os_queued(fd: int) -> int:
    """Bytes the OS holds for the device, not yet sent (TIOCOUTQ); 0 where the driver
    does not say (a pty always says 0)."""
    try:
        return int(struct.unpack("i", fcntl.ioctl(fd, termios.TIOCOUTQ, b"\0\0\0\0"))[0])
    except OSError:
        return 0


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
        max_age_s: float = MAX_AGE_S,
    ) -> None:
        """``path`` is a device path or a pyserial URL (``socket://127.0.0.1:5761``);
        ``decoder`` defaults to the quadlink frame decoder (and then a quadlink SETPOINT
        with ARM clear is a disarm, which goes first); ``max_age_s``: a frame waiting
        longer than this is never written."""
        self.path = path
        self.baud = baud
        self._on_frames: Callable[[list[Any]], None] = on_frames
        self._on_state = on_state
        self._on_written = on_written
        self.decoder: Any = StreamDecoder() if decoder is None else decoder
        self._is_disarm: Callable[[bytes], bool] = (
            is_quadlink_disarm if decoder is None else (lambda _data: False)
        )
        self.max_age_s = max_age_s
        self._pending = b""
        """The rest of a frame the device took only part of (it must be completed)."""
        self._pending_t_in: float | None = None
        self._writer_on = False
        self._retry: asyncio.TimerHandle | None = None
        self._backlog_since: float | None = None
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
        """Queue one frame for the serial link; False (and counted) when the link is down.

        What waits is bounded by age: a frame older than ``max_age_s`` is
        never written (``stale``), a newer SETPOINT replaces the armed ones still
        queued (``superseded``), and a disarm goes before everything queued (the armed
        setpoints queued before it are dropped: they must never fly after it)."""
        tr = self._transport
        if tr is None:
            self.dropped["serial_down"] += 1
            return False
        if not self._queue and not self._pending and self._can_write_now(tr):
            self._write_now(tr, data, t_in, setpoint)
            return True
        disarm = setpoint and self._is_disarm(data)
        item = _Out(data, setpoint, disarm, t_in, time.perf_counter() if t_in is None else t_in)
        q = self._queue
        if setpoint:
            kept = [o for o in q if not o.setpoint or (o.disarm and not disarm)]
            if len(kept) != len(q):
                self.dropped["superseded"] += len(q) - len(kept)
                q.clear()
                q.extend(kept)
        if disarm:
            q.appendleft(item)
        else:
            if len(q) >= MAX_QUEUE_FRAMES:
                q.popleft()
                self.dropped["queue_full"] += 1
            q.append(item)
        self._pump()
        return True

    def _can_write_now(self, tr: asyncio.Transport) -> bool:
        if tr.is_closing() or self._paused or tr.get_write_buffer_size():
            return False
        # a pty always says 0 (the module doc): no ioctl on the hot path for nothing
        return self._fd < 0 or self._pty or _os_queued(self._fd) < WRITE_HIGH_WATER_BYTES

    def _write_now(
        self, tr: asyncio.Transport, data: bytes, t_in: float | None, setpoint: bool
    ) -> None:
        """Nothing queued or buffered: write to the (non-blocking) fd at once, not one
        loop turn later. A remainder the device did not take waits in ``_pending``
        (written when the fd is writable; never in the transport's buffer, where no age
        could be checked). Without an fd (``socket://``) the transport writes.

        On a pty (quad-sim, the benchmarks, the tests) the CPU is handed over after a
        complete write (``sched_yield``): a pty passes written bytes to its reader from
        a kernel worker on this CPU, which on Linux 6.x (EEVDF) waits until we sleep
        or yield, so every microsecond of bookkeeping after the write was added to
        the latency (measured: 200 µs of work after a write added ~150 µs; with the
        yield, ~30 µs). USB serial drivers submit the bytes within write() itself, so
        there is no yield there (it would only give the CPU to whatever else runs).
        """
        if self._fd < 0:
            tr.write(data)
            self._on_written(t_in)
            return
        n = self._write_fd(data)
        if n == len(data):
            if self._pty:
                os.sched_yield()
            self._on_written(t_in)
        elif n == 0 and self._fd >= 0:
            # The device takes nothing now: the frame waits in the queue, aged.
            born = time.perf_counter() if t_in is None else t_in
            disarm = setpoint and self._is_disarm(data)
            self._queue.appendleft(_Out(data, setpoint, disarm, t_in, born))
            self._want_writable()
        elif self._fd >= 0:
            self._pending, self._pending_t_in = data[n:], t_in
            self._want_writable()
        else:
            tr.write(data[n:])  # the fd failed: the transport reports the error
            self._on_written(t_in)

    def _write_fd(self, data: bytes) -> int:
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0
        except OSError:
            self._fd = -1  # the transport's own write reports the error
            return 0

    @property
    def queued(self) -> int:
        return len(self._queue)

    def _pump(self) -> None:
        tr = self._transport
        if tr is None or tr.is_closing():
            return
        if self._fd < 0:
            self._pump_transport(tr)
            return
        while True:
            if self._pending:
                n = self._write_fd(self._pending)
                if self._fd < 0:
                    return
                self._pending = self._pending[n:]
                if self._pending:
                    self._want_writable()
                    return
                self._on_written(self._pending_t_in)
            if not self._queue:
                break
            if self._os_backlog():
                return
            item = self._queue[0]
            if time.perf_counter() - item.born > self.max_age_s:
                self._queue.popleft()
                self.dropped["stale"] += 1
                continue
            n = self._write_fd(item.data)
            if self._fd < 0:
                return
            if n == 0:
                self._want_writable()
                return
            self._queue.popleft()
            self._pending, self._pending_t_in = item.data[n:], item.t_in
            if not self._pending:
                self._on_written(item.t_in)
        self._stop_writable()

    def _pump_transport(self, tr: asyncio.Transport) -> None:
        """``socket://`` (no fd): the transport buffers, with pause/resume_writing."""
        while self._queue and not self._paused:
            item = self._queue.popleft()
            if time.perf_counter() - item.born > self.max_age_s:
                self.dropped["stale"] += 1
                continue
            tr.write(item.data)
            self._on_written(item.t_in)

    def _os_backlog(self) -> bool:
        """True while the OS holds WRITE_HIGH_WATER_BYTES or more for the device (then
        look again in OS_POLL_S). Held that long for ``max_age_s`` (the device stopped
        taking bytes), what the OS holds is discarded (TCOFLUSH): it is too old to fly."""
        queued = _os_queued(self._fd)
        if queued < WRITE_HIGH_WATER_BYTES:
            self._backlog_since = None
            return False
        now = time.perf_counter()
        if self._backlog_since is None:
            self._backlog_since = now
        elif now - self._backlog_since > self.max_age_s:
            with contextlib.suppress(OSError, termios.error):
                termios.tcflush(self._fd, termios.TCOFLUSH)
            self.dropped["flushed"] += 1
            log.warning(
                "serial %s: the device took nothing for %.1f s; discarded the %d bytes "
                "the OS still held for it",
                self.path,
                now - self._backlog_since,
                queued,
            )
            self._backlog_since = None
            self._pending = b""
            return False
        if self._retry is None:
            self._retry = asyncio.get_running_loop().call_later(OS_POLL_S, self._retry_pump)
        return True

    def _retry_pump(self) -> None:
        self._retry = None
        self._pump()

    def _want_writable(self) -> None:
        if not self._writer_on and self._fd >= 0:
            asyncio.get_running_loop().add_writer(self._fd, self._pump)
            self._writer_on = True

    def _stop_writable(self) -> None:
        if self._writer_on:
            if self._fd >= 0:
                asyncio.get_running_loop().remove_writer(self._fd)
            self._writer_on = False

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
        self._stop_writable()
        if self._retry is not None:
            self._retry.cancel()
            self._retry = None
        self._transport = None
        self._fd = -1
        self._paused = False
        self._pending = b""
        self._backlog_since = None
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
