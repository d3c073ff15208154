"""The progress line on stderr: current row, time left, link state.

On a terminal it redraws one line in place (about 5 times a second); otherwise it
writes a plain line on every row change and phase change, so a log file or CI
output stays readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from groundstation.flight import FlightSession, Phase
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
    snap = session.client.stats.snapshot()
    rtt = "-" if snap.rtt_p50_ms is None else f"{snap.rtt_p50_ms:.0f}"
    return f"relay {state} rtt {rtt} ms loss {snap.loss_pct:.0f}%"


class Progress:
    def __init__(self, stream: TextIO | None = None, tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._last_draw = 0.0
        self._last_key: tuple[object, ...] | None = None
        self._drawn = False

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
            line = (
                f"\r{head}  "
                f"P {sp.power * 100:3.0f}% X {sp.angle_x:+5.1f} Y {sp.angle_y:+5.1f}  "
                f"{link_text(session)}"
            )
            self.stream.write(line[:200] + "\x1b[K")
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
