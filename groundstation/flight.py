"""A flight: setpoint stream, telemetry poller, relay watch, abort procedure, flight log.

:class:`FlightSession` is the same for table and joystick flights; what differs is
the :class:`Pilot` that says, at each 10 Hz tick, which setpoint to send. The
session owns three absolute schedules (setpoints at 10 Hz, telemetry requests at
10 Hz offset by half a period, housekeeping at 1 Hz), all cancelled on exit.

Abort procedure (INTERFACES.md "Abort"): :meth:`FlightSession.interrupt` once =
level (angle_x = angle_y = 0), keep the heading, power = min(last power, failsafe
power), ARM, for the failsafe duration, then disarm; twice = disarm at once. A
disarm is :data:`DISARM_SETPOINTS` setpoints with ARM clear and power 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Any, Protocol

from groundstation.client import LinkClient, RequestTimeout
from groundstation.flightlog import FlightLog
from groundstation.schedule import SETPOINT_PERIOD_S, Periodic
from shared.ids import Module, RelayState, SetpointFlag
from shared.messages import (
    CurrOutput,
    CurrOutputResponse,
    MeasurementResponse,
    Message,
    RelayStatus,
    RequestMeasurement,
    Setpoint,
)

log = logging.getLogger(__name__)

DISARM_SETPOINTS = 5
"""Disarm setpoints sent at the end of every flight (and on a second Ctrl-C)."""
TELEMETRY_TIMEOUT_S = 0.5
HOUSEKEEPING_PERIOD_S = 1.0
DEFAULT_FAILSAFE_POWER = 0.3
DEFAULT_FAILSAFE_DURATION_S = 10.0
IDLE_POWER = 0.05
"""At or below this power the vehicle is on the ground: an abort disarms at once."""

EXIT_OK = 0
EXIT_ABORTED = 1
EXIT_USAGE = 2
EXIT_LINK = 3
EXIT_ERROR = 4


class Phase(Enum):
    FLYING = "flying"
    ABORT = "abort"
    DISARM = "disarm"
    DONE = "done"


@dataclass(frozen=True, slots=True)
class Command:
    """What a pilot wants sent at one tick."""

    setpoint: Setpoint
    source: str
    row: int | None = None


class Pilot(Protocol):
    mode: str

    def command(self, t: float) -> Command | None:
        """The setpoint for ``t`` s after the stream started; None = finished."""

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        """A RELAY_STATUS arrived; ``fresh`` = a failsafe that happened in this flight."""

    def housekeeping(self, session: FlightSession, t: float) -> None:
        """Called once a second (progress records, ...)."""


def level_descent(last: Setpoint, failsafe_power: float) -> Setpoint:
    """The abort setpoint: level, same heading, power capped at the failsafe power."""
    return Setpoint(min(last.power, failsafe_power), 0.0, 0.0, last.angle_z, int(SetpointFlag.ARM))


DISARM = Setpoint(0.0, 0.0, 0.0, 0.0, 0)


class FlightSession:
    """Runs one flight through ``client`` for ``pilot``, logging to ``flog``."""

    def __init__(
        self,
        client: LinkClient,
        pilot: Pilot,
        flog: FlightLog,
        *,
        failsafe_power: float = DEFAULT_FAILSAFE_POWER,
        failsafe_duration: float = DEFAULT_FAILSAFE_DURATION_S,
        baseline: RelayStatus | None = None,
        on_update: Callable[[FlightSession], None] | None = None,
    ) -> None:
        self.client = client
        self.pilot = pilot
        self.flog = flog
        self.failsafe_power = failsafe_power
        self.failsafe_duration = failsafe_duration
        self.phase = Phase.FLYING
        self.result = "completed"
        self.exit_code = EXIT_OK
        self.last_sp: Setpoint = DISARM
        self.last_cmd: Command | None = None
        self._abort_t: float | None = None
        self._disarm_left = DISARM_SETPOINTS
        self._t = 0.0
        self._baseline_failsafes = baseline.failsafe_count if baseline else 0
        self._seen_linked = False
        self._last_state: RelayState | None = baseline.state if baseline else None
        self._link_up = True
        self.on_update = on_update
        self.attitude: tuple[float, ...] | None = None
        self.quat: tuple[float, ...] | None = None
        self.motors: tuple[float, ...] | None = None
        self.streamer = Periodic(SETPOINT_PERIOD_S, self._setpoint_tick)
        self.poller = Periodic(SETPOINT_PERIOD_S, self._poll_tick, offset_s=SETPOINT_PERIOD_S / 2)
        self.house = Periodic(HOUSEKEEPING_PERIOD_S, self._house_tick, offset_s=0.25)
        self._start: float | None = None

    # ------------------------------------------------------------------ control

    @property
    def t(self) -> float:
        return self._t

    def _clock(self) -> float:
        """Seconds since the stream started, now (a status may arrive between ticks)."""
        if self._start is None:
            return self._t
        return asyncio.get_running_loop().time() - self._start

    def interrupt(self, reason: str = "Ctrl-C") -> None:
        """First call: abort (level + descend); second: disarm at once."""
        if self.phase == Phase.FLYING:
            self.start_abort(reason)
        elif self.phase == Phase.ABORT:
            self.flog.event("abort_disarm", reason)
            self.result = "aborted"
            self.exit_code = EXIT_ABORTED
            self._start_disarm()

    def start_abort(self, reason: str) -> None:
        if self.phase != Phase.FLYING:
            return
        if not self.last_sp.armed:
            self._start_disarm()  # joystick flight, disarmed: a plain end of the session
            return
        self.result = "aborted"
        self.exit_code = EXIT_ABORTED
        self.flog.event("abort", reason)
        if self.last_sp.power <= IDLE_POWER:
            self._start_disarm()  # on the ground: nothing to descend from
            return
        self.phase = Phase.ABORT
        self._abort_t = max(self._t, self._clock())

    def kill(self, reason: str = "kill") -> None:
        """Disarm at once (joystick kill button), and send one disarm right now."""
        self.flog.event("kill", reason)
        if self.phase == Phase.ABORT:
            self._start_disarm()  # the descent ends too: nothing armed is sent after a kill
        self._send(Command(DISARM, "disarm"))

    def _start_disarm(self) -> None:
        self.phase = Phase.DISARM
        self._disarm_left = DISARM_SETPOINTS

    # ------------------------------------------------------------------ ticks

    def _send(self, cmd: Command) -> None:
        sp = cmd.setpoint
        try:
            seq = self.client.send_setpoint(sp)
        except Exception as exc:  # a socket error must not stop the stream
            log.warning("setpoint not sent: %s", exc)
            return
        self.flog.write("setpoint", seq=seq, **asdict(sp), source=cmd.source, row=cmd.row)
        if sp.armed and not self.last_sp.armed:
            self.flog.event("armed", cmd.source)
        elif not sp.armed and self.last_sp.armed:
            self.flog.event("disarmed", cmd.source)
        self.last_sp = sp
        self.last_cmd = cmd

    def _setpoint_tick(self, k: int) -> bool:
        self._t = k * SETPOINT_PERIOD_S
        if self.phase == Phase.FLYING:
            cmd = self.pilot.command(self._t)
            if cmd is None:
                self._start_disarm()
            else:
                row_changed = self.last_cmd is not None and cmd.row != self.last_cmd.row
                self._send(cmd)
                if row_changed and cmd.row is not None:
                    self.pilot.housekeeping(self, self._t)
        if self.phase == Phase.ABORT:
            assert self._abort_t is not None
            if self._t - self._abort_t >= self.failsafe_duration:
                self._start_disarm()
            else:
                self._send(Command(level_descent(self.last_sp, self.failsafe_power), "abort"))
        if self.phase == Phase.DISARM:
            if self._disarm_left <= 0:
                self.phase = Phase.DONE
            else:
                self._disarm_left -= 1
                self._send(Command(DISARM, "disarm"))
        if self.on_update is not None:
            self.on_update(self)
        return self.phase != Phase.DONE

    def _poll_tick(self, k: int) -> bool:
        for msg in (
            RequestMeasurement(Module.IMU_HORIZON),
            RequestMeasurement(Module.ATTITUDE_CTRL),
            CurrOutput(Module.PWM_OUT),
        ):
            try:
                fut = self.client.submit(msg, TELEMETRY_TIMEOUT_S)
            except Exception as exc:
                log.warning("telemetry request not sent: %s", exc)
                continue
            fut.add_done_callback(self._telemetry_done)
        return True

    def _telemetry_done(self, fut: asyncio.Future[Message]) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None:
            if not isinstance(exc, RequestTimeout):
                log.debug("telemetry: %s", exc)
            return
        msg = fut.result()
        if isinstance(msg, MeasurementResponse):
            v = msg.values
            if msg.module == Module.IMU_HORIZON and len(v) >= 4:
                self.quat = v[:4]
                self.flog.write("quat", w=v[0], x=v[1], y=v[2], z=v[3])
            elif msg.module == Module.ATTITUDE_CTRL and len(v) >= 6:
                self.attitude = v[:6]
                self.flog.write(
                    "attitude",
                    angle_x=v[0],
                    angle_y=v[1],
                    angle_z=v[2],
                    rate_x=v[3],
                    rate_y=v[4],
                    rate_z=v[5],
                )
        elif isinstance(msg, CurrOutputResponse) and len(msg.values) >= 4:
            self.motors = msg.values[:4]
            self.flog.write("motors", m=list(msg.values[:4]))

    def _house_tick(self, k: int) -> bool:
        self._write_link()
        up = self.client.link_up
        if up != self._link_up:
            self._link_up = up
            age = self.client.status_age
            self.flog.event(
                "link_back" if up else "link_lost",
                "" if age is None else f"last relay status {age:.1f} s ago",
            )
        self.pilot.housekeeping(self, self._t)
        self.flog.sync()
        return True

    def _write_link(self) -> None:
        snap = asdict(self.client.stats.snapshot())
        self.flog.write("link", **snap, unauthenticated=self.client.rejects["envelope"])

    def _on_status(self, st: RelayStatus) -> None:
        self.flog.write("relay_status", **{**asdict(st), "state": st.state.name})
        if st.state == RelayState.LINKED:
            self._seen_linked = True
        fresh = st.failsafe_count > self._baseline_failsafes or self._seen_linked
        prev = self._last_state
        self._last_state = st.state
        if st.state != prev and fresh:
            if st.state == RelayState.FAILSAFE:
                self.flog.event("failsafe", f"relay failsafe #{st.failsafe_count}")
            elif st.state == RelayState.LANDED:
                self.flog.event("landed", "relay landed the vehicle and disarmed it")
            elif st.state == RelayState.LINKED and prev in (RelayState.FAILSAFE, RelayState.LANDED):
                self.flog.event("control_back", "relay handed control back")
        self.pilot.relay_state(self, st, fresh)

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        """Fly until the pilot is done or the abort finished; returns the exit code."""
        self.client.status_callbacks.append(self._on_status)
        loop = asyncio.get_running_loop()
        start = self._start = loop.time()
        tasks = [
            asyncio.create_task(self.poller.run(start), name="telemetry"),
            asyncio.create_task(self.house.run(start), name="housekeeping"),
        ]
        try:
            await self.streamer.run(start)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await self.client.drain(TELEMETRY_TIMEOUT_S)  # the last answers, for the log
            self._write_link()
            self.client.status_callbacks.remove(self._on_status)
        return self.exit_code

    def end_record(self) -> dict[str, Any]:
        return self.flog.write("end", result=self.result, exit_code=self.exit_code)
