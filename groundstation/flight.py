"""A flight: setpoint stream, telemetry poller, relay watch, abort procedure, flight log.

:class:`FlightSession` is the same for table and joystick flights; what differs is
the :class:`Pilot` that says, at each 10 Hz tick, which setpoint to send. The
session owns three absolute schedules (setpoints at 10 Hz, telemetry requests at
10 Hz offset by half a period, housekeeping at 1 Hz), all cancelled on exit.

Abort procedure (docs/GROUNDSTATION.md "Abort procedure", docs/PROTOCOL.md "Failsafe descent"):
:meth:`FlightSession.interrupt` once = FAILSAFE setpoints (ARM|FAILSAFE, level, the
heading kept, power = :func:`abort_power`), so the controller lands itself, until
the controller reports itself disarmed in LIST_CHECKER (polled at 10 Hz during the
abort); the failsafe duration is only the backstop; twice = disarm at once. A
disarm is :data:`DISARM_SETPOINTS` setpoints with ARM clear and power 0.

Arming is verified (docs/GROUNDSTATION.md "Arming"): LIST_CHECKER is read once before the
stream starts, and once a second while disarmed (the newest entry is the baseline); from
the first ARM setpoint on, the session polls LIST_CHECKER with the telemetry (pipelined,
each with a timeout) until an ARMED entry newer than the baseline, and not followed by a
DISARMED one, appears. Until then every ARM setpoint goes out at power 0, level. No
confirmation within :data:`ARM_CONFIRM_LIMIT_S` of the first ARM setpoint: the pilot is
told (:meth:`Pilot.arm_result`): a table flight disarms and ends with exit 4, a joystick
pilot is disarmed and may arm again.

Faults the controller handled alone (docs/GROUNDSTATION.md "Controller faults"): while
the controller is confirmed armed the session keeps reading LIST_CHECKER every
:data:`FAULT_POLL_TICKS` telemetry ticks; a WATCHDOG_FIRED (it levelled and descended on its
own), or a WATCHDOG_DISARMED / DISARMED / RESET the session did not ask for, is logged
(``controller_failsafe`` / ``controller_disarmed`` events) and handed to the pilot
(:meth:`Pilot.controller_fault`): a table aborts for good. A RELAY_STATUS with
``serial_up = 0`` while ARM is being sent is logged (``serial_down``, then ``serial_back``)
and handed to the pilot through :meth:`Pilot.relay_state` (a table aborts for good: the
controller has run its own watchdog meanwhile, PROTOCOL.md section 7).

Link holds (v3 sessions, PROTOCOL.md 8): a RELAY_STATUS in HOLD is not a failure; the
session logs ``hold`` records (and events) from the relay's hold report and tells the
operator once each hold is over (``link hold 0.7 s, resumed``, :attr:`FlightSession.on_notice`).

The LIST_CHECKER codes are the protocol's; their one definition is
``shared.ids.CheckerEvent`` (the controller's ``shared.checker.Event`` is the same class).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from enum import Enum
from typing import Any, Protocol

from groundstation.client import LinkClient, RequestTimeout
from groundstation.flightlog import FlightLog
from shared import bf_arming
from shared.defaults import FAILSAFE_DURATION_S, FAILSAFE_POWER, SETPOINT_PERIOD_S
from shared.frame import RejectKind
from shared.ids import CheckerEvent, Module, RelayState
from shared.messages import (
    ARM_MAX_POWER,
    CheckerEntry,
    CurrOutput,
    CurrOutputResponse,
    ListChecker,
    ListCheckerResponse,
    MeasurementResponse,
    Message,
    RelayStatus,
    RequestMeasurement,
    Setpoint,
    failsafe_setpoint,
)
from shared.ranges import motors_in_range
from shared.schedule import Periodic

log = logging.getLogger(__name__)

DISARM_SETPOINTS = 5
"""Disarm setpoints sent at the end of every flight (and on a second Ctrl-C)."""
TELEMETRY_TIMEOUT_S = 0.5
HOUSEKEEPING_PERIOD_S = 1.0
DEFAULT_FAILSAFE_POWER = FAILSAFE_POWER
"""The controller's fixed failsafe power (CONNECTION failsafe_power; used by a controller
without a vertical-speed estimate, or with descent_rate 0)."""
DEFAULT_FAILSAFE_DURATION_S = FAILSAFE_DURATION_S
"""The abort's backstop: the controller disarms itself on touchdown (PROTOCOL.md 7)."""
ABORT_HOVER_MARGIN = 1.1
TASK_RESTARTS = 3
"""How often a crashed helper loop of a flight (telemetry, housekeeping) is started again;
the first crash aborts the flight (FlightSession.task_failed)."""
ABORT_MAX_POWER = 0.9
IDLE_POWER = ARM_MAX_POWER
"""At or below this power the vehicle is on the ground: an abort disarms at once."""

ARM_CONFIRM_LIMIT_S = 3.0
"""The controller must log ARMED within this long after the first ARM setpoint (table:
the 1 s arming phase is extended up to this; the start-up gyro calibration alone takes 1 s)."""
CHECKER_TIMEOUT_S = 0.5
"""Timeout of each LIST_CHECKER request (the baseline read, then one per 10 Hz poll)."""
CHECKER_READ_RETRIES = 1
ARM_LIMIT = ARM_CONFIRM_LIMIT_S - 1e-9  # the tick at exactly the limit counts
_NOT_ARMED = frozenset(
    {
        CheckerEvent.DISARMED,
        CheckerEvent.WATCHDOG_DISARMED,
        CheckerEvent.LANDED_DISARMED,
        CheckerEvent.RESET,
    }
)
_DEGRADED: dict[int, str] = {
    CheckerEvent.FC_NOT_ANSWERING: "the relay got no valid reply from the flight controller",
    CheckerEvent.FC_SETTINGS_UNSAFE: "the relay flies level at failsafe power",
    CheckerEvent.BARO_FAILED: "the barometer failed: the height is the accelerometer's alone",
}
"""Faults the controller or the relay reports while the flight goes on: each is logged
(event ``controller_degraded``) and named in the report."""
FAULT_POLL_TICKS = 5
"""While armed, LIST_CHECKER rides along with every 5th telemetry poll (2 Hz): a
controller that ran its own watchdog or disarmed itself is noticed within ~0.5 s."""

EXIT_OK = 0
EXIT_ABORTED = 1
EXIT_USAGE = 2
EXIT_LINK = 3
EXIT_ERROR = 4


def controller_word(session: FlightSession) -> str:
    """Once the controller confirmed arming: its land detector's word, from telemetry.

    ``on the ground`` or ``airborne``; just ``armed`` for a controller that reports no
    land detector (Betaflight). The progress line shows it instead of "flying".
    """
    if session.airborne is None:
        return "armed"
    return "airborne" if session.airborne else "on the ground"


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
    heartbeat: bool = False
    """The relay plays ``setpoint`` itself (a v3 onboard table): send a HEARTBEAT instead;
    the log's setpoint record (source ``onboard``) is the row the relay flies."""


class Pilot(Protocol):
    mode: str

    def command(self, t: float) -> Command | None:
        """The setpoint for ``t`` s after the stream started; None = finished."""

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        """A RELAY_STATUS arrived; ``fresh`` = a failsafe that happened in this flight."""

    def housekeeping(self, session: FlightSession, t: float) -> None:
        """Called once a second (progress records, ...)."""

    def arm_result(self, session: FlightSession, confirmed: bool, message: str) -> None:
        """The controller confirmed arming, or did not within ARM_CONFIRM_LIMIT_S."""

    def controller_fault(self, session: FlightSession, disarmed: bool, message: str) -> None:
        """The armed controller ran its own watchdog (``disarmed`` False) or disarmed
        itself (True) without being asked to."""


def new_entries(
    entries: tuple[CheckerEntry, ...], base: CheckerEntry | None
) -> tuple[CheckerEntry, ...]:
    """The LIST_CHECKER entries logged after ``base`` (all of them when there is none).

    The log is oldest first; ``base`` is found from the end. If it has rolled out of the
    bounded log, the entries later than its time are new.
    """
    if base is None:
        return entries
    for i in range(len(entries) - 1, -1, -1):
        if entries[i] == base:
            return entries[i + 1 :]
    return tuple(e for e in entries if e.time_ms > base.time_ms)


def arm_state(
    entries: tuple[CheckerEntry, ...], base: CheckerEntry | None
) -> tuple[CheckerEntry | None, bool]:
    """(the ARMED entry that confirms arming or None, whether ARM_REFUSED was logged) since
    ``base``. Armed = the newest of ARMED / DISARMED / WATCHDOG_DISARMED / RESET is ARMED."""
    armed: CheckerEntry | None = None
    refused = False
    for e in new_entries(entries, base):
        if e.code == CheckerEvent.ARMED:
            armed = e
        elif e.code in _NOT_ARMED:
            armed = None
        elif e.code == CheckerEvent.ARM_REFUSED:
            refused = True
    return armed, refused


def controller_faults(
    entries: tuple[CheckerEntry, ...], base: CheckerEntry | None
) -> tuple[CheckerEntry | None, CheckerEntry | None]:
    """(the first WATCHDOG_FIRED, the first self-disarm entry) logged after ``base``.

    Called only while the session keeps the controller armed, so every DISARMED,
    WATCHDOG_DISARMED or RESET after the confirmed ARMED is one it did not ask for."""
    fired: CheckerEntry | None = None
    disarmed: CheckerEntry | None = None
    for e in new_entries(entries, base):
        if e.code == CheckerEvent.WATCHDOG_FIRED and fired is None:
            fired = e
        elif e.code in _NOT_ARMED and disarmed is None:
            disarmed = e
    return fired, disarmed


def refusal_reasons(entries: tuple[CheckerEntry, ...], base: CheckerEntry | None) -> list[str]:
    """Betaflight's arming-disable flags that the relay logged (``shared.bf_arming``) since
    ``base``, by name, in the order logged, each once."""
    out: list[str] = []
    for e in new_entries(entries, base):
        name = bf_arming.flag_name(e.code)
        if name is not None and name not in out:
            out.append(name)
    return out


def refusal_message(refused: bool, answered: bool, reasons: Sequence[str] = ()) -> str:
    """The one line an operator reads when the controller did not arm."""
    limit = f"{ARM_CONFIRM_LIMIT_S:g} s"
    if refused and reasons:
        hints = "; ".join(f"{n}: {bf_arming.HINTS.get(n, 'see Betaflight docs')}" for n in reasons)
        flags = " ".join(reasons)
        return f"Betaflight refused to arm (ARM_REFUSED, arming disabled by {flags}): {hints}"
    if refused:
        return (
            "controller refused to arm (ARM_REFUSED); check `groundstation errors`: "
            "gyro calibration running, a module disabled, FAILSAFE set, power not at zero"
        )
    if not answered:
        return f"controller did not confirm arming: no answer to LIST_CHECKER within {limit}"
    return f"controller did not arm within {limit} (no ARMED in its checker log)"


def abort_power(last_power: float, hover: float | None) -> float:
    """The abort's FAILSAFE setpoint power: the ceiling of the controller's own descent.

    The last commanded power (PROTOCOL.md 7: the controller's hover hint), raised to
    ABORT_HOVER_MARGIN above the hover power the controller reported (ATTITUDE_CTRL
    measurement) when the pilot's last power was below it: a ceiling under hover
    would turn the controlled descent into a fall. Never above ABORT_MAX_POWER unless
    the pilot's own last power was.
    """
    if hover is None:
        return last_power
    floor = min(ABORT_MAX_POWER, hover * ABORT_HOVER_MARGIN)
    return max(last_power, floor)


def abort_setpoint(last: Setpoint, power: float) -> Setpoint:
    """The abort setpoint: level, same heading, ARM|FAILSAFE: the controller lands itself."""
    return failsafe_setpoint(last, power)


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
        self.vertical: tuple[float, float] | None = None
        """The controller's height (m) and vertical speed (m/s) estimate, last telemetry."""
        self.hover: float | None = None
        """The controller's hover power estimate, last telemetry."""
        self.airborne: bool | None = None
        """The controller's land detector, last telemetry (None: it reports none)."""
        self.no_land_detector = False
        """ATTITUDE_CTRL telemetry came without a land detector: a Betaflight controller,
        whose relay lands it (docs/BETAFLIGHT.md): a table that ends in the air is
        landed, not disarmed."""
        self.landing_reason: str | None = None
        """Set while the ABORT phase is the landing at the end of a table (not an abort)."""
        self.landed = False
        """The abort / landing ended with the controller's (or relay's) disarm on touchdown."""
        self._abort_power = 0.0
        self._abort_base: CheckerEntry | None = None
        self.quat: tuple[float, ...] | None = None
        self.motors: tuple[float, ...] | None = None
        self.streamer = Periodic(SETPOINT_PERIOD_S, self._setpoint_tick)
        self.poller = Periodic(SETPOINT_PERIOD_S, self._poll_tick, offset_s=SETPOINT_PERIOD_S / 2)
        self.house = Periodic(HOUSEKEEPING_PERIOD_S, self._house_tick, offset_s=0.25)
        self._start: float | None = None
        self.controller_armed = False
        """The controller logged ARMED for the current ARM request (reset by a disarm)."""
        self.error_message: str | None = None
        self.checker_newest: CheckerEntry | None = None
        self._arm_t: float | None = None
        """When the unconfirmed ARM request started (stream time), None = no check running."""
        self._arm_base: CheckerEntry | None = None
        self._arm_refused = False
        self._arm_answered = False
        self._arm_reasons: list[str] = []
        self._fault_base: CheckerEntry | None = None
        """Newest LIST_CHECKER entry already looked at for controller faults (while armed)."""
        self._serial_up = True
        self.abort_reason: str | None = None
        """Why the abort procedure started (for the operator's last line)."""
        self.on_notice: Callable[[str], None] | None = None
        """Where one-line notices for the operator go (the CLI prints them)."""
        self._holds_seen: int | None = None
        """The relay's hold count as last reported (v3), None before its first report."""
        self._failsafes_seen: int | None = None
        """The relay's failsafe count as last reported, None before its first report."""
        self.holds: list[float] = []
        """Durations (s) of the link holds ridden through in this flight."""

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
        elif self.phase == Phase.ABORT and self.landing_reason is not None:
            self.landing_reason = None  # the landing after the table becomes an abort
            self.result = "aborted"
            self.exit_code = EXIT_ABORTED
            self.abort_reason = reason
            self.flog.event("abort", reason)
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
        self.abort_reason = reason
        self.flog.event("abort", reason)
        if self.last_sp.power <= IDLE_POWER:
            self._start_disarm()  # on the ground: nothing to descend from
            return
        self.phase = Phase.ABORT
        self._abort_t = max(self._t, self._clock())
        self._abort_base = self.checker_newest
        self._abort_power = abort_power(self.last_sp.power, self.hover)

    def start_landing(self, reason: str) -> None:
        """The table ended with the vehicle perhaps in the air, on a controller whose
        relay lands it (Betaflight): the abort's procedure (level, descend, wait for the
        relay's touchdown disarm), the flight's result unchanged."""
        self.landing_reason = reason
        self.flog.event("landing", reason)
        self.phase = Phase.ABORT
        self._abort_t = max(self._t, self._clock())
        self._abort_base = self.checker_newest
        self._abort_power = abort_power(self.last_sp.power, self.hover)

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
            seq = self.client.send_heartbeat() if cmd.heartbeat else self.client.send_setpoint(sp)
        except Exception as exc:  # a socket error must not stop the stream
            log.warning("setpoint not sent: %s", exc)
            return
        fields = asdict(sp)
        del fields["mode"], fields["target"]
        if sp.vertical:  # a SETPOINT_V: its mode and target (power-mode records as in v2)
            fields.update(mode=sp.mode.name.lower(), target=sp.target)
        self.flog.write("setpoint", seq=seq, **fields, source=cmd.source, row=cmd.row)
        if sp.armed and not self.last_sp.armed:
            self.flog.event("arm_requested", cmd.source)
            if not self.controller_armed and self._arm_t is None:
                self._start_arm_check()
        elif not sp.armed:
            if self.last_sp.armed:
                self.flog.event("disarmed", cmd.source)
            self.controller_armed = False
            self._arm_t = None
        self.last_sp = sp
        self.last_cmd = cmd

    # ------------------------------------------------------------------ arming check

    def _start_arm_check(self) -> None:
        self._arm_t = self._t
        self._arm_base = self.checker_newest
        self._arm_refused = False
        self._arm_answered = False
        self._arm_reasons = []

    def _arm_timeout(self) -> None:
        """No ARMED within the bound: the pilot decides (table: end; joystick: disarm)."""
        msg = refusal_message(self._arm_refused, self._arm_answered, self._arm_reasons)
        self._arm_t = None
        self.flog.write("error", message=msg)
        self.flog.event("arm_failed", msg)
        self.pilot.arm_result(self, False, msg)

    def fail(self, message: str, exit_code: int = EXIT_ERROR) -> None:
        """End the flight as an error: disarm setpoints, ``message`` for the operator."""
        self.error_message = message
        self.result = "error"
        self.exit_code = exit_code
        if self.phase in (Phase.FLYING, Phase.ABORT):
            self._start_disarm()

    def _on_checker(self, msg: ListCheckerResponse) -> None:
        if msg.entries:
            self.checker_newest = msg.entries[-1]
        if self.phase == Phase.ABORT:
            down = [e for e in new_entries(msg.entries, self._abort_base) if e.code in _NOT_ARMED]
            if down:
                e = down[-1]
                self.flog.event(
                    "controller_disarmed", f"{CheckerEvent(e.code).name} at {e.time_ms} ms: landed"
                )
                self.landed = True
                self._start_disarm()
            return
        if self._arm_t is None:
            self._watch_controller(msg.entries)
            return
        self._arm_answered = True
        armed, refused = arm_state(msg.entries, self._arm_base)
        self._arm_refused = self._arm_refused or refused
        for name in refusal_reasons(msg.entries, self._arm_base):
            if name not in self._arm_reasons:
                self._arm_reasons.append(name)
        if armed is not None and self.last_sp.armed and self.phase == Phase.FLYING:
            self._arm_t = None
            self.controller_armed = True
            self._fault_base = armed
            self.flog.event("armed", f"controller confirmed (ARMED at {armed.time_ms} ms)")
            self.pilot.arm_result(self, True, "")

    def _watch_controller(self, entries: tuple[CheckerEntry, ...]) -> None:
        """Armed: did the controller run its own watchdog or disarm itself? (each once)"""
        if not (self.controller_armed and self.last_sp.armed) or self.phase == Phase.DONE:
            return
        fired, disarmed = controller_faults(entries, self._fault_base)
        for e in new_entries(entries, self._fault_base):
            if e.code in _DEGRADED:  # flown on, but said: the report names it
                name = CheckerEvent(e.code).name
                msg = f"controller fault {name} at {e.time_ms} ms ({_DEGRADED[e.code]})"
                log.warning("%s", msg)
                self.flog.event("controller_degraded", msg)
        if entries:
            self._fault_base = entries[-1]
        if disarmed is not None:
            what = CheckerEvent(disarmed.code).name
            msg = f"controller disarmed itself ({what} at {disarmed.time_ms} ms)"
            self.controller_armed = False
            self.flog.event("controller_disarmed", msg)
            self.pilot.controller_fault(self, True, msg)
        elif fired is not None:
            msg = f"controller watchdog fired (WATCHDOG_FIRED at {fired.time_ms} ms): it levelled"
            msg += " and descended by itself"
            self.flog.event("controller_failsafe", msg)
            self.pilot.controller_fault(self, False, msg)

    async def read_checker_baseline(self) -> None:
        """Read LIST_CHECKER once: its newest entry is the baseline of the first arming."""
        for _ in range(CHECKER_READ_RETRIES + 1):
            try:
                msg = await self.client.request(ListChecker(), CHECKER_TIMEOUT_S)
            except Exception as exc:
                log.debug("LIST_CHECKER: %s", exc)
                continue
            if isinstance(msg, ListCheckerResponse):
                self._on_checker(msg)
                return
        log.warning("no LIST_CHECKER answer before arming")

    def _refresh_checker(self) -> None:
        try:
            fut = self.client.submit(ListChecker(), CHECKER_TIMEOUT_S)
        except Exception as exc:
            log.warning("LIST_CHECKER not sent: %s", exc)
            return
        fut.add_done_callback(self._telemetry_done)

    def _relay_lands(self) -> bool:
        """At the end of a table: does the relay land the vehicle (Betaflight, armed, not
        at idle power) instead of the ground station disarming it where it is?"""
        return (
            self.no_land_detector
            and self.controller_armed
            and self.last_sp.armed
            and self.last_sp.power > IDLE_POWER
        )

    def _hold_at_zero(self, cmd: Command) -> Command:
        """An ARM setpoint before the controller confirmed arming: power 0, level."""
        sp = cmd.setpoint
        if not sp.armed or self.controller_armed or (sp.power == 0.0 and cmd.source == "arm"):
            return cmd
        return Command(Setpoint(0.0, 0.0, 0.0, sp.angle_z, sp.flags), "arm_wait", None)

    # ------------------------------------------------------------------ ticks

    def _setpoint_tick(self, k: int) -> bool:
        self._t = k * SETPOINT_PERIOD_S
        arm_t = self._arm_t
        if self.phase == Phase.FLYING and arm_t is not None and self._t - arm_t >= ARM_LIMIT:
            self._arm_timeout()
        if self.phase == Phase.FLYING:
            cmd = self.pilot.command(self._t)
            if cmd is None and self._relay_lands():
                self.start_landing("end of the table")
            elif cmd is None:
                self._start_disarm()
            else:
                cmd = self._hold_at_zero(cmd)
                row_changed = self.last_cmd is not None and cmd.row != self.last_cmd.row
                self._send(cmd)
                if row_changed and cmd.row is not None:
                    self.pilot.housekeeping(self, self._t)
        if self.phase == Phase.ABORT:
            assert self._abort_t is not None
            if self._t - self._abort_t >= self.failsafe_duration:
                self.flog.event("abort_timeout", f"no touchdown in {self.failsafe_duration:g} s")
                self._start_disarm()
            else:
                self._send(Command(abort_setpoint(self.last_sp, self._abort_power), "abort"))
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
        msgs: list[Message] = [
            RequestMeasurement(Module.IMU_HORIZON),
            RequestMeasurement(Module.ATTITUDE_CTRL),
            CurrOutput(Module.PWM_OUT),
        ]
        if (
            self._arm_t is not None
            or self.phase == Phase.ABORT
            or (self.controller_armed and k % FAULT_POLL_TICKS == 0)
        ):
            msgs.append(ListChecker())  # arming confirmed / faults / the abort's touchdown
        for msg in msgs:
            try:
                timeout = CHECKER_TIMEOUT_S if isinstance(msg, ListChecker) else TELEMETRY_TIMEOUT_S
                fut = self.client.submit(msg, timeout)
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
        if isinstance(msg, ListCheckerResponse):
            self._on_checker(msg)
        elif isinstance(msg, MeasurementResponse):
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
                self.no_land_detector = len(v) < 10
                if len(v) >= 10:  # height, vertical speed, hover power, airborne
                    self.vertical = (v[6], v[7])
                    self.hover = v[8]
                    self.airborne = v[9] >= 0.5
                    self.flog.write(
                        "vertical", height=v[6], vz=v[7], hover=v[8], airborne=v[9] >= 0.5
                    )
        elif isinstance(msg, CurrOutputResponse) and len(msg.values) >= 4:
            if not motors_in_range(msg.values[:4]):
                self.client.rejects[str(RejectKind.BAD_VALUE)] += 1  # never shown as measured
                return
            self.motors = msg.values[:4]
            self.flog.write("motors", m=list(msg.values[:4]))

    def _house_tick(self, k: int) -> bool:
        self._write_link()
        if self._arm_t is None and not self.last_sp.armed and self.phase == Phase.FLYING:
            self._refresh_checker()  # disarmed (a joystick pilot): keep the baseline recent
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
        rejects = self.client.rejects
        self.flog.write(
            "link",
            **snap,
            unauthenticated=rejects["envelope"],
            bad_value=rejects[str(RejectKind.BAD_VALUE)],
        )

    def _on_status(self, st: RelayStatus) -> None:
        rec = {**asdict(st), "state": st.state.name}
        hold = rec.pop("hold")  # v3: hold_count, hold_ms, hold_timeout_ms, flat
        self.flog.write("relay_status", **rec, **(hold or {}))
        if st.state == RelayState.LINKED:
            self._seen_linked = True
        fresh = st.failsafe_count > self._baseline_failsafes or self._seen_linked
        prev = self._last_state
        self._last_state = st.state
        fs_seen, self._failsafes_seen = self._failsafes_seen, st.failsafe_count
        # a FAILSAFE this station never saw as a state (it began and ended in a silence)
        unseen_fs = (
            fs_seen is not None
            and st.failsafe_count > fs_seen
            and st.state != RelayState.FAILSAFE
            and prev != RelayState.FAILSAFE
        )
        if not st.serial_up and self._serial_up and self.last_sp.armed:
            self._serial_up = False
            self.flog.event("serial_down", "relay: serial link to the controller down while armed")
        elif st.serial_up and not self._serial_up:
            self._serial_up = True
            self.flog.event("serial_back", "relay: serial link to the controller up again")
        self._watch_holds(st, prev, landed=unseen_fs)
        if unseen_fs:
            self.flog.event("failsafe", f"relay failsafe #{st.failsafe_count} (during a silence)")
        if st.state != prev and fresh:
            if st.state == RelayState.FAILSAFE:
                self.flog.event("failsafe", f"relay failsafe #{st.failsafe_count}")
            elif st.state == RelayState.LANDED:
                self.flog.event("landed", "relay landed the vehicle and disarmed it")
            elif st.state == RelayState.LINKED and prev in (RelayState.FAILSAFE, RelayState.LANDED):
                self.flog.event("control_back", "relay handed control back")
        self.pilot.relay_state(self, st, fresh)

    def _watch_holds(self, st: RelayStatus, prev: RelayState | None, landed: bool) -> None:
        """v3: the relay's holds, from its hold report: logged, and said once each is over
        (one shorter than the status period shows only as a higher count); ``landed``: the
        relay's failsafe count rose meanwhile, so the hold ended in stage 2, not resumed."""
        h = st.hold
        if h is None:
            return
        seen, self._holds_seen = self._holds_seen, h.hold_count
        if seen is None:
            return  # the first report: the baseline
        if st.state == RelayState.HOLD and (prev != RelayState.HOLD or h.hold_count > seen):
            self.flog.event("hold", f"relay hold #{h.hold_count}: level, holding height")
        ended = st.state == RelayState.LINKED and (prev == RelayState.HOLD or h.hold_count > seen)
        if ended:
            self.holds.append(h.hold_ms / 1000.0)
            how = "then the relay's FAILSAFE (it landed the vehicle)" if landed else "resumed"
            msg = f"link hold {h.hold_ms / 1000.0:.1f} s, {how}"
            self.flog.write(
                "hold", count=h.hold_count, hold_s=h.hold_ms / 1000.0, resumed=not landed
            )
            self.flog.event("hold_end", msg)
            if self.on_notice is not None:
                self.on_notice(msg)
        elif st.state == RelayState.FAILSAFE and prev == RelayState.HOLD:
            self.flog.write("hold", count=h.hold_count, hold_s=h.hold_ms / 1000.0, resumed=False)

    # ------------------------------------------------------------------ run

    def task_failed(self, name: str, exc: BaseException) -> None:
        """A task of the flight crashed: abort the safe way (level, land) and say why.

        The setpoint stream goes on: the abort's FAILSAFE setpoints make the controller
        land itself and disarm on touchdown (or the disarm follows at once on the ground).
        """
        why = f"the {name} task failed: {type(exc).__name__}: {exc}"
        log.error("%s", why, exc_info=exc)
        self.flog.write("error", message=why)
        if self.phase == Phase.FLYING:
            self.start_abort(why)
            if self.abort_reason is None:  # disarmed: a plain end, but not a clean one
                self.abort_reason = why
                self.result = "aborted"
                self.exit_code = EXIT_ABORTED

    async def _supervised(self, loop: Periodic, start: float, name: str) -> None:
        """Run one of the flight's helper loops; a crash aborts the flight (:meth:`task_failed`).

        The loop is then started again on its schedule (the abort needs the telemetry to
        see the touchdown), at most TASK_RESTARTS times; after that it stays down and the
        abort ends by the controller's own disarm and the failsafe-duration backstop.
        """
        for _ in range(TASK_RESTARTS + 1):
            try:
                await loop.run(start)
                return
            except Exception as exc:
                self.task_failed(name, exc)
        log.error("the %s task failed %d times: not restarted", name, TASK_RESTARTS + 1)

    async def run(self) -> int:
        """Fly until the pilot is done or the abort finished; returns the exit code.

        Structured: the telemetry poller and the housekeeping loop are tasks of one
        :class:`asyncio.TaskGroup` around the setpoint stream. A helper that crashes aborts
        the flight at once (:meth:`task_failed`); when the stream ends, they are cancelled,
        and nothing of the flight outlives this call. An exception of the stream itself
        propagates (its setpoints stop: the relay's watchdog lands the vehicle).
        """
        await self.read_checker_baseline()
        self.client.status_callbacks.append(self._on_status)
        loop = asyncio.get_running_loop()
        start = self._start = loop.time()
        try:
            async with asyncio.TaskGroup() as tg:
                helpers = [
                    tg.create_task(
                        self._supervised(self.poller, start, "telemetry"), name="telemetry"
                    ),
                    tg.create_task(
                        self._supervised(self.house, start, "housekeeping"), name="housekeeping"
                    ),
                ]
                try:
                    await self.streamer.run(start)
                finally:
                    for task in helpers:
                        task.cancel()
        except BaseExceptionGroup as group:
            raise group.exceptions[0] from None  # the stream's own error (helpers never raise)
        finally:
            await self.client.drain(TELEMETRY_TIMEOUT_S)  # the last answers, for the log
            self._write_link()
            self.client.status_callbacks.remove(self._on_status)
        return self.exit_code

    def end_record(self) -> dict[str, Any]:
        return self.flog.write("end", result=self.result, exit_code=self.exit_code)
