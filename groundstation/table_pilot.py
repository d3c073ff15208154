"""The table player: arm at power 0 for 1 s, then each row for its duration.

The rows start only once the controller has confirmed arming (ARMED in LIST_CHECKER,
checked by the session): the arming phase is extended, still at power 0, up to
:data:`~groundstation.flight.ARM_CONFIRM_LIMIT_S`; no confirmation by then ends the
flight (disarm, exit 4, the session's one-line message).

At every 10 Hz tick it returns the row active at that moment (the seed's "repeat
the current setpoint" rule: a 2 s row is sent 20 times). A relay that reports
FAILSAFE or LANDED during the flight, or the serial link to the controller down
(``serial_up = 0``) while ARM is being sent, aborts the table for good (PROTOCOL.md
section 7): the session lands the vehicle itself once the link is back. So does a
controller that ran its own watchdog (one that disarmed itself gets the disarm at once),
and a link that stays silent (no RELAY_STATUS for 1.6 s): the table is not played on blind.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from groundstation.flight import EXIT_ERROR, Command, abort_power, abort_setpoint, controller_word
from groundstation.tables import RowKind, Table
from shared.ids import RelayState, SetpointFlag
from shared.messages import RelayStatus, Setpoint

if TYPE_CHECKING:
    from groundstation.flight import FlightSession

ARM_TIME_S = 1.0
NEXT_ROWS_SHOWN = 3


class TablePilot:
    mode = "table"

    def __init__(self, table: Table, arm_time_s: float = ARM_TIME_S) -> None:
        self.table = table
        self.arm_time_s = arm_time_s
        self.row: int | None = None
        self.aborted_by_relay = False
        self.confirmed = False
        """The controller logged ARMED (set by the session through :meth:`arm_result`)."""
        self.rows_start: float | None = None
        """Stream time of the first row: the arming time, or later if arming took longer."""
        self.landed = False
        """A land row ended with the controller's touchdown: the table is done."""
        self._last = Setpoint(0.0)
        self._land_sp: Setpoint | None = None
        self._session: FlightSession | None = None

    @property
    def arm_end_s(self) -> float:
        return self.arm_time_s if self.rows_start is None else self.rows_start

    @property
    def total_s(self) -> float:
        return self.arm_end_s + self.table.duration

    def time_left(self, t: float) -> float:
        return max(0.0, self.total_s - t)

    def status_word(self, session: FlightSession) -> str:
        """What the progress line says while the table plays: the truth, not "flying".

        From the controller: its ARMED confirmation, then its land detector (telemetry);
        a controller without one (Betaflight) is just "armed".
        """
        return controller_word(session) if session.controller_armed else "not armed yet"

    def arm_result(self, session: FlightSession, confirmed: bool, message: str) -> None:
        if confirmed:
            self.confirmed = True
            self._session = session  # a land row's ceiling uses its telemetry (hover)
        else:
            session.fail(message, EXIT_ERROR)

    def command(self, t: float) -> Command | None:
        if self.landed:
            return None  # the controller landed and disarmed: end (disarm setpoints)
        arm = int(SetpointFlag.ARM)
        if self.rows_start is None:
            if t < self.arm_time_s - 1e-9 or not self.confirmed:
                heading = self.table.rows[0].angle_z if self.table.rows else 0.0
                return Command(Setpoint(0.0, 0.0, 0.0, heading, arm), "arm", None)
            self.rows_start = max(self.arm_time_s, t)
        i = self.table.row_at(t - self.rows_start)
        if i is None:
            return None
        r = self.table.rows[i]
        self.row = i
        if r.kind == RowKind.LAND:
            # the controller's own landing (PROTOCOL.md 8): the abort's ARM|FAILSAFE
            # setpoint, level, at descent_rate; it disarms on touchdown, which ends the table
            if self._land_sp is None:
                hover = self._session.hover if self._session is not None else None
                self._land_sp = abort_setpoint(self._last, abort_power(self._last.power, hover))
            return Command(self._land_sp, "table", i)
        sp = r.setpoint()
        self._last = sp
        return Command(sp, "table", i)

    def controller_fault(self, session: FlightSession, disarmed: bool, message: str) -> None:
        i = self.row
        if disarmed and i is not None and self.table.rows[i].kind == RowKind.LAND:
            self.landed = True  # a land row's touchdown: what was asked for, not a fault
            session.flog.event("landed", f"land row (line {self.table.rows[i].line}): {message}")
            return
        self.aborted_by_relay = True
        session.start_abort(message)
        if disarmed:
            session.interrupt(message)  # already disarmed: disarm now, nothing armed after

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        if not status.serial_up and session.last_sp.armed and not self.aborted_by_relay:
            # The controller had no setpoints meanwhile: its own watchdog levels, descends
            # and may disarm it. Never resume the table (a low row would re-arm it).
            self.aborted_by_relay = True
            session.start_abort("relay reported the serial link to the controller down")
        if not fresh or status.state not in (RelayState.FAILSAFE, RelayState.LANDED):
            return
        if not self.aborted_by_relay:
            self.aborted_by_relay = True
            session.start_abort(f"relay reported {status.state.name}")
        if status.state == RelayState.LANDED:
            session.interrupt("relay landed the vehicle")  # already disarmed: disarm now

    def progress(self, t: float) -> dict[str, object]:
        rows = self.table.rows
        i = self.row
        tt = t - self.arm_end_s
        nxt = [] if i is None else rows[i + 1 : i + 1 + NEXT_ROWS_SHOWN]
        return {
            "row": i,
            "rows": len(rows),
            "row_time_left": 0.0 if i is None else round(self.table.row_time_left(i, tt), 2),
            "time_left": round(self.time_left(t), 2),
            "next_rows": [
                [round(r.power_pct, 3), r.angle_x, r.angle_y, r.angle_z, r.duration] for r in nxt
            ],
            **({"next_kinds": [r.describe() for r in nxt]} if self.table.vertical else {}),
        }

    def housekeeping(self, session: FlightSession, t: float) -> None:
        session.flog.write("progress", **self.progress(t))
        if not session.client.link_up:
            # No RELAY_STATUS for STATUS_STALE_S: the relay's watchdog has most likely fired
            # (or will); never play on blind. If the uplink still works, we land it ourselves.
            session.start_abort("link lost: no relay status")
