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
from dataclasses import dataclass

from shared.stream import ByteScanner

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


class MspReject(ValueError):
    """A candidate that is not a frame, with the reason as a kind."""

    def __init__(self, kind: Reject) -> None:
        super().__init__(str(kind))
        self.kind = kind


def _candidate(buf: bytearray, start: int) -> int:
    """Length of the valid frame at ``start``, or 0 (need more bytes); raises
    :class:`MspReject` when it is not a frame."""
    n = len(buf) - start
    if n < 3:
        return 0
    if buf[start + 2] not in _DIRECTIONS:
        raise MspReject(Reject.BAD_DIRECTION)
    if n < 5:
        return 0
    size = buf[start + 3]
    head = 5
    if size == JUMBO_SIZE:
        if n < 7:
            return 0
        size = buf[start + 5] | (buf[start + 6] << 8)
        head = 7
    total = head + size + 1
    if total > MAX_BUFFERED:
        raise MspReject(Reject.TOO_LONG)
    if n < total:
        return 0
    if checksum(memoryview(buf)[start + 3 : start + total - 1]) != buf[start + total - 1]:
        raise MspReject(Reject.BAD_CHECKSUM)
    return total


def _parse(buf: bytearray, start: int, length: int) -> MspFrame:
    head = 7 if buf[start + 3] == JUMBO_SIZE else 5
    return MspFrame(
        Direction(buf[start + 2]), buf[start + 4], bytes(buf[start + head : start + length - 1])
    )


class MspDecoder(ByteScanner[MspFrame, Reject]):
    """Incremental decoder: ``feed(bytes) -> list[MspFrame]`` (the resync loop is
    :class:`shared.stream.ByteScanner`'s, shared with the quadlink decoder)."""

    MAGIC = PREAMBLE
    CHUNK = MAX_BUFFERED
    TRUNCATED = Reject.TRUNCATED
    REJECT = MspReject
    _candidate = staticmethod(_candidate)
    _parse = staticmethod(_parse)
