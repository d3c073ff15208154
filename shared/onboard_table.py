"""Tables played on the relay (protocol v3, PROTOCOL.md 8): a table's bytes, row by row.

The ground station encodes a validated table once, uploads the bytes (TABLE_LOAD,
TABLE_CHUNK, TABLE_START with their SHA-256), and the relay decodes and checks them
again before it plays a single row::

    table = row x rows          at most MAX_ROWS rows and MAX_TABLE_BYTES bytes
    row   = | duration_ms u32 | cmd u8 | n u8 | args (n bytes) |

A row is a duration and an encoded setpoint command (0x10 SETPOINT or 0x11 SETPOINT_V;
:data:`PLAYABLE`), so the player never looks inside: it writes that frame at 10 Hz
for the row's duration. A row must decode as its command and be an ARM setpoint with
neither FAILSAFE nor HOLD (a table flies; landing and holding are the relay's own).
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable
from dataclasses import dataclass

from shared.errors import SharedError
from shared.frame import Frame, FrameError, encode_frame
from shared.ids import Cmd, SetpointFlag
from shared.messages import REQUESTS, Message, Setpoint

PLAYABLE = frozenset({Cmd.SETPOINT, Cmd.SETPOINT_V})
"""Commands a row may carry: a setpoint of either kind."""
MAX_TABLE_BYTES = 64 * 1024
MAX_ROWS = 4096
MAX_ROW_MS = 3_600_000
"""One row lasts at most an hour (as groundstation.tables.MAX_ROW_DURATION_S)."""
_HEAD = struct.Struct("<IBB")
_NOT_IN_A_TABLE = int(SetpointFlag.FAILSAFE | SetpointFlag.HOLD)


class TableBytesError(SharedError):
    """Table bytes that cannot be played; the message names the row."""


@dataclass(frozen=True, slots=True)
class TableRow:
    duration_ms: int
    cmd: int
    args: bytes

    def message(self) -> Message:
        return REQUESTS[self.cmd].decode_args(self.args)

    def frame(self, seq: int = 0) -> bytes:
        """The row's command as the frame the relay writes to the controller."""
        return encode_frame(Frame(cmd=self.cmd, seq=seq, args=self.args))

    def encode(self) -> bytes:
        return _HEAD.pack(self.duration_ms, self.cmd, len(self.args)) + self.args


def setpoint_row(duration_s: float, sp: Setpoint) -> TableRow:
    """A row of ``sp`` (its own command: SETPOINT, or SETPOINT_V with a vertical mode)."""
    return TableRow(round(duration_s * 1000), int(sp.cmd), sp.encode_args())


def encode_rows(rows: Iterable[TableRow]) -> bytes:
    return b"".join(r.encode() for r in rows)


def table_digest(data: bytes) -> bytes:
    """SHA-256 of the table's bytes (TABLE_LOAD, TABLE_START)."""
    return hashlib.sha256(data).digest()


def decode_rows(data: bytes) -> tuple[TableRow, ...]:
    """The rows of ``data``; raises :class:`TableBytesError` for anything not playable."""
    if len(data) > MAX_TABLE_BYTES:
        raise TableBytesError(f"table of {len(data)} bytes, at most {MAX_TABLE_BYTES}")
    rows: list[TableRow] = []
    off = 0
    while off < len(data):
        n = len(rows) + 1
        if len(rows) >= MAX_ROWS:
            raise TableBytesError(f"more than {MAX_ROWS} rows")
        if off + _HEAD.size > len(data):
            raise TableBytesError(f"row {n}: cut short")
        duration_ms, cmd, size = _HEAD.unpack_from(data, off)
        args = data[off + _HEAD.size : off + _HEAD.size + size]
        if len(args) != size:
            raise TableBytesError(f"row {n}: cut short")
        off += _HEAD.size + size
        if not 1 <= duration_ms <= MAX_ROW_MS:
            raise TableBytesError(f"row {n}: duration {duration_ms} ms outside 1..{MAX_ROW_MS}")
        if cmd not in PLAYABLE:
            raise TableBytesError(f"row {n}: command {cmd:#04x} is not a setpoint")
        row = TableRow(duration_ms, cmd, bytes(args))
        try:
            msg = row.message()
        except FrameError as exc:
            raise TableBytesError(f"row {n}: {exc}") from None
        flags = getattr(msg, "flags", 0)
        if not getattr(msg, "armed", False) or flags & _NOT_IN_A_TABLE:
            raise TableBytesError(f"row {n}: not an ARM setpoint, or FAILSAFE/HOLD set")
        rows.append(row)
    if not rows:
        raise TableBytesError("no rows")
    return tuple(rows)
