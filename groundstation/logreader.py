"""The one validating reader of flight logs (``plot``, ``report``, ``replay``, the dashboard).

:mod:`groundstation.flightlog` writes the logs; this module reads them back and refuses
anything that is not one. Every line is checked before any of it is used:

* the file is UTF-8 text of at most :data:`MAX_LOG_BYTES`, lines of at most
  :data:`MAX_LINE_CHARS`;
* each line is one JSON object, nested at most :data:`MAX_DEPTH` deep (checked before
  parsing, so a hostile file cannot exhaust the parser's recursion);
* each record has a finite ``t`` in 0 .. :data:`MAX_FLIGHT_S` (so a replay cannot be
  scheduled into the far future), a string ``utc`` and a string ``type``; the fields of
  the known types (docs/FLIGHTLOG.md) have their documented types (a pydantic model per
  record type); unknown fields and unknown types are kept (forward compatibility);
* the first record is the ``start`` record the writer always writes first.

A torn last line (no newline at the end, not JSON: what a killed writer leaves) is
skipped; anything else wrong is a :class:`LogInvalid` whose message is ``LOG:LINE:
message`` (``LOG: message`` for the whole file), which the commands print as one line
with exit 2.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, BinaryIO

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr
from pydantic import ValidationError as _ValidationError

from groundstation.errors import GroundStationError

MAX_LOG_BYTES = 512 * 1024 * 1024
"""A flight log is ~1 MB per 10 minutes; half a GiB is far beyond any real flight."""
MAX_LINE_CHARS = 64 * 1024
MAX_DEPTH = 8
"""The writer nests at most 3 deep (progress.next_rows); room for future fields."""
MAX_FLIGHT_S = 7 * 24 * 3600.0
"""``t`` beyond a week is not a flight: refused rather than waited for."""


class LogInvalid(GroundStationError):
    """Not a (valid) flight log; ``str()`` is the one line to print."""

    def __init__(self, path: Path, line: int | None, message: str) -> None:
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")
        self.path, self.line, self.message = path, line, message


Num = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number (int or float, not bool, not a string)."""
OptNum = Num | None


class _Record(BaseModel):
    model_config = ConfigDict(extra="allow", frozen=True)
    t: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=MAX_FLIGHT_S)]
    utc: StrictStr
    type: StrictStr


class _Start(_Record):
    mode: StrictStr
    table: StrictStr | None = None
    relay: StrictStr | None = None
    sim: StrictBool | None = None
    version: StrictStr | None = None


class _Setpoint(_Record):
    seq: StrictInt | None = None
    power: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=1.0)]
    angle_x: Num
    angle_y: Num
    angle_z: Num
    flags: StrictInt
    source: StrictStr | None = None
    row: StrictInt | None = None


class _Attitude(_Record):
    angle_x: Num
    angle_y: Num
    angle_z: Num
    rate_x: OptNum = None
    rate_y: OptNum = None
    rate_z: OptNum = None


class _Quat(_Record):
    w: Num
    x: Num
    y: Num
    z: Num


class _Motors(_Record):
    m: Annotated[list[Num], Field(min_length=4, max_length=4)]


class _RelayStatus(_Record):
    state: StrictStr
    serial_up: StrictBool | None = None
    uptime_ms: StrictInt | None = None
    rx_accepted: StrictInt | None = None
    rx_rejected: StrictInt | None = None
    serial_tx_frames: StrictInt | None = None
    serial_rx_frames: StrictInt | None = None
    failsafe_count: StrictInt | None = None


class _Link(_Record):
    rtt_p50_ms: OptNum = None
    rtt_p95_ms: OptNum = None
    loss_pct: OptNum = None
    requests: StrictInt | None = None
    responses: StrictInt | None = None
    timeouts: StrictInt | None = None
    unauthenticated: StrictInt | None = None
    rtt_p99_ms: OptNum = None
    rtt_max_ms: OptNum = None
    longest_gap_s: OptNum = None
    window_s: OptNum = None
    all_rtt_p50_ms: OptNum = None
    all_rtt_p95_ms: OptNum = None
    all_rtt_p99_ms: OptNum = None
    all_rtt_max_ms: OptNum = None
    all_longest_gap_s: OptNum = None
    long_silences: StrictInt | None = None


class _Hold(_Record):
    """A v3 link hold that is over, as the relay reported it (the session writes it)."""

    count: StrictInt | None = None
    hold_s: Num
    resumed: StrictBool


class _LinkReplay(_Record):
    """A rehearsal over a replayed link (``--link TRACE``): which trace, from where."""

    trace: StrictStr
    start_s: Num
    seconds: OptNum = None
    seed: StrictInt | None = None


class _Progress(_Record):
    row: StrictInt | None = None
    rows: StrictInt | None = None
    row_time_left: OptNum = None
    time_left: OptNum = None
    next_rows: list[list[Num]] | None = None


class _Sticks(_Record):
    power: OptNum = None
    angle_x: OptNum = None
    angle_y: OptNum = None
    yaw_rate: OptNum = None
    angle_z: OptNum = None
    armed: StrictBool | None = None


class _Event(_Record):
    name: StrictStr
    detail: StrictStr | None = None


class _Error(_Record):
    message: StrictStr


class _End(_Record):
    result: StrictStr
    exit_code: StrictInt | None = None


MODELS: dict[str, type[_Record]] = {
    "start": _Start,
    "setpoint": _Setpoint,
    "attitude": _Attitude,
    "quat": _Quat,
    "motors": _Motors,
    "relay_status": _RelayStatus,
    "link": _Link,
    "link_replay": _LinkReplay,
    "hold": _Hold,
    "progress": _Progress,
    "sticks": _Sticks,
    "event": _Event,
    "error": _Error,
    "end": _End,
}
"""The documented record types; any other type is checked only as a record."""


def _too_deep(line: str) -> bool:
    """Whether the JSON text nests deeper than MAX_DEPTH (strings skipped), before parsing."""
    depth = 0
    in_str = esc = False
    for ch in line:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return True
        elif ch in "]}":
            depth -= 1
    return False


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _problem(exc: _ValidationError) -> str:
    e = exc.errors(include_url=False)[0]
    where = ".".join(str(p) for p in e["loc"])
    msg = str(e["msg"])
    if e["type"] == "missing":
        return f"{where}: missing"
    return f"{where}: {msg[:1].lower()}{msg[1:]}" if where else msg


def parse_record(line: str) -> dict[str, Any]:
    """One validated record from one line; ``ValueError`` with the reason otherwise."""
    if len(line) > MAX_LINE_CHARS:
        raise ValueError(f"line longer than {MAX_LINE_CHARS} characters")
    if line.count("[") + line.count("{") > MAX_DEPTH and _too_deep(line):  # scan only if it may be
        raise ValueError(f"JSON nested deeper than {MAX_DEPTH} levels")
    try:
        rec = json.loads(line, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON ({exc.msg})") from None
    except RecursionError:  # pragma: no cover - _too_deep comes first
        raise ValueError("JSON nested too deeply") from None
    if not isinstance(rec, dict):
        raise ValueError("not a JSON object (a flight log has one object per line)")
    typ = rec.get("type")
    if not isinstance(typ, str):
        raise ValueError("type: missing" if typ is None else "type: not a string")
    model = MODELS.get(typ, _Record)
    try:
        model.model_validate(rec)
    except _ValidationError as exc:
        raise ValueError(_problem(exc)) from None
    rec["t"] = float(rec["t"])
    return rec


def _what_it_is(path: Path, first: str) -> str:
    """A hint for the two files users mistake for a flight log: the ones beside it."""
    if first.startswith("{") and '"true_q"' in first and '"type"' not in first:
        flight = path.name.removesuffix(".jsonl").removesuffix("-truth") + ".jsonl"
        return f" (a simulator truth log, quad-sim --truth-log; its flight log is {flight})"
    if path.suffix.lower() == ".csv" or first.lower().replace(" ", "").startswith("power,"):
        return " (a CSV file: a setpoint table is for groundstation check and fly)"
    return ""


def iter_log(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """(line number, record) for every record; raises :class:`LogInvalid` at the first bad one.

    Validates lazily; use :func:`read_log` to validate the whole file before using any of it.
    """
    try:
        if not path.is_file():
            raise LogInvalid(path, None, "no such log file" if not path.exists() else "not a file")
        size = path.stat().st_size
    except OSError as exc:
        raise LogInvalid(path, None, exc.strerror or str(exc)) from None
    if size > MAX_LOG_BYTES:
        raise LogInvalid(path, None, f"larger than {MAX_LOG_BYTES // 2**20} MiB: not a flight log")
    try:
        f = path.open("rb")
    except OSError as exc:
        raise LogInvalid(path, None, exc.strerror or str(exc)) from None
    with f:
        yield from _records(path, f)


_LINE_LIMIT_BYTES = 4 * MAX_LINE_CHARS + 2
"""One line read at most this many bytes (UTF-8: up to 4 per character, CR LF)."""


def _records(path: Path, f: BinaryIO) -> Iterator[tuple[int, dict[str, Any]]]:
    """The file line by line (memory bounded by one line, whatever the log's size)."""
    seen = 0
    lineno = 0
    while True:
        try:
            raw = f.readline(_LINE_LIMIT_BYTES)
        except OSError as exc:
            raise LogInvalid(path, lineno + 1, exc.strerror or str(exc)) from None
        if not raw:
            break
        lineno += 1
        torn = not raw.endswith(b"\n")
        if torn and len(raw) == _LINE_LIMIT_BYTES:
            raise LogInvalid(path, lineno, f"line longer than {MAX_LINE_CHARS} characters")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise LogInvalid(path, lineno, "not UTF-8 text: not a flight log") from None
        body = text.removesuffix("\n").removesuffix("\r")
        if not body.strip():
            continue
        try:
            rec = parse_record(body)
        except ValueError as exc:
            if torn and seen and str(exc).startswith("not JSON"):
                return  # the torn last line a killed writer leaves
            hint = "" if seen else f": not a flight log{_what_it_is(path, body)}"
            raise LogInvalid(path, lineno, f"{exc}{hint}") from None
        if not seen and rec["type"] != "start":
            raise LogInvalid(
                path, lineno, f"first record is {rec['type']!r}, not 'start': not a flight log"
            )
        seen += 1
        yield lineno, rec
    if not seen:
        raise LogInvalid(path, None, "empty: not a flight log")


def read_log(path: Path) -> list[dict[str, Any]]:
    """Every record of a flight log, all validated first; raises :class:`LogInvalid`."""
    return [rec for _, rec in iter_log(path)]
