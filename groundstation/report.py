"""The flight report after a ``--sim`` flight (and the numbers behind it).

From the flight log: per-axis tracking error (each ATTITUDE_CTRL measurement
against the setpoint in force when it arrived, table/joystick rows only), link
statistics. From the simulator's truth log: maximum true tilt and the estimator
tilt error (inclination between the true and the estimated attitude; the
heading is not observable without a magnetometer and is left out).
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.flightlog import read_log
from shared.quaternion import normalize, tilt_deg, tilt_error_deg, wrap_deg

AXES = ("angle_x", "angle_y", "angle_z")
FLYING_SOURCES = frozenset({"table", "joystick"})
LIFT_OFF_HEIGHT_M = 0.05
"""A simulated vehicle whose true height never reaches this stayed on the ground."""


@dataclass
class AxisError:
    n: int = 0
    sum_sq: float = 0.0
    max_abs: float = 0.0

    def add(self, e: float) -> None:
        self.n += 1
        self.sum_sq += e * e
        self.max_abs = max(self.max_abs, abs(e))

    @property
    def rms(self) -> float | None:
        return math.sqrt(self.sum_sq / self.n) if self.n else None


@dataclass
class FlightReport:
    log: Path
    result: str = "unknown"
    exit_code: int | None = None
    duration_s: float = 0.0
    setpoints: int = 0
    tracking: dict[str, AxisError] = field(default_factory=lambda: {a: AxisError() for a in AXES})
    max_tilt_deg: float | None = None
    max_tilt_source: str = ""
    est_err_mean_deg: float | None = None
    est_err_max_deg: float | None = None
    max_height_m: float | None = None
    max_power: float | None = None
    link: dict[str, Any] = field(default_factory=dict)
    failsafes: int = 0
    picture: Path | None = None
    truth: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "log": str(self.log),
            "result": self.result,
            "exit_code": self.exit_code,
            "duration_s": round(self.duration_s, 2),
            "setpoints": self.setpoints,
            "tracking": {
                a: {"rms_deg": e.rms, "max_deg": e.max_abs, "samples": e.n}
                for a, e in self.tracking.items()
            },
            "max_tilt_deg": self.max_tilt_deg,
            "estimator_error_mean_deg": self.est_err_mean_deg,
            "estimator_error_max_deg": self.est_err_max_deg,
            "max_height_m": self.max_height_m,
            "left_ground": self.left_ground,
            "link": self.link,
            "failsafes": self.failsafes,
            "picture": None if self.picture is None else str(self.picture),
            "truth_log": None if self.truth is None else str(self.truth),
        }

    @property
    def left_ground(self) -> bool | None:
        """Whether the simulated vehicle ever rose above the ground (None without truth)."""
        if self.max_height_m is None:
            return None
        return self.max_height_m >= LIFT_OFF_HEIGHT_M

    def text(self) -> str:
        def f(v: float | None, unit: str = "°") -> str:
            return "-" if v is None else f"{v:.2f}{unit}"

        lines = [
            f"flight report: {self.result} (exit {self.exit_code}), "
            f"{self.duration_s:.1f} s, {self.setpoints} setpoints",
            "  tracking error (measured - setpoint, armed, table rows / sticks):",
        ]
        for a, e in self.tracking.items():
            lines.append(f"    {a:8s} rms {f(e.rms)}  max {f(e.max_abs if e.n else None)}  n={e.n}")
        lines.append(f"  max tilt: {f(self.max_tilt_deg)} ({self.max_tilt_source or 'no data'})")
        if self.max_height_m is not None:
            lines.append(f"  max height: {f(self.max_height_m, ' m')} (simulator truth log)")
        if self.left_ground is False:
            top = "-" if self.max_power is None else f"{100 * self.max_power:.0f} %"
            lines.append(
                f"  note: the vehicle never left the ground: the highest power commanded ({top})"
                " is below the power this vehicle needs to hover (about 50 % for the simulated"
                " X525), so the tilt setpoints had nothing to act on"
            )
        lines.append(
            "  estimator error (tilt, truth vs estimate, heading ignored): mean "
            f"{f(self.est_err_mean_deg)}"
            f"  max {f(self.est_err_max_deg)}"
        )
        lk = self.link
        if lk:
            lines.append(
                f"  link: rtt p50 {f(lk.get('rtt_p50_ms'), ' ms')} p95 "
                f"{f(lk.get('rtt_p95_ms'), ' ms')}, loss {lk.get('loss_pct', 0):.1f}% "
                f"({lk.get('responses', 0)}/{lk.get('requests', 0)} answered), "
                f"relay failsafes {self.failsafes}"
            )
        lines.append(f"  log: {self.log}")
        if self.picture is not None:
            lines.append(f"  picture: {self.picture}")
        if self.truth is not None:
            lines.append(f"  truth log: {self.truth}")
        return "\n".join(lines)


def analyse(log: Path, truth: Path | None = None) -> FlightReport:
    rep = FlightReport(log=log, truth=truth)
    sp: dict[str, Any] | None = None
    tilt_att = 0.0
    have_att = False
    for rec in read_log(log):
        typ = rec["type"]
        rep.duration_s = max(rep.duration_s, float(rec.get("t", 0.0)))
        if typ == "setpoint":
            rep.setpoints += 1
            sp = rec
            with contextlib.suppress(KeyError, TypeError, ValueError):
                rep.max_power = max(rep.max_power or 0.0, float(rec["power"]))
        elif typ == "attitude":
            try:
                ax, ay = float(rec["angle_x"]), float(rec["angle_y"])
            except (KeyError, TypeError, ValueError):
                continue
            have_att = True
            tilt_att = max(tilt_att, math.hypot(ax, ay))
            flying = sp is not None and sp.get("source") in FLYING_SOURCES
            if sp is not None and flying and int(sp.get("flags", 0)) & 1:
                for a in AXES:
                    try:
                        e = float(rec[a]) - float(sp[a])
                    except (KeyError, TypeError, ValueError):
                        continue
                    rep.tracking[a].add(wrap_deg(e) if a == "angle_z" else e)
        elif typ == "link":
            rep.link = {k: v for k, v in rec.items() if k not in ("t", "utc", "type")}
        elif typ == "end":
            rep.result = str(rec.get("result"))
            rep.exit_code = rec.get("exit_code")
        elif typ == "event" and rec.get("name") == "failsafe":
            rep.failsafes += 1
    if have_att:
        rep.max_tilt_deg, rep.max_tilt_source = tilt_att, "measured, ATTITUDE_CTRL"
    if truth is not None and truth.exists():
        _truth(rep, truth)
    return rep


def _quat(v: Any) -> tuple[float, float, float, float] | None:
    if not isinstance(v, list | tuple) or len(v) != 4:
        return None
    try:
        w, x, y, z = (float(c) for c in v)
    except (TypeError, ValueError):
        return None
    return normalize((w, x, y, z))


def _truth(rep: FlightReport, truth: Path) -> None:
    n, total, worst, tilt = 0, 0.0, 0.0, 0.0
    height: float | None = None
    with truth.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(rec, dict):
                continue
            pos = rec.get("position")
            if isinstance(pos, list) and len(pos) == 3 and isinstance(pos[2], int | float):
                height = max(height if height is not None else 0.0, float(pos[2]))
            tq, eq = _quat(rec.get("true_q")), _quat(rec.get("est_q"))
            if tq is None or eq is None:
                continue
            err = tilt_error_deg(tq, eq)
            n += 1
            total += err
            worst = max(worst, err)
            tilt = max(tilt, tilt_deg(tq))
    rep.max_height_m = height
    if n:
        rep.est_err_mean_deg, rep.est_err_max_deg = total / n, worst
        rep.max_tilt_deg, rep.max_tilt_source = tilt, "true attitude, simulator truth log"
