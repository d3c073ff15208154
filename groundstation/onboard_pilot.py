"""A table played on the relay (protocol v3, PROTOCOL.md 8): upload, start, supervise.

``groundstation fly`` over a v3 relay (unless ``--stream``): before arming,
:func:`upload_table` sends the validated table's bytes (``shared.onboard_table``) in
chunks, each acknowledged with the bytes the relay holds (a lost or duplicated chunk is
sent again from there), and the relay checks the SHA-256. The :class:`OnboardTablePilot`
arms as the streaming :class:`~groundstation.table_pilot.TablePilot` does (power 0 until
the controller confirms), then sends TABLE_START; from its answer on the relay plays the
rows on its own schedule and the ground station only supervises: a HEARTBEAT at each
10 Hz tick, the relay's row reports (RELAY_STATUS) shown and logged. A stall of the link
changes nothing in the flight; supervision silence is a hold, then FAILSAFE, on the
relay. An abort (Ctrl-C, a fault) sends the abort's setpoints: the first one stops the
table on the relay; a disarm goes at once, as always.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

from groundstation.client import ControllerError, LinkClient, RequestTimeout
from groundstation.errors import GroundStationError
from groundstation.flight import EXIT_ERROR, Command
from groundstation.table_pilot import TablePilot
from groundstation.tables import Table
from shared.ids import PlayerState, SetpointFlag
from shared.messages import (
    MAX_CHUNK_BYTES,
    Ack,
    Message,
    RelayStatus,
    Setpoint,
    TableChunk,
    TableChunkResponse,
    TableLoad,
    TableStart,
    TableStartResponse,
)
from shared.onboard_table import encode_rows, setpoint_row, table_digest

if TYPE_CHECKING:
    from groundstation.flight import FlightSession

END_MARGIN_S = 1.0
"""The table's end on this station's clock plus this, without the relay's DONE: over."""
UPLOAD_TIMEOUT_S = 0.5
UPLOAD_RETRIES = 4
"""Each upload step waits this long for its answer, this many times more (idempotent)."""


class UploadFailed(GroundStationError):
    """The relay did not take the table (one line for the operator)."""


def table_bytes(table: Table) -> bytes:
    """The table as the relay plays it: one SETPOINT row (ARM) per table row."""
    arm = int(SetpointFlag.ARM)
    return encode_rows(
        setpoint_row(r.duration, Setpoint(r.power, r.angle_x, r.angle_y, r.angle_z, arm))
        for r in table.rows
    )


async def upload_table(client: LinkClient, data: bytes) -> None:
    """TABLE_LOAD, then the chunks from where the relay says it is; raises UploadFailed."""
    digest = table_digest(data)
    try:
        await client.ask(TableLoad(len(data), digest), Ack, UPLOAD_TIMEOUT_S, UPLOAD_RETRIES)
        received = 0
        while received < len(data):
            chunk = TableChunk(received, data[received : received + MAX_CHUNK_BYTES])
            answer = await client.ask(chunk, TableChunkResponse, UPLOAD_TIMEOUT_S, UPLOAD_RETRIES)
            if not received < answer.received <= len(data):
                raise UploadFailed(
                    f"table upload: the relay holds {answer.received} bytes after a chunk at "
                    f"{received} (expected more, at most {len(data)})"
                )
            received = answer.received
    except (ControllerError, RequestTimeout) as exc:
        raise UploadFailed(f"the relay did not take the table: {exc}") from None


class OnboardTablePilot(TablePilot):
    """The table pilot when the relay plays the table (see the module docstring)."""

    def __init__(self, table: Table, client: LinkClient, data: bytes) -> None:
        super().__init__(table)
        self.client = client
        self.digest = table_digest(data)
        self._session: FlightSession | None = None
        self._start: asyncio.Future[Message] | None = None
        self._started_t: float | None = None
        self.relay_row: int | None = None
        self.relay_player: PlayerState | None = None

    def arm_result(self, session: FlightSession, confirmed: bool, message: str) -> None:
        self._session = session
        super().arm_result(session, confirmed, message)

    def _send_start(self, t: float) -> None:
        fut = self.client.submit(TableStart(self.digest), UPLOAD_TIMEOUT_S)
        self._start = fut

        def done(f: asyncio.Future[Message]) -> None:
            s = self._session
            if f.cancelled() or s is None:
                return
            exc = f.exception()
            if exc is not None or not isinstance(f.result(), TableStartResponse):
                why = exc if exc is not None else f.result()
                s.flog.event("table_refused", str(why))
                s.fail(f"the relay did not start the table ({why})", EXIT_ERROR)
                return
            self._started_t = s.t
            s.flog.event("table_started", f"the relay plays {len(self.table.rows)} rows")

        fut.add_done_callback(done)

    def command(self, t: float) -> Command | None:
        arm = int(SetpointFlag.ARM)
        if self.rows_start is None:
            ready = t >= self.arm_time_s - 1e-9 and self.confirmed
            if ready and self._start is None:
                self._send_start(t)
            if self._started_t is None:
                heading = self.table.rows[0].angle_z if self.table.rows else 0.0
                # From TABLE_START on no setpoint of ours: one would stop the table there.
                waiting = self._start is not None
                return Command(Setpoint(0.0, 0.0, 0.0, heading, arm), "arm", None, waiting)
            self.rows_start = self._started_t
        tt = t - self.rows_start
        i = self.table.row_at(tt)
        if self.relay_player == PlayerState.DONE or tt >= self.table.duration + END_MARGIN_S:
            return None  # the relay says it is over (it disarmed), or it should have long ago
        if i is None:
            i = len(self.table.rows) - 1  # the relay started a little later: its last row
        r = self.table.rows[i]
        self.row = self.relay_row if self.relay_row is not None else i
        sp = Setpoint(r.power, r.angle_x, r.angle_y, r.angle_z, arm)
        return Command(sp, "onboard", self.row, heartbeat=True)

    def controller_fault(self, session: FlightSession, disarmed: bool, message: str) -> None:
        """The relay disarms the vehicle itself after the last row: that DISARMED is the
        table's end, not a fault (the streaming table's end is this station's disarm)."""
        start = self.rows_start
        if disarmed and start is not None and session.t - start >= self.table.duration - 0.5:
            session.flog.event("table_done", f"the relay ended the table: {message}")
            self.relay_player = PlayerState.DONE
            return
        super().controller_fault(session, disarmed, message)

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        h = status.hold
        if h is not None and self._started_t is not None:
            self.relay_row = h.row_index
            self.relay_player = PlayerState(h.player)
            if self.relay_player == PlayerState.STOPPED and not self.aborted_by_relay:
                self.aborted_by_relay = True
                session.start_abort("the relay stopped the table")
        super().relay_state(session, status, fresh)
