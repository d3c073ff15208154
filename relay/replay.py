"""The uplink replay high-water mark, kept on disk so that a restart reopens no window.

Invariant: **before the relay acts on a datagram, the mark on disk is >= that
datagram's counter.** A naive design (fsync the exact mark for every datagram)
keeps the invariant but costs an fsync per setpoint on an SD card. Instead the
relay writes a *reservation*: ``counter + RESERVE_US``.

* A datagram whose counter is above the reservation on disk waits for a new
  reservation to be written (synchronously) before it is acted upon. That
  happens for the first datagram after a start and after a sender's clock jump.
* Once the accepted counter is past half of the reservation's margin, a new
  reservation is written one loop turn *after* the current datagram was
  forwarded (and its bytes handed over), so in steady flight no datagram waits
  for the disk (about one write per second while datagrams flow, none while idle).
* On a clean shutdown the exact mark is written (still >= every accepted
  counter), so a clean restart locks nobody out. After a crash the ground
  station's counters (microseconds of its clock) are refused until they pass
  the reservation: at most ``RESERVE_US`` (2 s) of its time.
"""

from __future__ import annotations

import logging
from pathlib import Path

from shared.envelope import MAX_COUNTER, ReplayGuard, atomic_write

log = logging.getLogger(__name__)

STATE_FILE = "replay-counter"
RESERVE_US = 2_000_000
"""How far ahead of the accepted counter the mark on disk is reserved (µs of sender time)."""


class ReplayMark:
    """High-water mark in memory (``guard``) plus the reservation on disk."""

    def __init__(self, state_dir: Path) -> None:
        self.path = state_dir / STATE_FILE
        self.guard = ReplayGuard(self.path)
        self.reserved = self.guard.high_water
        """The value on disk: every counter up to it is (or was) possibly accepted."""
        self.writes = 0

    @property
    def high_water(self) -> int:
        return self.guard.high_water

    def fresh(self, counter: int) -> bool:
        """True when ``counter`` is above every counter accepted so far."""
        return counter > self.guard.high_water

    def accept(self, counter: int) -> None:
        """Accept ``counter``; makes sure the disk covers it first. Raises OSError."""
        if counter > self.reserved:
            self._write(min(counter + RESERVE_US, MAX_COUNTER))
        self.guard.accept(counter)

    @property
    def wants_refresh(self) -> bool:
        return self.guard.high_water > self.reserved - RESERVE_US // 2

    def refresh(self) -> None:
        """Move the reservation ahead of the current mark (call after forwarding)."""
        if self.wants_refresh:
            self._write(min(self.guard.high_water + RESERVE_US, MAX_COUNTER))

    def write_exact(self) -> None:
        """Write the exact mark (clean shutdown): still covers every accepted counter."""
        if self.guard.high_water != self.reserved or not self.path.exists():
            self._write(self.guard.high_water)

    def _write(self, value: int) -> None:
        atomic_write(self.path, f"{value}\n".encode("ascii"))
        self.reserved = value
        self.writes += 1
