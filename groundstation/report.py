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
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.linkreport import hold_summary, link_lines
from groundstation.linkstats import Hold, HoldTracker
from groundstation.logreader import iter_log
from groundstation.touchdown import Descent, Landing
from shared.quaternion import normalize, tilt_deg, tilt_error_deg, wrap_deg

AXES = ("angle_x", "angle_y", "angle_z")
FLYING_SOURCES = frozenset({"table", "onboard", "joystick", "mavlink"})
"""Setpoint sources that are the pilot's flying (``onboard``: a row the relay plays, v3)."""
LIFT_OFF_HEIGHT_M = 0.05
"""A vehicle whose height never reaches this stayed on the ground."""
SIM_HOVER_POWER_PCT = 50.0
"""About what the simulated X525 needs to hover (onboard's airframe)."""
MAX_TILT_DEG = math.hypot(180.0, 180.0)
"""The report's tilt is the hypot of angle_x and angle_y, each within +-180 (shared.ranges):
beyond that it cannot have been measured."""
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
    """The controller (or, on Betaflight, the relay's landing) disarmed on touchdown
    (LANDED_DISARMED ended the abort or the landing after the table)."""
    faults: list[str] = field(default_factory=list)
    """Controller faults the flight went on through (``controller_degraded`` events)."""
    errors: list[str] = field(default_factory=list)
    tracking: dict[str, AxisError] = field(default_factory=lambda: {a: AxisError() for a in AXES})
    max_tilt_deg: float | None = None
    max_tilt_source: str = ""
    est_err_mean_deg: float | None = None
    est_err_max_deg: float | None = None
    est_note: str | None = None
    """Why there is no estimator error line (Betaflight SITL has no estimate of its own)."""
    max_height_m: float | None = None
    final_height_m: float | None = None
    """The last height logged (the truth log's or telemetry's): on the ground at the end?"""
    height_source: str = ""
    max_power: float | None = None
    """Highest power the table or the sticks commanded while armed (0..1)."""
    link: dict[str, Any] = field(default_factory=dict)
    holds: list[Hold] = field(default_factory=list)
    """Link holds (relay state HOLD, protocol v3): groundstation.linkreport."""
    failsafes: int = 0
    picture: Path | None = None
    truth: Path | None = None
    landing: Landing | None = None
    """How it came down (touchdown speed, height of fall, a disarm in the air), from the
    best height source the flight has (groundstation.touchdown)."""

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
            "estimator_note": self.est_note,
            "max_height_m": self.max_height_m,
            "final_height_m": self.final_height_m,
            "left_ground": self.left_ground,
            "link": self.link,
            "link_holds": hold_summary(self.holds),
            "failsafes": self.failsafes,
            "controller_faults": self.faults,
            "touchdown": None if self.landing is None else self._landing_dict(self.landing),
            "picture": None if self.picture is None else str(self.picture),
            "truth_log": None if self.truth is None else str(self.truth),
        }

    @staticmethod
    def _landing_dict(ld: Landing) -> dict[str, Any]:
        return {
            "kind": ld.kind,
            "speed_m_s": ld.speed_m_s,
            "fall_height_m": ld.fall_height_m,
            "hardest_m_s": ld.hardest_m_s,
            "disarm_in_air_m": ld.disarm_in_air_m,
            "source": ld.source,
        }

    # ------------------------------------------------------------------ words

    def _in_air(self) -> str:
        ld = self.landing
        if ld is None or ld.disarm_in_air_m is None:
            return ""
        return f"disarmed in the air at {ld.disarm_in_air_m:.2f} m"

    def _ending(self) -> str:
        what = "the table" if self.mode == "table" else "the session"
        in_air = self._in_air()
        if self.result == "completed":
            out = f"completed {what}"
            if in_air:
                out += f"; {in_air}"
            elif self.landed_disarmed:
                out += ", then landed by the relay and disarmed on touchdown"
            elif self.armed:
                out += " and disarmed"
            if self.faults:
                out += f", with {len(self.faults)} controller fault(s): {self.faults[0]}"
            return out
        if self.result == "aborted":
            why = f" ({self.abort_reason})" if self.abort_reason else ""
            if in_air:
                return f"aborted{why}: {in_air}"
            if self.relay_landed:
                return f"aborted{why}: the relay landed and disarmed it"
            if self.left_ground is False:
                # on the ground the controller has nothing to land: it disarms at once
                return f"aborted{why}: on the ground, disarmed"
            ld = self.landing
            if ld is None:
                return f"aborted{why}: levelled, disarmed (no height in the log: touchdown unknown)"
            if ld.kind == "none":
                return f"aborted{why}: levelled and descending, no touchdown in the log"
            if not ld.gentle:
                return f"aborted{why}: levelled and descended, but {ld.words()}; disarmed"
            if self.landed_disarmed:
                return f"aborted{why}: levelled, landed, disarmed on touchdown"
            return f"aborted{why}: levelled, descended, disarmed"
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
            ld = self.landing
            if ld is not None and ld.expected_m_s is not None:
                head += f", {ld.words()}"  # disarmed in the air; the log ends in the fall
            elif fin is not None:
                if fin >= LIFT_OFF_HEIGHT_M:
                    head += f", still {fin:.2f} m up when the log ended"
                elif ld is not None and ld.kind != "none":
                    head += f", {ld.words()}"
                else:
                    head += ", on the ground at the end"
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
        ld = self.landing
        if ld is not None and self.left_ground:
            if ld.speed_m_s is None and ld.expected_m_s is not None:
                out.append(
                    f"  touchdown: not in the log: {ld.kind.upper()} expected, disarmed in "
                    f"the air at {ld.disarm_in_air_m:.2f} m, ~{ld.expected_m_s:.1f} m/s in "
                    f"free fall ({ld.source})"
                )
            elif ld.speed_m_s is None:
                out.append(f"  touchdown: none in the log ({ld.source})")
            else:
                line = f"  touchdown: {ld.speed_m_s:.2f} m/s"
                if ld.kind != "landing":
                    line += f": {ld.kind.upper()}"
                    if ld.fall_height_m is not None:
                        line += f", fall from {ld.fall_height_m:.2f} m"
                if ld.disarm_in_air_m is not None:
                    line += f", disarmed in the air at {ld.disarm_in_air_m:.2f} m"
                if ld.hardest_m_s is not None and ld.hardest_m_s > ld.speed_m_s + 0.05:
                    line += f" (hardest of its touchdowns {ld.hardest_m_s:.2f} m/s)"
                out.append(f"{line} ({ld.source})")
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
        if self.est_note is not None:
            out.append(f"  estimator error: {self.est_note}")
        elif self.est_err_mean_deg is not None:
            out.append(
                "  estimator error (tilt, truth vs estimate, heading ignored): mean "
                f"{_f(self.est_err_mean_deg)}  max {_f(self.est_err_max_deg)}"
            )
        return out

    def link_lines(self) -> list[str]:
        return link_lines(self.link, self.holds, self.failsafes)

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
        """The report for a terminal: strings from the log (reasons, errors, names) have
        their control characters escaped (:func:`printable`), so a hostile log cannot
        drive the terminal (``completed\\x1b[8m hidden``)."""
        if not self.armed:
            return printable(f"flight report: {self.log}: {self.summary()}")
        return "\n".join(printable(line) for sec in self.sections() for line in sec)


_CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u200b-\u200f\u2028-\u202e\u2066-\u2069]")
"""C0 and C1 controls (ESC, CSI, BEL, CR, ...) and the invisible and bidirectional
formatting characters that can make a line read as something else."""


def printable(line: str) -> str:
    """``line`` with every control character shown as an escape (``\\x1b``, ``\\u202e``)."""

    def esc(m: re.Match[str]) -> str:
        c = ord(m.group())
        return f"\\x{c:02x}" if c < 0x100 else f"\\u{c:04x}"

    return _CONTROL.sub(esc, line)


def analyse(log: Path, truth: Path | None = None) -> FlightReport:
    """The report of ``log`` (raises :class:`~groundstation.logreader.LogInvalid`)."""
    rep = FlightReport(log=log, truth=truth if truth is not None and truth.exists() else None)
    sp: dict[str, Any] | None = None
    tilt_att = 0.0
    have_att = False
    armed_at: float | None = None
    holds = HoldTracker()
    reported: list[Hold] = []
    by_truth = Descent("simulator truth, flight log")
    by_estimate = Descent("controller's vertical estimate")
    for _, rec in iter_log(log):  # streamed: memory does not grow with the log
        typ, t = rec["type"], rec["t"]
        rep.duration_s = max(rep.duration_s, t)
        if typ == "start":
            rep.mode, rep.table, rep.sim = rec["mode"], rec.get("table"), bool(rec.get("sim"))
        elif typ == "setpoint":
            rep.setpoints += 1
            if armed_at is not None and sp is not None and sp["flags"] & 1:
                rep.armed_s += max(0.0, t - float(sp["t"]))
                if not rec["flags"] & 1:  # the ground station disarmed here
                    by_truth.disarmed(t)
                    by_estimate.disarmed(t)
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
        elif typ == "relay_status":
            holds.state(t, rec["state"])
        elif typ == "hold" and isinstance(hs := rec.get("hold_s"), int | float):
            # the relay's own report of a hold that is over (v3): exact, not 0.5 s steps
            ended = "LINKED" if rec.get("resumed") else "FAILSAFE"
            reported.append(Hold(max(0.0, t - float(hs)), float(hs), ended))
        elif typ == "truth" and _num(rec.get("height")) is not None:
            by_truth.sample(t, float(rec["height"]), _num(rec.get("vz")) or 0.0)
        elif typ == "vertical" and _num(rec.get("height")) is not None:
            by_estimate.sample(t, float(rec["height"]), _num(rec.get("vz")) or 0.0)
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
            elif name == "controller_degraded":
                rep.faults.append(str(rec.get("detail") or name))
            elif name in ("abort", "kill") and rep.abort_reason is None:
                rep.abort_reason = rec.get("detail") or name
        for hf in HEIGHT_FIELDS:  # height telemetry, when the log has it
            h = rec.get(hf)
            if isinstance(h, int | float) and not isinstance(h, bool) and math.isfinite(h):
                rep.max_height_m = max(rep.max_height_m or 0.0, float(h))
                rep.final_height_m, rep.height_source = float(h), "telemetry"
    holds.finish(rep.duration_s)
    rep.holds = reported or holds.holds
    if have_att and tilt_att <= MAX_TILT_DEG:
        rep.max_tilt_deg, rep.max_tilt_source = tilt_att, "measured, ATTITUDE_CTRL"
    elif have_att:  # a log from before the decoder's range checks (shared.ranges)
        rep.max_tilt_deg, rep.max_tilt_source = None, ""
        rep.errors.append(f"impossible attitude values in the log (tilt {tilt_att:.3g} deg)")
    for d in (by_truth, by_estimate):
        if d.samples:
            rep.landing = d.result()
            break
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
    betaflight = False
    descent = Descent("simulator truth log")
    prev: tuple[float, float] | None = None
    with truth.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, RecursionError):
                continue
            if not isinstance(rec, dict):
                continue
            betaflight = betaflight or rec.get("fc") == "betaflight"
            pos = rec.get("position", rec.get("pos"))
            if isinstance(pos, list) and len(pos) == 3 and (z := _num(pos[2])) is not None:
                height, last = max(height if height is not None else 0.0, z), z
                vel, ts = rec.get("vel"), _num(rec.get("t"))
                vz = _num(vel[2]) if isinstance(vel, list) and len(vel) == 3 else None
                if vz is None and ts is not None and prev is not None and ts > prev[0]:
                    vz = (z - prev[1]) / (ts - prev[0])  # an older truth log: no velocity
                armed = rec.get("armed")
                if ts is not None:
                    prev = (ts, z)
                    descent.sample(ts, z, vz or 0.0, armed if isinstance(armed, bool) else None)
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
    if betaflight:  # its est_q is the simulator's own attitude: the error would read 0.00°
        rep.est_note = (
            "not measured: Betaflight SITL takes its attitude from the simulator "
            "(no estimator of its own to compare)"
        )
    if descent.samples:
        rep.landing = descent.result()
    if n:
        if not betaflight:
            rep.est_err_mean_deg, rep.est_err_max_deg = total / n, worst
        rep.max_tilt_deg, rep.max_tilt_source = tilt, "true attitude, simulator truth log"
