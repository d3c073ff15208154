"""The progress line on stderr: current row, time left, height, link state and quality.

On a terminal it redraws one line in place (about 5 times a second); otherwise it
writes a plain line on every row change and phase change, so a log file or CI
output stays readable. Messages for the pilot go through :func:`say`, which clears a
drawn line first (a message never runs into the line: ``loss 0%joystick: ...``).

The link part: the relay's state (HOLD in a v3 link hold), then the round trip (p50/p95),
loss and longest silence over the last 30 s (:mod:`groundstation.linkstats`). A manual
(joystick / keyboard) flight also shows the height and vertical speed (the controller's
estimate; the simulator's truth with ``--sim``) and the hover hint (the controller's hover
power estimate: the power to hold for a hover).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from groundstation.flight import FlightSession, Phase
from groundstation.linkstats import quality_text
from groundstation.table_pilot import TablePilot

REDRAW_PERIOD_S = 0.2
BAR_WIDTH = 24


def abort_text(session: FlightSession) -> str | None:
    """What the pilot reads while the abort / landing runs, and once it has ended."""
    if session.phase == Phase.ABORT:
        after_table = getattr(session, "landing_reason", None) is not None
        what = "landing after the table" if after_table else "abort: landing"
        return f"{what}, disarms on touchdown (Ctrl-C again: disarm now, it drops)"
    if session.phase in (Phase.DISARM, Phase.DONE) and getattr(session, "landed", False):
        return "landed, disarmed"
    return None


def link_text(session: FlightSession) -> str:
    st = session.client.status
    state = "NO LINK" if st is None or not session.client.link_up else st.state.name
    if st is not None and session.client.link_up and not st.serial_up:
        state += " SERIAL DOWN"
    if st is not None and st.hold is not None and st.state.name == "HOLD":
        state += f" {st.hold.hold_ms / 1000.0:.1f} s (link hold: level, height held)"
    return f"relay {state} {quality_text(session.client.stats.snapshot())}"


Truth = Callable[[], "tuple[float, float] | None"]
"""The simulator's newest true (height m, vertical speed m/s), or None."""


def height_text(session: FlightSession, truth: Truth | None = None) -> str:
    """``h 4.8 m vz +0.2 m/s (truth) hover 50%``: what a pilot flying by hand needs."""
    got = truth() if truth is not None else None
    src = " (truth)" if got is not None else ""
    if got is None:
        got = session.vertical
    hv = "h - vz -" if got is None else f"h {got[0]:5.1f} m vz {got[1]:+4.1f} m/s{src}"
    hover = "-" if session.hover is None else f"{session.hover * 100:.0f}%"
    return f"{hv} hover {hover}"


class Progress:
    def __init__(self, stream: TextIO | None = None, tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._last_draw = 0.0
        self._last_key: tuple[object, ...] | None = None
        self._drawn = False
        self.truth: Truth | None = None
        """With ``--sim``: the simulator's truth (height, vz) for the manual flight's line."""

    def say(self, msg: str) -> None:
        """A message for the pilot on its own line (the progress line is drawn again after)."""
        if self.tty and self._drawn:
            self.stream.write("\r\x1b[K")
            self._last_draw = 0.0
        self.stream.write(msg + "\n")
        self.stream.flush()

    def update(self, session: FlightSession) -> None:
        pilot = session.pilot
        t = session.t
        if isinstance(pilot, TablePilot):
            row = pilot.row
            left = pilot.time_left(t) if session.phase == Phase.FLYING else 0.0
            frac = min(1.0, t / pilot.total_s) if pilot.total_s else 1.0
            where = "arming" if row is None else f"row {row + 1}/{len(pilot.table.rows)}"
        else:
            row, left, frac, where = None, 0.0, 0.0, "manual"
        phase = session.phase.value
        word = getattr(pilot, "status_word", None)  # not armed / on the ground / airborne ...
        if session.phase == Phase.FLYING and callable(word):
            phase = str(word(session))
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw < REDRAW_PERIOD_S and session.phase != Phase.DONE:
                return
            self._last_draw = now
            fill = int(frac * BAR_WIDTH)
            bar = "#" * fill + "-" * (BAR_WIDTH - fill)
            sp = session.last_sp
            # a manual flight has no end to count down to: no bar, no time left
            head = f"{where} {phase}"
            if (abort := abort_text(session)) is not None:
                head = f"{where} {abort}"  # never a countdown that says nothing
            elif isinstance(pilot, TablePilot):
                head = f"[{bar}] {head} {left:5.1f} s left"
            else:
                head = f"{head}  {height_text(session, self.truth)}"
            line = (
                f"\r{head}  "
                f"P {sp.power * 100:3.0f}% X {sp.angle_x:+5.1f} Y {sp.angle_y:+5.1f}  "
                f"{link_text(session)}"
            )
            self.stream.write(line[:240] + "\x1b[K")
            self.stream.flush()
            self._drawn = True
        else:
            abort = abort_text(session)
            key = (row, phase, abort)
            if key != self._last_key:
                self._last_key = key
                what = phase if abort is None else abort
                self.stream.write(f"t={t:6.1f} s  {where}  {what}  {link_text(session)}\n")
                self.stream.flush()

    def finish(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()


_current: Progress | None = None


def current() -> Progress | None:
    """The progress line of the flight running now (None between flights)."""
    return _current


def set_current(progress: Progress | None) -> None:
    global _current
    _current = progress


def say(msg: str) -> None:
    """A message for the pilot on stderr, clear of the progress line when one is drawn."""
    if _current is not None:
        _current.say(msg)
        return
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()
