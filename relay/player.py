"""Tables played on the relay (protocol v3, PROTOCOL.md 8), as pure state objects.

No asyncio, no clock inside: every method takes ``now``; the daemon feeds the requests
and polls :meth:`Player.poll` at :meth:`Player.deadline`, as it does the watchdog.

* :class:`Upload`: one table upload in a session. TABLE_CHUNK bytes are kept only when
  they continue the bytes received so far (offset == received): a duplicated or
  reordered chunk changes nothing and its answer (``received``) tells the ground station
  where to go on; at most the announced size is kept.
  :meth:`Upload.rows` checks the hash (the one announced by TABLE_LOAD, the one TABLE_START
  repeats and the bytes' own) and decodes the rows (``shared.onboard_table``).
* :class:`Player`: the rows on their own exact schedule: tick k at ``start + k * period``
  (absolute deadlines, a late poll skips ticks, never bursts) writes the row active at
  ``k * period``; after the last row, :data:`END_DISARMS` disarm setpoints, then DONE.
  Supervision (the ground station's heartbeats) is the watchdog's business
  (``relay.watchdog``): a hold shorter than hold_timeout lets the table go on, a longer
  one is FAILSAFE, and the daemon stops the player.
"""

from __future__ import annotations

import bisect
import hmac
import math

from relay.errors import RelayError
from shared.defaults import SETPOINT_PERIOD_S
from shared.ids import PlayerState
from shared.messages import Setpoint, encode
from shared.onboard_table import TableBytesError, TableRow, decode_rows, table_digest

END_DISARMS = 5
"""Disarm setpoints the player writes after the last row (as the ground station does)."""
DISARM = Setpoint(0.0, 0.0, 0.0, 0.0, 0)


class UploadError(RelayError):
    """A table upload that cannot be played (the message says why)."""


class Upload:
    """The bytes of one table upload, contiguous from offset 0."""

    def __init__(self, size: int, digest: bytes) -> None:
        self.size = size
        self.digest = digest
        self._buf = bytearray()
        self.ignored = 0
        """Chunks that did not continue the bytes received (duplicated, reordered)."""

    @property
    def received(self) -> int:
        return len(self._buf)

    @property
    def complete(self) -> bool:
        return len(self._buf) == self.size

    def chunk(self, offset: int, data: bytes) -> int:
        """Take a chunk; the bytes held in one piece from 0 afterwards."""
        if offset != len(self._buf) or offset + len(data) > self.size:
            self.ignored += 1
            return len(self._buf)
        self._buf += data
        return len(self._buf)

    def rows(self, digest: bytes) -> tuple[TableRow, ...]:
        """The rows, once complete and hashed right; raises :class:`UploadError`."""
        if not self.complete:
            raise UploadError(f"upload incomplete: {self.received} of {self.size} bytes")
        data = bytes(self._buf)
        if not (
            hmac.compare_digest(digest, self.digest)
            and hmac.compare_digest(table_digest(data), self.digest)
        ):
            raise UploadError("hash mismatch: the table bytes are not the ones announced")
        try:
            return decode_rows(data)
        except TableBytesError as exc:
            raise UploadError(str(exc)) from None


class Player:
    """Plays ``rows`` from ``start`` on a 10 Hz grid."""

    def __init__(
        self, rows: tuple[TableRow, ...], start: float, period_s: float = SETPOINT_PERIOD_S
    ) -> None:
        self.rows = rows
        self.start = start
        self.period_s = period_s
        ends: list[float] = []
        total = 0
        for r in rows:
            total += r.duration_ms
            ends.append(total / 1000.0)
        self._ends = ends
        self.duration_s = total / 1000.0
        self.state = PlayerState.PLAYING
        self.row: int | None = None
        self.setpoint: Setpoint | None = None
        """The setpoint of the row last written (what the vehicle flies)."""
        self._next = start
        self._disarms = 0
        self.why = ""

    @property
    def playing(self) -> bool:
        """Rows still to play (a ground-station setpoint stops the table only then)."""
        return self.state == PlayerState.PLAYING

    @property
    def active(self) -> bool:
        """Still writing: rows, or the disarms after the last one."""
        return self.playing or (self.state == PlayerState.DONE and self._disarms < END_DISARMS)

    def deadline(self) -> float:
        return self._next if self.active else math.inf

    def stop(self, why: str) -> None:
        if self.playing:
            self.state = PlayerState.STOPPED
            self.why = why

    def row_at(self, t: float) -> int | None:
        """The row active ``t`` s into the table (None after its end)."""
        i = bisect.bisect_right(self._ends, t + 1e-9)
        return i if i < len(self.rows) else None

    def poll(self, now: float) -> bytes | None:
        """The frame to write at ``now`` (None: not yet, or done)."""
        if not self.active or now < self._next:
            return None
        k = math.floor((now - self.start) / self.period_s + 1e-9)
        self._next = self.start + (k + 1) * self.period_s
        i = self.row_at(k * self.period_s)
        if i is None:  # the table is over: DONE, and the disarm, END_DISARMS times
            self._disarms += 1
            self.setpoint = DISARM
            self.state = PlayerState.DONE
            return encode(DISARM)
        row = self.rows[i]
        self.row = i
        msg = row.message()
        self.setpoint = msg if isinstance(msg, Setpoint) else None
        return row.frame()
