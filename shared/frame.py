"""Frame codec of wire protocol v1: pure functions over bytes, no I/O.

Layout (PROTOCOL.md section 1), all integers little-endian::

    offset  0        4        6     7        8        10            10+n
            +--------+--------+-----+--------+--------+-------------+--------+
            | magic  | length | cmd | status |  seq   |  args (n)   |  crc   |
            | u32    | u16    | u8  | u8     |  u16   |             |  u16   |
            +--------+--------+-----+--------+--------+-------------+--------+
            57 C9 B7 A5         bit 7 of cmd = response

    length = 12 + n, the whole frame, 12 <= length <= 512
    crc    = CRC-16/CCITT-FALSE over bytes 4 .. 9+n (length through args)

:func:`encode_frame` and :func:`decode_frame` convert one frame; the
streaming decoder that scans a byte stream lives in :mod:`shared.stream`.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass
from enum import StrEnum

from shared.errors import SharedError
from shared.ids import RESPONSE_BIT

MAGIC = 0xA5B7C957
MAGIC_BYTES = struct.pack("<I", MAGIC)  # b"\x57\xc9\xb7\xa5"
HEADER_LEN = 10  # magic, length, cmd, status, seq
CRC_LEN = 2
MIN_FRAME_LEN = HEADER_LEN + CRC_LEN  # 12: a frame with no args
MAX_FRAME_LEN = 512
MAX_ARGS_LEN = MAX_FRAME_LEN - MIN_FRAME_LEN  # 500
CRC_INIT = 0xFFFF

_HEADER = struct.Struct("<IHBBH")
_CRC = struct.Struct("<H")


class RejectKind(StrEnum):
    """Why a frame, a message or a datagram was dropped. Used as counter keys."""

    # framing (shared.stream, decode_frame)
    BAD_LENGTH = "bad_length"
    BAD_CRC = "bad_crc"
    TRUNCATED = "truncated"
    BAD_MAGIC = "bad_magic"
    # message layer (shared.messages)
    UNKNOWN_CMD = "unknown_cmd"
    BAD_STATUS = "bad_status"
    SHORT_ARGS = "short_args"
    LONG_ARGS = "long_args"
    BAD_VALUE = "bad_value"
    # envelope (shared.envelope)
    BAD_SIZE = "bad_size"
    BAD_TAG = "bad_tag"
    REPLAY = "replay"
    STALE = "stale"


class FrameError(SharedError, ValueError):
    """A frame or message that cannot be accepted, with the reason as a kind."""

    def __init__(self, kind: RejectKind, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame. ``cmd`` includes the response bit."""

    cmd: int
    seq: int = 0
    status: int = 0
    args: bytes = b""

    def __post_init__(self) -> None:
        if not 0 <= self.cmd <= 0xFF:
            raise ValueError(f"cmd {self.cmd} does not fit in a byte")
        if not 0 <= self.status <= 0xFF:
            raise ValueError(f"status {self.status} does not fit in a byte")
        if not 0 <= self.seq <= 0xFFFF:
            raise ValueError(f"seq {self.seq} does not fit in 16 bits")
        if len(self.args) > MAX_ARGS_LEN:
            raise ValueError(f"args of {len(self.args)} bytes exceed {MAX_ARGS_LEN}")

    @property
    def is_response(self) -> bool:
        return bool(self.cmd & RESPONSE_BIT)

    @property
    def base_cmd(self) -> int:
        """The command id without the response bit."""
        return self.cmd & ~RESPONSE_BIT & 0xFF

    @property
    def length(self) -> int:
        return MIN_FRAME_LEN + len(self.args)


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, xorout 0."""
    return binascii.crc_hqx(data, CRC_INIT)


def encode_frame(frame: Frame) -> bytes:
    """The bytes of one frame, magic through crc."""
    body = _HEADER.pack(MAGIC, frame.length, frame.cmd, frame.status, frame.seq) + frame.args
    return body + _CRC.pack(crc16(memoryview(body)[4:]))


def check_candidate(buf: bytes | bytearray | memoryview, start: int = 0) -> int:
    """Check the frame candidate whose magic starts at ``start``.

    Returns the candidate's length when a complete, valid frame is there, 0 when
    more bytes are needed, and raises :class:`FrameError` (BAD_LENGTH or BAD_CRC)
    when the candidate is not a frame. The caller has already matched the magic.
    """
    avail = len(buf) - start
    if avail < 6:
        return 0
    length = buf[start + 4] | (buf[start + 5] << 8)
    if not MIN_FRAME_LEN <= length <= MAX_FRAME_LEN:
        raise FrameError(RejectKind.BAD_LENGTH, f"length {length} outside 12..512")
    if avail < length:
        return 0
    end = start + length
    want = buf[end - 2] | (buf[end - 1] << 8)
    if crc16(memoryview(buf)[start + 4 : end - 2]) != want:
        raise FrameError(RejectKind.BAD_CRC, "crc mismatch")
    return length


def parse_valid(buf: bytes | bytearray | memoryview, start: int, length: int) -> Frame:
    """Build a :class:`Frame` from a candidate that :func:`check_candidate` accepted."""
    _, _, cmd, status, seq = _HEADER.unpack_from(buf, start)
    return Frame(
        cmd=cmd,
        seq=seq,
        status=status,
        args=bytes(buf[start + HEADER_LEN : start + length - CRC_LEN]),
    )


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Decode exactly one frame (a UDP payload). Raises :class:`FrameError`."""
    if len(data) < MIN_FRAME_LEN:
        raise FrameError(RejectKind.TRUNCATED, f"{len(data)} bytes is shorter than a frame")
    if bytes(data[:4]) != MAGIC_BYTES:
        raise FrameError(RejectKind.BAD_MAGIC, "no frame magic")
    length = check_candidate(data, 0)
    if length == 0:
        raise FrameError(RejectKind.TRUNCATED, "frame is cut short")
    if length != len(data):
        raise FrameError(RejectKind.BAD_LENGTH, f"length field {length} but {len(data)} bytes")
    return parse_valid(data, 0, length)
