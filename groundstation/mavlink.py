"""The MAVLink 2 endpoint of a flight: QGroundControl, MAVProxy, pymavlink see the vehicle.

:class:`MavlinkEndpoint` is the asyncio wiring around the pure pieces:
:mod:`~groundstation.mavlink_udp` (the socket), :mod:`~groundstation.mavlink_translate`
(records -> MAVLink, MAVLink -> intents), :mod:`~groundstation.mavlink_params` (names)
and :mod:`~groundstation.mavlink_pilot` (MANUAL_CONTROL flying). It is the flight log's
publisher (it forwards every record to the dashboard behind it), so every record the
log and the dashboard get is what the GCS gets: telemetry, and every event as STATUSTEXT.

Who has control (one source at a time; docs/OPERATOR.md "With QGroundControl or MAVProxy"):

* ``groundstation mavlink URL``: the GCS flies (MANUAL_CONTROL, ARM/DISARM commands);
* ``fly TABLE --mavlink URL``: the table flies; the GCS has telemetry, parameters (read;
  set only while disarmed) and DISARM (it ends the table: disarmed at once); ARM is denied;
* ``joystick --mavlink URL``: the gamepad (or keyboard) flies; the GCS has the same, and
  its DISARM disarms the pilot too (arm again on the gamepad); MANUAL_CONTROL is ignored.

DISARM is done at once, always (the session's kill: one disarm setpoint now, then the
pilot's); ARM goes through the pilot's rules and the controller's confirmation:
COMMAND_ACK IN_PROGRESS at once, then ACCEPTED when the controller logged ARMED, or
DENIED with the reason (a STATUSTEXT: power not at zero, calibration, FAILSAFE,
Betaflight's arming-disable flags). Parameters go through :mod:`groundstation.admin`
(the code of ``groundstation param set``: type, range, read back), never while armed.
Any other command is answered UNSUPPORTED; a mission list is answered empty.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Coroutine, Mapping
from typing import Any

from groundstation import admin
from groundstation.client import ControllerError, LinkError, RequestTimeout
from groundstation.flight import EXIT_ABORTED, FlightSession, Phase
from groundstation.flightlog import Publisher
from groundstation.joystick import StickPilot
from groundstation.mavlink_params import MavParam, ParamTable
from groundstation.mavlink_pilot import MavlinkPilot
from groundstation.mavlink_translate import (
    HEARTBEAT_PERIOD_S,
    MAV_CMD_COMPONENT_ARM_DISARM,
    NOTICE,
    WARNING,
    Arm,
    Disarm,
    Intent,
    MavCodec,
    MissionList,
    ParamList,
    ParamRead,
    ParamSet,
    Source,
    Sticks,
    Translator,
    Unsupported,
)
from groundstation.mavlink_udp import MavlinkUdp, MavlinkUrl
from shared.schedule import Periodic

log = logging.getLogger(__name__)

_PARAM_ERRORS = (admin.AdminError, ControllerError, RequestTimeout, LinkError)


def disarm_now(session: FlightSession, reason: str) -> None:
    """Disarm at once, whoever flies: the pilot is disarmed and one disarm goes out now.

    A stick pilot (MAVLink, gamepad, keyboard) may arm again; a table ends (aborted)."""
    pilot = session.pilot
    sticks = getattr(pilot, "sticks", None)
    if isinstance(pilot, MavlinkPilot):
        pilot.disarm()
    elif isinstance(sticks, StickPilot):
        sticks.relay_landed()  # disarmed here too: the pilot arms again the normal way
    elif session.phase in (Phase.FLYING, Phase.ABORT):
        session.start_abort(reason)
        if session.phase == Phase.ABORT:
            session.interrupt(reason)  # the second Ctrl-C: no descent, disarm now
        session.result, session.exit_code = "aborted", EXIT_ABORTED
        session.abort_reason = session.abort_reason or reason
    session.kill(reason)


class MavlinkEndpoint:
    """A MAVLink system (``sysid``, component 1) for one flight, on ``url``."""

    def __init__(self, url: MavlinkUrl, sysid: int, also: Publisher | None = None) -> None:
        self.url = url
        self.sysid = sysid
        self.also = also
        self.codec = MavCodec(sysid)
        loop = asyncio.get_running_loop()
        self.tr = Translator(sysid, loop.time)
        self.udp = MavlinkUdp(url, self._on_datagram)
        self.session: FlightSession | None = None
        self.table: ParamTable | None = None
        self._param_lock = asyncio.Lock()
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._arm_pending: Source | None = None
        self._told: set[Source] = set()
        """GCSs told who has control (at their first HEARTBEAT)."""
        self._told_sticks: set[Source] = set()
        self.received = 0

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MavlinkEndpoint:
        """Open the socket; the endpoint's tasks (heartbeat, parameter requests) belong to
        its own task group from here until the end of the ``async with``."""
        await self.udp.open()
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        for t in list(self._tasks):
            t.cancel()  # the heartbeat never ends by itself
        try:
            if self._tg is not None:
                await self._tg.__aexit__(*exc)
        finally:
            self._tg = None
            self.udp.close()

    def attach(self, session: FlightSession) -> None:
        """Bridge ``session`` from now on: heartbeat, commands, parameters."""
        self.session = session
        self.tr.boot()
        if isinstance(session.pilot, MavlinkPilot):
            session.pilot.session = session
            session.pilot.on_arm_result = self._arm_done
        self._spawn(Periodic(HEARTBEAT_PERIOD_S, self._heartbeat).run(), "mavlink-heartbeat")
        self._say(NOTICE, f"quadlink: {self.control_line()}")

    def control_line(self) -> str:
        """Who flies, in one line (stderr at the start, STATUSTEXT to every new GCS)."""
        pilot = self.session.pilot if self.session is not None else None
        if isinstance(pilot, MavlinkPilot):
            return "the GCS flies (MANUAL_CONTROL; ARM/DISARM commands)"
        who = "the table" if getattr(pilot, "mode", "") == "table" else "the ground station's pilot"
        return f"{who} flies; MAVLink has telemetry, parameters and DISARM"

    def exposure_warning(self) -> str | None:
        """MAVLink here is not authenticated: a ``udpin`` socket on more than loopback
        takes commands from anybody who can reach it (``udpout`` is a connected socket:
        the kernel drops datagrams from any other address than the GCS's)."""
        if self.url.mode != "udpin" or self.url.addr.host in ("127.0.0.1", "localhost", "::1"):
            return None
        what = "fly and disarm" if isinstance(self._pilot(), MavlinkPilot) else "disarm"
        return (
            f"warning: MAVLink is not authenticated: anyone who can send UDP to {self.url} "
            f"can {what} the vehicle; bind 127.0.0.1, use a VPN, or udpout to the GCS"
        )

    def _pilot(self) -> object:
        return self.session.pilot if self.session is not None else None

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        """A child of the endpoint's task group; its failure is logged, never the flight's:
        a GCS that cannot be served must not stop a table or the log."""
        if self._tg is None:
            coro.close()
            return
        task = self._tg.create_task(self._guarded(coro, name), name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    @staticmethod
    async def _guarded(coro: Coroutine[Any, Any, None], name: str) -> None:
        try:
            await coro
        except Exception:
            log.exception("MAVLink task %s failed", name)

    # ------------------------------------------------------------------ out

    def _send(self, msgs: list[Any]) -> None:
        for m in msgs:
            self.udp.send(self.codec.encode(m))

    def _say(self, severity: int, text: str) -> None:
        self._send(self.tr.statustext(severity, text))

    def publish(self, record: Mapping[str, Any]) -> None:
        """The flight log's publisher: MAVLink out, then the dashboard (if any)."""
        try:
            self._send(self.tr.on_record(record))
        except Exception:  # telemetry to a GCS must never stop the flight log
            log.exception("MAVLink: record %s not translated", record.get("type"))
        if self.also is not None:
            self.also.publish(record)

    def _heartbeat(self, _k: int) -> bool:
        self._send(self.tr.heartbeat())
        return True

    # ------------------------------------------------------------------ in

    def _on_datagram(self, data: bytes) -> None:
        for msg in self.codec.decode(data):
            self.received += 1
            src = Source(msg.get_srcSystem(), msg.get_srcComponent())
            if src not in self._told and msg.get_type() == "HEARTBEAT":
                self._told.add(src)
                self._say(NOTICE, f"quadlink: {self.control_line()}")
            intent = self.tr.incoming(msg)
            if intent is not None:
                self._handle(intent)

    def _event(self, name: str, detail: str) -> None:
        if self.session is not None:
            self.session.flog.event(name, detail)
        else:
            self._send(self.tr.event_text(name, detail))

    def _ack(self, result: int, to: Source, command: int = MAV_CMD_COMPONENT_ARM_DISARM) -> None:
        self._send([self.tr.command_ack(command, result, to)])

    def _handle(self, it: Intent) -> None:
        m = self.tr.m
        session = self.session
        pilot = session.pilot if session is not None else None
        if isinstance(it, Sticks):
            if isinstance(pilot, MavlinkPilot):
                pilot.manual_control(it.source, it.x, it.y, it.z, it.r)
            elif it.source not in self._told_sticks:
                self._told_sticks.add(it.source)
                self._event("mavlink_ignored", f"MANUAL_CONTROL ignored: {self.control_line()}")
        elif isinstance(it, Disarm):
            if session is None:
                self._ack(m.MAV_RESULT_TEMPORARILY_REJECTED, it.source)
                return
            if self._arm_pending is not None:
                self._ack(m.MAV_RESULT_CANCELLED, self._arm_pending)
                self._arm_pending = None
            disarm_now(session, f"MAVLink DISARM from system {it.source.system}")
            self._ack(m.MAV_RESULT_ACCEPTED, it.source)
        elif isinstance(it, Arm):
            self._arm(it, pilot)
        elif isinstance(it, Unsupported):
            self._ack(m.MAV_RESULT_UNSUPPORTED, it.source, it.command)
        elif isinstance(it, MissionList):
            self._send([self.tr.mission_count(it.source, it.mission_type)])
        elif session is None:
            log.debug("MAVLink: %s before the session started", type(it).__name__)
        elif isinstance(it, ParamList):
            self._spawn(self._param_list(), "mavlink-param-list")
        elif isinstance(it, ParamRead):
            self._spawn(self._param_read(it), "mavlink-param-read")
        elif isinstance(it, ParamSet):
            self._spawn(self._param_set(it), "mavlink-param-set")

    def _arm(self, it: Arm, pilot: object) -> None:
        m = self.tr.m
        if not isinstance(pilot, MavlinkPilot):
            self._ack(m.MAV_RESULT_DENIED, it.source)
            self._event("mavlink_arm_refused", f"ARM refused: {self.control_line()}")
            return
        result, why = pilot.arm()
        if it.forced and result != "denied":
            self._event("mavlink_arm", "forced ARM: no check is skipped here")
        if result == "accepted":
            self._ack(m.MAV_RESULT_ACCEPTED, it.source)
        elif result == "in_progress":
            self._arm_pending = it.source
            self._ack(m.MAV_RESULT_IN_PROGRESS, it.source)
        else:
            self._ack(m.MAV_RESULT_DENIED, it.source)
            self._event("mavlink_arm_refused", f"ARM refused: {why}")

    def _arm_done(self, confirmed: bool, message: str) -> None:
        """The controller confirmed arming, or did not (the session's arm check)."""
        to, self._arm_pending = self._arm_pending, None
        if to is not None:
            m = self.tr.m
            self._ack(m.MAV_RESULT_ACCEPTED if confirmed else m.MAV_RESULT_DENIED, to)

    # ------------------------------------------------------------------ parameters

    async def _read_table(self) -> ParamTable:
        assert self.session is not None
        client = self.session.client
        mods = []
        for r in await admin.modules(client):
            try:
                params = await admin.list_params(client, r.module)
            except ControllerError as exc:
                log.info("MAVLink: no parameters of %s (%s)", r.name, exc)
                continue
            if params:
                mods.append((r.module, r.name, params))
        self.table = ParamTable(mods)
        return self.table

    async def _fresh(self, row: MavParam) -> MavParam:
        """``row`` re-read from the controller (its module's LIST_PARAM)."""
        assert self.session is not None and self.table is not None
        p = await admin.get_param(self.session.client, row.module_id, row.info.name)
        return self.table.updated(row, p)

    def _value(self, row: MavParam) -> None:
        assert self.table is not None
        self._send([self.tr.param_value(row, len(self.table))])

    async def _param_list(self) -> None:
        async with self._param_lock:
            try:
                table = await self._read_table()
            except _PARAM_ERRORS as exc:
                self._say(WARNING, f"parameters not read: {exc}")
                return
        for row in list(table.rows):
            self._value(row)

    async def _row(self, name: str, index: int) -> MavParam | None:
        table = self.table or await self._read_table()
        row = table.by_name(name) if name else table.by_index(index)
        if row is None:
            self._say(WARNING, f"unknown parameter {name or f'#{index}'}")
        return row

    async def _param_read(self, it: ParamRead) -> None:
        async with self._param_lock:
            try:
                row = await self._row(it.name, it.index)
                if row is not None:
                    self._value(await self._fresh(row))
            except _PARAM_ERRORS as exc:
                self._say(WARNING, f"{it.name or it.index}: not read: {exc}")

    async def _param_set(self, it: ParamSet) -> None:
        session = self.session
        assert session is not None
        async with self._param_lock:
            try:
                row = await self._row(it.name, -1)
                if row is None:
                    return
                if session.last_sp.armed:
                    self._say(
                        WARNING,
                        f"{row.name} not set: disarm first (parameters change on the ground only)",
                    )
                    self._value(row)
                    return
                try:
                    old, new = await admin.set_param(
                        session.client, row.module_id, row.info.name, repr(it.value)
                    )
                except (admin.AdminError, ControllerError) as exc:
                    self._say(WARNING, f"{row.name} not set: {exc}")
                    self._value(await self._fresh(row))
                    return
                row = self.table.updated(row, new) if self.table is not None else row
                self._event(
                    "mavlink_param_set",
                    f"{row.module}.{new.name} ({row.name}): {old.value:g} -> {new.value:g}",
                )
                self._value(row)
            except _PARAM_ERRORS as exc:
                self._say(WARNING, f"{it.name}: not set: {exc}")
