"""The flight report printed after every flight, and by ``groundstation report LOG``.

Built from the flight log alone (validated by :mod:`groundstation.logreader`), plus the
simulator's truth log when there is one (``--sim``). It opens with what happened, in
words (armed or not, took off or not, how high, how it ended and why), then the numbers:

* per-axis tracking error (each ATTITUDE_CTRL measurement against the setpoint in
  force when it arrived, armed table rows / sticks only), shown only for a vehicle
  that flew (or may have: a log without height data cannot tell);
* maximum tilt; from the truth log the estimator tilt error (inclination between the
  true and the estimated attitude; heading is not observable without a magnetometer);
* the link's round trip, loss and the relay's failsafes.

A flight that never armed gets one line saying so, and nothing else.

The text is a list of sections (:meth:`FlightReport.sections`), each a list of lines
built by its own method, so that a new one (a height or vertical-speed section, say)
slots in without touching the others.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.logreader import read_log
from shared.quaternion import normalize, tilt_deg, tilt_error_deg, wrap_deg

AXES = ("angle_x", "angle_y", "angle_z")
FLYING_SOURCES = frozenset({"table", "joystick"})
LIFT_OFF_HEIGHT_M = 0.05
"""A vehicle whose height never reaches this stayed on the ground."""
SIM_HOVER_POWER_PCT = 50.0
"""About what the simulated X525 needs to hover (onboard's airframe)."""
HEIGHT_FIELDS = ("height_m", "height")
"""Record fields read as the vehicle's height above the take-off point (m), when logged."""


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


def _f(v: float | None, unit: str = "°") -> str:
    return "-" if v is None else f"{v:.2f}{unit}"


GROUND_M = 0.005
"""The simulators' ground is z = 0: a truth record at or below this is on the ground."""


@dataclass
class FlightReport:
    log: Path
    mode: str = "?"
    table: str | None = None
    sim: bool = False
    result: str = "unknown"
    exit_code: int | None = None
    duration_s: float = 0.0
    setpoints: int = 0
    armed: bool = False
    armed_s: float = 0.0
    arm_failure: str | None = None
    abort_reason: str | None = None
    relay_landed: bool = False
    landed_disarmed: bool = False
    """The controller (or the Betaflight relay's landing) disarmed on touchdown."""
    touchdown_mps: float | None = None
    """The fastest arrival on the ground (m/s), from the simulator's truth log."""
    errors: list[str] = field(default_factory=list)
    tracking: dict[str, AxisError] = field(default_factory=lambda: {a: AxisError() for a in AXES})
    max_tilt_deg: float | None = None
    max_tilt_source: str = ""
    est_err_mean_deg: float | None = None
    est_err_max_deg: float | None = None
    max_height_m: float | None = None
    final_height_m: float | None = None
    """The last height logged (the truth log's or telemetry's): on the ground at the end?"""
    height_source: str = ""
    max_power: float | None = None
    """Highest power the table or the sticks commanded while armed (0..1)."""
    link: dict[str, Any] = field(default_factory=dict)
    failsafes: int = 0
    picture: Path | None = None
    truth: Path | None = None

    @property
    def left_ground(self) -> bool | None:
        """Whether the vehicle rose above the ground (None: the logs cannot tell)."""
        if not self.armed:
            return False
        if self.max_height_m is None:
            return None
        return self.max_height_m >= LIFT_OFF_HEIGHT_M

    def as_dict(self) -> dict[str, Any]:
        return {
            "log": str(self.log),
            "mode": self.mode,
            "result": self.result,
            "exit_code": self.exit_code,
            "summary": self.summary(),
            "duration_s": round(self.duration_s, 2),
            "armed": self.armed,
            "armed_s": round(self.armed_s, 2),
            "setpoints": self.setpoints,
            "tracking": {
                a: {"rms_deg": e.rms, "max_deg": e.max_abs, "samples": e.n}
                for a, e in self.tracking.items()
            },
            "max_tilt_deg": self.max_tilt_deg,
            "estimator_error_mean_deg": self.est_err_mean_deg,
            "estimator_error_max_deg": self.est_err_max_deg,
            "max_height_m": self.max_height_m,
            "final_height_m": self.final_height_m,
            "left_ground": self.left_ground,
            "touchdown_mps": self.touchdown_mps,
            "link": self.link,
            "failsafes": self.failsafes,
            "picture": None if self.picture is None else str(self.picture),
            "truth_log": None if self.truth is None else str(self.truth),
        }

    # ------------------------------------------------------------------ words

    def _ending(self) -> str:
        what = "the table" if self.mode == "table" else "the session"
        if self.result == "completed":
            if self.landed_disarmed:
                return f"completed {what}, then landed by the relay and disarmed on touchdown"
            return f"completed {what}" + (" and disarmed" if self.armed else "")
        if self.result == "aborted":
            why = f" ({self.abort_reason})" if self.abort_reason else ""
            if self.relay_landed:
                return f"aborted{why}: the relay landed and disarmed it"
            if self.landed_disarmed:
                return f"aborted{why}: levelled, landed, disarmed on touchdown"
            # on the ground the controller has nothing to land: it disarms at once
            how = "on the ground" if self.left_ground is False else "levelled, descended"
            return f"aborted{why}: {how}, disarmed"
        if self.result == "error":
            why = f": {self.errors[-1]}" if self.errors else ""
            return f"ended with an error{why}"
        return "the log ends without an end record (ground station killed?)"

    def summary(self) -> str:
        """What happened, in words, one line."""
        if not self.armed:
            why = self.arm_failure or (self.errors[-1] if self.errors else None)
            return "never armed" + (f": {why}" if why else f" ({self.result})")
        top = "-" if self.max_power is None else f"{100 * self.max_power:.0f} %"
        lg = self.left_ground
        if lg is True:
            assert self.max_height_m is not None
            head = f"took off, max height {self.max_height_m:.2f} m"
            fin = self.final_height_m
            if fin is not None:
                up = f"still {fin:.2f} m up when the log ended"
                head += ", landed" if fin < LIFT_OFF_HEIGHT_M else f", {up}"
        elif lg is False:
            head = f"armed but never left the ground (highest power {top}"
            if self.sim and self.max_power is not None:
                below = 100 * self.max_power < SIM_HOVER_POWER_PCT
                head += f", {'below' if below else 'not long enough above'} the "
                head += f"~{SIM_HOVER_POWER_PCT:.0f} % the simulated X525 needs to hover"
            head += ")"
        else:
            head = f"armed, highest power {top} (height not in the log)"
        return f"{head}; {self._ending()}"

    # ------------------------------------------------------------------ sections

    def headline(self) -> list[str]:
        return [
            f"flight report: {self.result} (exit {self.exit_code}): {self.summary()}",
            (
                f"  {self.duration_s:.1f} s logged, {self.armed_s:.1f} s armed, "
                f"{self.setpoints} setpoints"
            ),
        ]

    def height_lines(self) -> list[str]:
        if self.max_height_m is None:
            return []
        out = [f"  max height: {_f(self.max_height_m, ' m')} ({self.height_source})"]
        if self.touchdown_mps is not None:
            out.append(f"  touchdown: {self.touchdown_mps:.2f} m/s (simulator truth log)")
        return out

    def tracking_lines(self) -> list[str]:
        if self.left_ground is False:
            return ["  tracking: not shown (the vehicle did not fly)"]
        out = ["  tracking error (measured - setpoint, armed, table rows / sticks):"]
        for a, e in self.tracking.items():
            out.append(f"    {a:8s} rms {_f(e.rms)}  max {_f(e.max_abs if e.n else None)}  n={e.n}")
        return out

    def attitude_lines(self) -> list[str]:
        out = []
        if self.max_tilt_deg is not None:
            out.append(f"  max tilt: {_f(self.max_tilt_deg)} ({self.max_tilt_source})")
        if self.est_err_mean_deg is not None:
            out.append(
                "  estimator error (tilt, truth vs estimate, heading ignored): mean "
                f"{_f(self.est_err_mean_deg)}  max {_f(self.est_err_max_deg)}"
            )
        return out

    def link_lines(self) -> list[str]:
        lk = self.link
        if not lk:
            return [f"  link: no statistics logged; relay failsafes {self.failsafes}"]
        return [
            (
                f"  link: rtt p50 {_f(lk.get('rtt_p50_ms'), ' ms')} p95 "
                f"{_f(lk.get('rtt_p95_ms'), ' ms')}, loss {lk.get('loss_pct') or 0:.1f}% "
                f"({lk.get('responses', 0)}/{lk.get('requests', 0)} answered), "
                f"relay failsafes {self.failsafes}"
            )
        ]

    def file_lines(self) -> list[str]:
        out = [f"  log: {self.log}"]
        if self.picture is not None:
            out.append(f"  picture: {self.picture}")
        if self.truth is not None:
            out.append(f"  truth log: {self.truth}")
        return out

    def sections(self) -> list[list[str]]:
        return [
            self.headline(),
            self.height_lines(),
            self.tracking_lines(),
            self.attitude_lines(),
            self.link_lines(),
            self.file_lines(),
        ]

    def text(self) -> str:
        if not self.armed:
            return f"flight report: {self.log}: {self.summary()}"
        return "\n".join(line for sec in self.sections() for line in sec)


def analyse(log: Path, truth: Path | None = None) -> FlightReport:
    """The report of ``log`` (raises :class:`~groundstation.logreader.LogInvalid`)."""
    rep = FlightReport(log=log, truth=truth if truth is not None and truth.exists() else None)
    sp: dict[str, Any] | None = None
    tilt_att = 0.0
    have_att = False
    armed_at: float | None = None
    for rec in read_log(log):
        typ, t = rec["type"], rec["t"]
        rep.duration_s = max(rep.duration_s, t)
        if typ == "start":
            rep.mode, rep.table, rep.sim = rec["mode"], rec.get("table"), bool(rec.get("sim"))
        elif typ == "setpoint":
            rep.setpoints += 1
            if armed_at is not None and sp is not None and sp["flags"] & 1:
                rep.armed_s += max(0.0, t - float(sp["t"]))
            sp = rec
            if rec["flags"] & 1 and rep.armed and rec.get("source") in FLYING_SOURCES:
                # what the pilot commanded: not the abort's landing power (hover + 10 %)
                rep.max_power = max(rep.max_power or 0.0, float(rec["power"]))
        elif typ == "attitude":
            have_att = True
            tilt_att = max(tilt_att, math.hypot(rec["angle_x"], rec["angle_y"]))
            flying = sp is not None and sp.get("source") in FLYING_SOURCES
            if sp is not None and flying and sp["flags"] & 1 and rep.armed:
                for a in AXES:
                    e = float(rec[a]) - float(sp[a])
                    rep.tracking[a].add(wrap_deg(e) if a == "angle_z" else e)
        elif typ == "link":
            rep.link = {k: v for k, v in rec.items() if k not in ("t", "utc", "type")}
        elif typ == "end":
            rep.result, rep.exit_code = rec["result"], rec.get("exit_code")
        elif typ == "error":
            rep.errors.append(rec["message"])
        elif typ == "event":
            name = rec["name"]
            if name == "armed":
                rep.armed, armed_at = True, t
            elif name == "arm_failed" and not rep.armed:
                rep.arm_failure = rec.get("detail") or "the controller did not confirm arming"
            elif name == "failsafe":
                rep.failsafes += 1
            elif name == "landed":
                rep.relay_landed = True
            elif name == "controller_disarmed" and "LANDED_DISARMED" in str(rec.get("detail")):
                rep.landed_disarmed = True
            elif name in ("abort", "kill") and rep.abort_reason is None:
                rep.abort_reason = rec.get("detail") or name
        for hf in HEIGHT_FIELDS:  # height telemetry, when the log has it
            h = rec.get(hf)
            if isinstance(h, int | float) and not isinstance(h, bool) and math.isfinite(h):
                rep.max_height_m = max(rep.max_height_m or 0.0, float(h))
                rep.final_height_m, rep.height_source = float(h), "telemetry"
    if have_att:
        rep.max_tilt_deg, rep.max_tilt_source = tilt_att, "measured, ATTITUDE_CTRL"
    if rep.truth is not None:
        _truth(rep, rep.truth)
    return rep


def _num(v: Any) -> float | None:
    if isinstance(v, int | float) and not isinstance(v, bool):
        try:
            f = float(v)
        except OverflowError:
            return None
        return f if math.isfinite(f) else None
    return None


def _quat(v: Any) -> tuple[float, float, float, float] | None:
    if not isinstance(v, list | tuple) or len(v) != 4:
        return None
    c = [_num(x) for x in v]
    if any(x is None for x in c):
        return None
    w, x, y, z = (float(x) for x in c if x is not None)
    if w * w + x * x + y * y + z * z == 0.0:
        return None
    return normalize((w, x, y, z))


def _truth(rep: FlightReport, truth: Path) -> None:
    """The simulator's truth log: true height, true tilt, estimator error (bad lines skipped)."""
    n, total, worst, tilt = 0, 0.0, 0.0, 0.0
    height: float | None = None
    last: float | None = None
    touchdown: float | None = None
    prev_vz: float | None = None
    with truth.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, RecursionError):
                continue
            if not isinstance(rec, dict):
                continue
            pos = rec.get("position", rec.get("pos"))
            if isinstance(pos, list) and len(pos) == 3 and (z := _num(pos[2])) is not None:
                vel = rec.get("vel")
                vz = _num(vel[2]) if isinstance(vel, list) and len(vel) == 3 else None
                if last is not None and last > GROUND_M >= z and prev_vz is not None:
                    touchdown = max(touchdown or 0.0, -prev_vz)  # the last record in the air
                height, last = max(height if height is not None else 0.0, z), z
                prev_vz = vz
            tq, eq = _quat(rec.get("true_q")), _quat(rec.get("est_q"))
            if tq is None or eq is None:
                continue
            err = tilt_error_deg(tq, eq)
            n += 1
            total += err
            worst = max(worst, err)
            tilt = max(tilt, tilt_deg(tq))
    if height is not None:
        rep.max_height_m, rep.height_source = height, "simulator truth log"
        rep.final_height_m = last
        rep.touchdown_mps = touchdown
    if n:
        rep.est_err_mean_deg, rep.est_err_max_deg = total / n, worst
        rep.max_tilt_deg, rep.max_tilt_source = tilt, "true attitude, simulator truth log"
