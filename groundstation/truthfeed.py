"""During a ``--sim`` flight: the simulator's true height and vertical speed, live.

quad-sim writes its truth log (JSON Lines, 50 Hz, flushed every 0.2 s) into the
simulator's scratch directory; :class:`TruthFeed` reads what was appended since the
last poll (a local regular file: a small non-blocking read) and writes the newest
``pos``/``vel`` as one ``truth`` record (``height``, ``vz``, ``sim_t``) to the flight
log, which publishes it to the dashboard. The record's ``t`` is the moment it was read:
the truth shown is up to one flush period (0.2 s) old. Real flights have no truth.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from groundstation.flightlog import FlightLog

log = logging.getLogger(__name__)

TRUTH_POLL_S = 0.2
"""How often the truth log is read during a ``--sim`` flight."""
MAX_READ_BYTES = 1 << 20
"""At most this much of the truth log per poll (a stalled reader does not read it all)."""


class TruthFeed:
    def __init__(self, path: Path, flog: FlightLog) -> None:
        self.path = path
        self.flog = flog
        self._offset = 0
        self._partial = b""
        self.records = 0
        self.latest: tuple[float, float] | None = None
        """The newest true (height m, vertical speed m/s) read (the pilot's screen)."""

    def poll(self) -> bool:
        """Read the new lines; write a ``truth`` record from the newest. Always True (a
        :class:`~groundstation.schedule.Periodic` tick)."""
        try:
            with self.path.open("rb") as f:
                f.seek(self._offset)
                data = f.read(MAX_READ_BYTES)
        except OSError:
            return True  # not there yet (quad-sim creates it on its first record)
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()
        for line in reversed(lines):
            try:
                rec = json.loads(line)
                z, vz, sim_t = float(rec["pos"][2]), float(rec["vel"][2]), float(rec["t"])
            except (ValueError, KeyError, TypeError, IndexError):
                continue
            self.flog.write("truth", height=z, vz=vz, sim_t=sim_t)
            self.latest = (z, vz)
            self.records += 1
            break
        return True
