"""Setpoint tables (CSV): parse, validate every row, and look up the active row.

Format (docs/GROUNDSTATION.md, "Tables")::

    # lines starting with # are comments
    power,angle_x,angle_y,angle_z,duration
    20%,0,0,0,2
    40,0,5,0,1

* the header row is required; the five names in any order, any case, spaces allowed;
* ``power`` in percent 0..100 (``%`` optional); ``|angle_x|``, ``|angle_y|`` <= the
  maximum tilt (default 30 deg); ``angle_z`` in -180..180; ``duration`` > 0 s;
* or, in the power column, a vertical row (docs/OPERATOR.md "Tables"): ``land`` (the
  controller descends at its descent_rate and disarms on touchdown; level; it ends the
  table; its duration is the longest the descent may take), ``climb V`` (V m/s, signed)
  or ``H m`` (a height in metres above the take-off point, go there and hold it);
* a trailing ``°`` / ``deg`` on angles and ``s`` on durations is accepted (the seed's
  table prints them), nothing else.

:func:`parse_table` never stops at the first problem: it returns every error as a
:class:`TableError` (``FILE:LINE: column: message``), and :func:`load_table` raises
:class:`TableInvalid` carrying all of them. Nothing is sent for a table that has any.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
import re
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from groundstation.errors import GroundStationError
from shared.ids import SetpointFlag, VerticalMode
from shared.messages import MAX_CLIMB_MPS, MAX_HEIGHT_M, Setpoint
from shared.models import DEFAULT_MAX_TILT_DEG

COLUMNS = ("power", "angle_x", "angle_y", "angle_z", "duration")
MAX_HEADING_DEG = 180.0
MAX_POWER_PCT = 100.0
MAX_ROW_DURATION_S = 3600.0
"""One row may hold for at most an hour; a longer one is almost surely a typo."""
MAX_TABLE_BYTES = 4 * 1024 * 1024


NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
"""A plain ASCII decimal number; float() would also take ``4_0``, ``١٢``, ``１２``, ``inf``."""
LINE_BREAK_RE = re.compile(r"\r\n|\r|\n")
"""Line breaks as editors count them (str.splitlines also splits on \\x0b, \\x0c, \\u2028 …)."""
FRACTION_MAX_PCT = 1.0
"""A table whose powers are all <= this (percent) was almost surely written in 0..1."""
CLIMB_RE = re.compile(r"climb\s+(\S+?)(?:\s*m/s)?", re.IGNORECASE)
HEIGHT_RE = re.compile(r"(\S+?)\s*m", re.IGNORECASE)
VERTICAL_POWER = 1.0
"""The power of a climb/height setpoint (SETPOINT_V): the ceiling of the controller's
vertical loop; the controller's own limits (motor_max, the climb/sink limits) apply."""


class RowKind(Enum):
    """What a row's power column says."""

    POWER = "power"
    CLIMB = "climb"
    HEIGHT = "height"
    LAND = "land"


@dataclass(frozen=True, slots=True)
class TableError:
    """One problem in a table file: ``FILE:LINE: column: message``, or ``FILE: message``
    for the whole file (``line`` None)."""

    path: str
    line: int | None
    column: str
    message: str

    def __str__(self) -> str:
        if self.line is None:
            return f"{self.path}: {self.message}"
        return f"{self.path}:{self.line}: {self.column}: {self.message}"


def split_lines(text: str) -> list[str]:
    """``text`` split at \\n, \\r\\n and \\r only (the line numbers an editor shows)."""
    lines = LINE_BREAK_RE.split(text)
    if lines and lines[-1] == "":
        lines.pop()
    return lines


class TableInvalid(GroundStationError):
    """A table with at least one error; ``errors`` lists all of them."""

    def __init__(self, errors: list[TableError]) -> None:
        super().__init__("\n".join(str(e) for e in errors))
        self.errors = errors


@dataclass(frozen=True, slots=True)
class Row:
    """One validated row: power 0..1, angles in degrees, duration in seconds.

    ``kind`` says what the power column held: a power (``power``), ``climb V``
    (``target`` = V m/s), ``H m`` (``target`` = H m) or ``land``; ``power`` is 0 for the
    vertical kinds.
    """

    line: int
    power: float
    angle_x: float
    angle_y: float
    angle_z: float
    duration: float
    kind: RowKind = RowKind.POWER
    target: float = 0.0

    @property
    def power_pct(self) -> float:
        return self.power * 100.0

    @property
    def vertical(self) -> bool:
        """A climb, height or land row (not a power)."""
        return self.kind != RowKind.POWER

    def describe(self) -> str:
        """The power column as the operator wrote it, normalised (``50 %``, ``climb 0.5``,
        ``3 m``, ``land``)."""
        if self.kind == RowKind.POWER:
            return f"{self.power_pct:g} %"
        if self.kind == RowKind.CLIMB:
            return f"climb {self.target:g}"
        if self.kind == RowKind.HEIGHT:
            return f"{self.target:g} m"
        return "land"

    def setpoint(self) -> Setpoint:
        """The ARM setpoint of a power, climb or height row (a land row has its own: the
        ground station's landing, :func:`groundstation.flight.abort_setpoint`)."""
        arm = int(SetpointFlag.ARM)
        if self.kind == RowKind.POWER:
            return Setpoint(self.power, self.angle_x, self.angle_y, self.angle_z, arm)
        if self.kind == RowKind.LAND:
            raise ValueError("a land row is flown as the controller's own landing")
        mode = VerticalMode.CLIMB if self.kind == RowKind.CLIMB else VerticalMode.HEIGHT
        return Setpoint(
            VERTICAL_POWER, self.angle_x, self.angle_y, self.angle_z, arm, mode, self.target
        )


@dataclass(frozen=True, slots=True)
class VerticalAbility:
    """What the controller flies besides powers (from its ATTITUDE_CTRL parameters:
    docs/PROTOCOL.md section 8): climb/height rows within ``climb_max`` / ``sink_max``
    (None: none at all), and ``land`` rows (it lands itself at ``descent_rate``)."""

    climb_max: float | None = None
    sink_max: float | None = None
    lands: bool = False
    why_not: str = "the controller cannot hold height"
    """The one-line reason for a controller without climb/height modes."""


@dataclass(frozen=True)
class Table:
    """A validated table; rows play back to back from t = 0."""

    path: str
    rows: tuple[Row, ...]
    starts: tuple[float, ...] = field(init=False)
    duration: float = field(init=False)

    def __post_init__(self) -> None:
        starts: list[float] = []
        t = 0.0
        for r in self.rows:
            starts.append(t)
            t += r.duration
        object.__setattr__(self, "starts", tuple(starts))
        object.__setattr__(self, "duration", t)

    def row_at(self, t: float) -> int | None:
        """Index of the row active at ``t`` seconds after the first row began, or None."""
        if t < 0.0 or t >= self.duration or not self.rows:
            return None
        return bisect.bisect_right(self.starts, t) - 1

    def row_time_left(self, index: int, t: float) -> float:
        return max(0.0, self.starts[index] + self.rows[index].duration - t)

    def warnings(self) -> list[TableError]:
        """Likely mistakes that are still valid input (``check`` prints them)."""
        powers = [r.power_pct for r in self.rows]
        if powers and max(powers) > 0.0 and max(powers) <= FRACTION_MAX_PCT:
            first = next(r for r in self.rows if r.power_pct > 0.0)
            return [
                TableError(
                    self.path,
                    first.line,
                    "power",
                    f"warning: every power is <= {FRACTION_MAX_PCT:g} % ({first.power_pct:g} "
                    "here): written as fractions 0..1? Tables are in percent, 0..100",
                )
            ]
        return []

    def extremes(self) -> dict[str, tuple[float, float]]:
        """(min, max) per column; power in percent, over the power rows (none: left out)."""
        out: dict[str, tuple[float, float]] = {}
        for col in COLUMNS:
            rows = [r for r in self.rows if col != "power" or not r.vertical]
            if not rows:
                continue
            vals = [r.power_pct if col == "power" else getattr(r, col) for r in rows]
            out[col] = (min(vals), max(vals))
        return out

    @property
    def vertical(self) -> bool:
        """Any climb, height or land row."""
        return any(r.vertical for r in self.rows)

    def refusals(self, ability: VerticalAbility) -> list[TableError]:
        """The rows the controller cannot fly (``FILE:LINE: power: ...``), each once."""
        out: list[TableError] = []
        for r in self.rows:
            if r.kind == RowKind.LAND and not ability.lands:
                why = "the controller does not land itself (no descent_rate)"
                out.append(TableError(self.path, r.line, "power", f"land: {why}"))
            elif r.kind in (RowKind.CLIMB, RowKind.HEIGHT):
                up, down = ability.climb_max, ability.sink_max
                if up is None or down is None:
                    msg = f"{r.describe()}: {ability.why_not}"
                    out.append(TableError(self.path, r.line, "power", msg))
                elif r.kind == RowKind.CLIMB and not -down <= r.target <= up:
                    msg = (
                        f"climb {r.target:g} m/s beyond the controller's limits "
                        f"(-{down:g} .. {up:g} m/s: sink_max, climb_max)"
                    )
                    out.append(TableError(self.path, r.line, "power", msg))
        return out


def _norm_header(name: str) -> str:
    return "_".join(name.strip().lower().replace("-", " ").replace("_", " ").split())


def _number(text: str, suffixes: tuple[str, ...]) -> float:
    s = text.strip()
    low = s.lower()
    for suf in suffixes:
        if low.endswith(suf):
            s = s[: -len(suf)].strip()
            break
    if not s:
        raise ValueError("empty")
    if NUMBER_RE.fullmatch(s) is None:
        raise ValueError("not a plain ASCII number")
    v = float(s)
    if not math.isfinite(v):
        raise ValueError("not a finite number")
    return v


def _vertical(cell: str) -> tuple[RowKind, float]:
    """The power column's vertical forms: ``land``, ``climb V``, ``H m``; else POWER."""
    text = cell.strip()
    low = text.lower()
    if low == "land":
        return RowKind.LAND, 0.0
    m = CLIMB_RE.fullmatch(text)
    if m is not None:
        try:
            v = _number(m.group(1), ())
        except ValueError:
            raise ValueError(f"climb {m.group(1)!r}: not a number (m/s, e.g. climb -0.5)") from None
        if abs(v) > MAX_CLIMB_MPS:
            raise ValueError(f"climb {v:g} m/s beyond ±{MAX_CLIMB_MPS:g} m/s")
        return RowKind.CLIMB, v
    if low.startswith("climb"):
        raise ValueError(f"{text!r}: a climb row is 'climb V' (m/s, signed, e.g. climb -0.5)")
    m = HEIGHT_RE.fullmatch(text)
    if m is not None and not low.endswith("/s"):
        try:
            h = _number(m.group(1), ())
        except ValueError:
            raise ValueError(f"{text!r}: a height row is 'H m' (e.g. 3 m)") from None
        if not 0.0 <= h <= MAX_HEIGHT_M:
            raise ValueError(f"{h:g} m outside 0..{MAX_HEIGHT_M:g} m (above the take-off point)")
        return RowKind.HEIGHT, h
    return RowKind.POWER, 0.0


def parse_table(
    text: str, path: str = "<table>", max_tilt: float = DEFAULT_MAX_TILT_DEG
) -> tuple[Table | None, list[TableError]]:
    """Parse and validate ``text``; return the table (None on any error) and every error."""
    errors: list[TableError] = []

    def err(line: int | None, column: str, message: str) -> None:
        errors.append(TableError(path, line, column, message))

    header: dict[str, int] | None = None
    rows: list[Row] = []
    landed_at: int | None = None
    after_land = False
    lines = split_lines(text)
    for lineno, raw in enumerate(lines, start=1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        try:
            cells = next(csv.reader(io.StringIO(raw), skipinitialspace=True))
        except (csv.Error, StopIteration) as exc:
            err(lineno, "row", f"cannot read CSV: {exc}")
            continue
        if header is None:
            names = [_norm_header(c) for c in cells]
            idx: dict[str, int] = {}
            ok = True
            for i, n in enumerate(names):
                if n not in COLUMNS:
                    err(lineno, n or f"column {i + 1}", f"unknown column (expected {COLUMNS})")
                    ok = False
                elif n in idx:
                    err(lineno, n, "column appears twice")
                    ok = False
                else:
                    idx[n] = i
            for c in COLUMNS:
                if c not in names:
                    err(lineno, c, "missing column in header")
                    ok = False
            if not ok and not any(n in COLUMNS for n in names):
                err(lineno, "header", "the first non-comment line must be the header row")
            header = idx if ok else {}
            continue
        if not header:
            continue  # header broken: its errors are reported, rows cannot be mapped
        if len(cells) != len(COLUMNS):
            err(lineno, "row", f"{len(cells)} cells, expected {len(COLUMNS)}")
            continue
        values: dict[str, float] = {}
        kind = RowKind.POWER
        target = 0.0
        for col in COLUMNS:
            cell = cells[header[col]]
            if col == "power":
                try:
                    kind, target = _vertical(cell)
                except ValueError as exc:
                    err(lineno, col, str(exc))
                    continue
                if kind != RowKind.POWER:
                    values[col] = 0.0
                    continue
            sufs = {"power": ("%",), "duration": ("s",)}.get(col, ("°", "deg"))
            try:
                values[col] = _number(cell, sufs)
            except ValueError:
                err(lineno, col, f"{cell.strip()!r} is not a number")
        bad = False
        if kind == RowKind.LAND:
            for col in ("angle_x", "angle_y"):
                if values.get(col, 0.0) != 0.0:
                    err(lineno, col, "a land row is level (the controller levels to land)")
                    bad = True
        if landed_at is not None:
            if not after_land:
                err(
                    lineno, "row", f"a land row (line {landed_at}) ends the table: nothing after it"
                )
            after_land = True
            bad = True
        if kind == RowKind.LAND and landed_at is None:
            landed_at = lineno
        in_range = 0.0 <= values.get("power", 0.0) <= MAX_POWER_PCT
        if kind == RowKind.POWER and not in_range:
            err(lineno, "power", f"{values['power']:g} % outside 0..100")
            bad = True
        for col in ("angle_x", "angle_y"):
            if col in values and abs(values[col]) > max_tilt:
                err(lineno, col, f"{values[col]:g} deg beyond the maximum tilt ±{max_tilt:g}")
                bad = True
        if "angle_z" in values and not -MAX_HEADING_DEG <= values["angle_z"] <= MAX_HEADING_DEG:
            err(lineno, "angle_z", f"{values['angle_z']:g} deg outside -180..180")
            bad = True
        if "duration" in values:
            d = values["duration"]
            if d <= 0.0:
                err(lineno, "duration", f"{d:g} s must be > 0")
                bad = True
            elif d > MAX_ROW_DURATION_S:
                err(lineno, "duration", f"{d:g} s longer than {MAX_ROW_DURATION_S:g} s")
                bad = True
        if bad or len(values) != len(COLUMNS):
            continue
        rows.append(
            Row(
                line=lineno,
                power=values["power"] / 100.0,
                angle_x=values["angle_x"],
                angle_y=values["angle_y"],
                angle_z=values["angle_z"],
                duration=values["duration"],
                kind=kind,
                target=target,
            )
        )
    if header is None:
        err(None, "header", "no header row (power,angle_x,angle_y,angle_z,duration)")
    elif header and not rows and not errors:
        err(None, "row", "the table has no rows")
    if errors:
        return None, errors
    return Table(path, tuple(rows)), errors


def load_table(path: Path, max_tilt: float = DEFAULT_MAX_TILT_DEG) -> Table:
    """Read and validate a table file; raises :class:`TableInvalid` with every error."""
    name = str(path)
    try:
        with path.open("rb") as f:
            data = f.read(MAX_TABLE_BYTES + 1)
    except OSError as exc:
        raise TableInvalid([TableError(name, None, "file", exc.strerror or str(exc))]) from None
    if len(data) > MAX_TABLE_BYTES:
        raise TableInvalid([TableError(name, None, "file", "larger than 4 MiB")])
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = len(LINE_BREAK_RE.split(data[: exc.start].decode("utf-8", "replace")))
        raise TableInvalid([TableError(name, line, "file", "not UTF-8 text")]) from None
    table, errors = parse_table(text, name, max_tilt)
    if table is None:
        raise TableInvalid(errors)
    return table
