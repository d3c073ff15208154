"""MSP v1 framing (MultiWii Serial Protocol, as Betaflight speaks it): pure functions over bytes.

A v1 frame (``src/main/msp/msp_serial.c`` in the Betaflight tree)::

    +-----+-----+-----+------+-----+-----------------+----------+
    | '$' | 'M' | dir | size | cmd | payload (size)  | checksum |
    +-----+-----+-----+------+-----+-----------------+----------+
       1     1     1     1      1        size             1

    dir       '<' to the flight controller, '>' a reply, '!' an error reply
              (unknown command or a handler that failed)
    checksum  XOR of size, cmd and every payload byte

A payload of 255 bytes or more goes in a *jumbo* frame: ``size`` is 255 and a
little-endian ``u16`` with the real size follows ``cmd`` (the checksum covers it)::

    '$' 'M' dir 0xFF cmd size_lo size_hi payload checksum

Everything is little-endian. :class:`MspDecoder` resyncs like
:class:`shared.stream.StreamDecoder`: scan for ``$M`` plus a direction byte, and
skip **one** byte past a bad candidate (wrong checksum, bad direction), so a
corrupted frame never swallows the good ones behind it. Nothing here raises on
input; every rejection is counted in :attr:`MspDecoder.rejects`.
"""

from __future__ import annotations

import enum
from collections import Counter
from dataclasses import dataclass

PREAMBLE = b"$M"
JUMBO_SIZE = 255
"""A v1 ``size`` of 255 announces a jumbo frame (u16 size after ``cmd``)."""
MAX_PAYLOAD = 0xFFFF
V1_OVERHEAD = 6
"""Bytes of a v1 frame besides the payload: ``$ M dir size cmd checksum``."""
MAX_BUFFERED = 4096
"""The decoder holds at most this many bytes waiting for one frame; a longer
candidate is given up (counted TOO_LONG). Betaflight's largest replies are far smaller."""


class Direction(enum.IntEnum):
    """The third byte of a frame."""

    TO_FC = ord("<")
    FROM_FC = ord(">")
    ERROR = ord("!")


class Reject(enum.StrEnum):
    """Why the decoder dropped a candidate frame."""

    BAD_DIRECTION = "bad_direction"
    BAD_CHECKSUM = "bad_checksum"
    TOO_LONG = "too_long"
    TRUNCATED = "truncated"


@dataclass(frozen=True, slots=True)
class MspFrame:
    """One decoded frame."""

    direction: Direction
    cmd: int
    """Command id, 0..255 (``shared``'s callers name them; MSP_ATTITUDE = 108 ...)."""
    payload: bytes


def checksum(data: bytes | bytearray | memoryview) -> int:
    """XOR of every byte."""
    c = 0
    for b in data:
        c ^= b
    return c


def encode(cmd: int, payload: bytes = b"", direction: Direction = Direction.TO_FC) -> bytes:
    """One v1 frame (jumbo when the payload has 255 bytes or more)."""
    if not 0 <= cmd <= 255:
        raise ValueError(f"MSP v1 command id out of range: {cmd}")
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"MSP payload too long: {n} bytes")
    if n >= JUMBO_SIZE:
        body = bytes((JUMBO_SIZE, cmd, n & 0xFF, n >> 8)) + payload
    else:
        body = bytes((n, cmd)) + payload
    return PREAMBLE + bytes((direction,)) + body + bytes((checksum(body),))


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """A request to the flight controller (``$M<``)."""
    return encode(cmd, payload, Direction.TO_FC)


_DIRECTIONS = frozenset(int(d) for d in Direction)


class MspDecoder:
    """Incremental decoder: ``feed(bytes) -> list[MspFrame]``."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejects: Counter[Reject] = Counter()
        self.frames = 0
        self.garbage_bytes = 0
        """Bytes skipped while looking for ``$M`` (CLI text, noise); not rejects."""

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (for example after the link was reopened)."""
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[MspFrame]:
        out: list[MspFrame] = []
        view = memoryview(data)
        for off in range(0, len(view), MAX_BUFFERED):
            self._buf += view[off : off + MAX_BUFFERED]
            self._scan(out)
        return out

    def flush(self) -> list[MspFrame]:
        """Give up on a frame that never completed (the stream went quiet or ended)."""
        out: list[MspFrame] = []
        while len(self._buf) >= len(PREAMBLE) and self._buf.startswith(PREAMBLE):
            self.rejects[Reject.TRUNCATED] += 1
            del self._buf[:1]
            self._scan(out)
        return out

    def _candidate(self, buf: bytearray, start: int) -> int | Reject | None:
        """Length of the valid frame at ``start``, a reject, or None (need more bytes)."""
        n = len(buf) - start
        if n < 3:
            return None
        if buf[start + 2] not in _DIRECTIONS:
            return Reject.BAD_DIRECTION
        if n < 5:
            return None
        size = buf[start + 3]
        head = 5
        if size == JUMBO_SIZE:
            if n < 7:
                return None
            size = buf[start + 5] | (buf[start + 6] << 8)
            head = 7
        total = head + size + 1
        if total > MAX_BUFFERED:
            return Reject.TOO_LONG
        if n < total:
            return None
        if checksum(memoryview(buf)[start + 3 : start + total - 1]) != buf[start + total - 1]:
            return Reject.BAD_CHECKSUM
        return total

    def _scan(self, out: list[MspFrame]) -> None:
        buf = self._buf
        pos = 0
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                keep_from = max(pos, len(buf) - (len(PREAMBLE) - 1))
                if buf[keep_from:] != PREAMBLE[:1]:
                    keep_from = len(buf)
                self.garbage_bytes += keep_from - pos
                pos = keep_from
                break
            self.garbage_bytes += start - pos
            got = self._candidate(buf, start)
            if got is None:
                pos = start
                break
            if isinstance(got, Reject):
                self.rejects[got] += 1
                pos = start + 1
                continue
            head = 7 if buf[start + 3] == JUMBO_SIZE else 5
            out.append(
                MspFrame(
                    Direction(buf[start + 2]),
                    buf[start + 4],
                    bytes(buf[start + head : start + got - 1]),
                )
            )
            self.frames += 1
            pos = start + got
        del buf[:pos]
