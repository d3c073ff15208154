"""Flight logs: JSON Lines, one record per event (docs/FLIGHTLOG.md is the schema).

Every record carries ``t`` (s on the monotonic clock since the flight started),
``utc`` (ISO 8601 with milliseconds, ``Z``) and ``type``. Each line is written to
the OS at once (a killed process loses nothing already written) and the file is
fsynced at least every :data:`FSYNC_INTERVAL_S`, so a power cut loses at most that.
Every record written also goes to the live dashboard, when one is attached.

A log that cannot be written (full disk, a file-size limit, an I/O error) never stops
the flight: the first failing write is warned about once (``logging``), the file is cut
back to its last whole record (so the last good log stays readable), nothing more is
written to it, and :attr:`FlightLog.failure` says what happened so the command can say
so at the end. Records still go to the dashboard.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger(__name__)

FSYNC_INTERVAL_S = 0.5
"""fsync the log at least this often (the contract says: lose at most 1 s)."""
RECORD_TYPES = frozenset(
    {
        "start",
        "setpoint",
        "attitude",
        "vertical",
        "truth",
        "quat",
        "motors",
        "relay_status",
        "link",
        "progress",
        "sticks",
        "event",
        "error",
        "end",
    }
)


class Publisher(Protocol):
    def publish(self, record: Mapping[str, Any]) -> None: ...


def utc_stamp(ts: float | None = None) -> str:
    dt = datetime.fromtimestamp(time.time() if ts is None else ts, UTC)
    return dt.strftime("%Y-%m-%dT%H:%M:%S.") + f"{dt.microsecond // 1000:03d}Z"


LABEL_MAX_CHARS = 40


def log_label(label: str) -> str:
    """A table's name or a mode as a safe file-name part: [A-Za-z0-9._-], at most 40."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("._-")[:LABEL_MAX_CHARS]
    return safe or "flight"


def log_name(label: str, ts: float | None = None) -> str:
    """``YYYYmmdd-HHMMSS-<label>.jsonl`` in UTC; the label is the table's name or the mode."""
    dt = datetime.fromtimestamp(time.time() if ts is None else ts, UTC)
    return f"{dt.strftime('%Y%m%d-%H%M%S')}-{log_label(label)}.jsonl"


def _clean(v: Any) -> Any:
    if isinstance(v, float):
        return round(v, 5)
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


class FlightLog:
    """Writer of one flight's log file (and feeder of the dashboard)."""

    def __init__(
        self,
        directory: Path,
        mode: str,
        dashboard: Publisher | None = None,
        t0: float | None = None,
    ) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        name = log_name(mode)
        path = directory / name
        n = 1
        while path.exists():
            n += 1
            path = directory / f"{name.removesuffix('.jsonl')}-{n}.jsonl"
        self.path = path
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC
        self._fd: int | None = os.open(path, flags, 0o644)
        self._dashboard = dashboard
        self.t0 = time.monotonic() if t0 is None else t0
        self._last_sync = time.monotonic()
        self.records = 0
        self._good_bytes = 0
        """Bytes of whole records on disk (what the file is cut back to on a failure)."""
        self.refused = 0
        """Records not written because they held a NaN or an infinity."""
        self.failure: str | None = None
        """Why the log stopped being written (None while it is fine)."""
        self.failure_t: float | None = None

    def now(self) -> float:
        return time.monotonic() - self.t0

    def write(self, type_: str, **fields: Any) -> dict[str, Any]:
        """Write one record (and publish it); returns the record."""
        rec: dict[str, Any] = {"t": round(self.now(), 4), "utc": utc_stamp(), "type": type_}
        rec.update({k: _clean(v) for k, v in fields.items()})
        if self._fd is not None:
            try:  # never write what the reader will not read back
                line = json.dumps(rec, separators=(",", ":"), allow_nan=False)
            except ValueError:
                self._refuse(rec)
                return rec
            data = (line + "\n").encode("utf-8")
            try:
                view = memoryview(data)
                while view:  # one write() per record; a short one is retried
                    view = view[os.write(self._fd, view) :]
            except OSError as exc:
                self._failed(exc, rec["t"])
            else:
                self._good_bytes += len(data)
                self.records += 1
                if time.monotonic() - self._last_sync >= FSYNC_INTERVAL_S:
                    self.sync()
        if self._dashboard is not None:
            self._dashboard.publish(rec)
        return rec

    def _refuse(self, rec: dict[str, Any]) -> None:
        """A record with a NaN or an infinity: not written (JSON has no such numbers and
        the reader refuses them), counted, warned about once. The decoder keeps
        non-finite telemetry out (shared.ranges); this is the last line."""
        self.refused += 1
        if self.refused == 1:
            log.warning(
                "flight log %s: a %r record with a non-finite number was not written "
                "(the log stays readable); further ones are only counted",
                self.path,
                rec["type"],
            )

    def event(self, name: str, detail: str = "") -> None:
        self.write("event", name=name, detail=detail)

    def _failed(self, exc: OSError, t: float) -> None:
        """The first failing write: warn once, keep the whole records, stop writing."""
        fd, self._fd = self._fd, None
        assert fd is not None
        self.failure = exc.strerror or str(exc)
        self.failure_t = t
        log.warning(
            "flight log %s: write failed at t=%.1f s (%s): the flight goes on, the log "
            "stops here with its %d whole records",
            self.path,
            t,
            self.failure,
            self.records,
        )
        with contextlib.suppress(OSError):
            os.ftruncate(fd, self._good_bytes)  # no torn last line
        with contextlib.suppress(OSError):
            os.fsync(fd)
        with contextlib.suppress(OSError):
            os.close(fd)

    @property
    def failure_text(self) -> str | None:
        """One line for the operator when the log stopped early, else None."""
        if self.failure is None:
            return None
        return (
            f"warning: the flight log stopped at t={self.failure_t:.1f} s: {self.failure}; "
            f"it keeps the {self.records} records before that: {self.path}"
        )

    def sync(self) -> None:
        if self._fd is None:
            return
        self._last_sync = time.monotonic()
        try:
            os.fsync(self._fd)
        except OSError as exc:  # a full disk must not crash a flight: same as a write
            self._failed(exc, round(self.now(), 4))

    def close(self) -> None:
        self.sync()  # (a failing one closes the file itself)
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


def read_log(path: Path) -> list[dict[str, Any]]:
    """Every record of a flight log, validated (:mod:`groundstation.logreader`).

    Raises :class:`groundstation.logreader.LogInvalid` (``LOG:LINE: message``) for
    anything that is not a flight log; a torn last line (a killed writer) is skipped.
    """
    from groundstation.logreader import read_log as _read

    return _read(path)
