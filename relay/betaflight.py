"""The Betaflight backend: quadlink frames in, MSP out (docs/BETAFLIGHT.md).

The relay's network side hands this backend the same frames it would write to a
quadlink controller (:meth:`BetaflightBackend.send`); the answers come back
through ``on_frames`` as quadlink response frames, so the daemon, the watchdog
and the ground station do not know which controller flies.

The parts, each testable on its own::

    relay/arm_switch.py   the arming state machine (pure, clock injected)
    relay/rc_map.py       setpoint -> RC channels (pure)
    shared/msp.py         MSP framing, command ids, reply parsers (pure)
    shared/msp_client.py  request/reply pairing over any byte link
    this module           the wiring: a SerialLink (device or socket:// URL) and, under
                          one asyncio.TaskGroup, the link, the RC loop and the poll loop;
                          the quadlink requests answered through a handler table

Tasks (owned by :meth:`BetaflightBackend.run`'s TaskGroup)::

    bf-link  SerialLink with an MspDecoder (reconnects)
    bf-rc    MSP_SET_RAW_RC at RC_RATE_HZ on an absolute schedule (shared.schedule.Periodic)
    bf-poll  identify once per connection (API version, variant, boxes, rates, switches),
             then one MSP_MULTIPLE_MSP per 1 / POLL_RATE_HZ (POLL_CMDS); each answer is
             kept with its time (:class:`Telemetry`), requests are answered from it
    bf-request-*  a parameter list/set answered over MSP (an error is answered, logged)

A task that crashes ends :meth:`run` (the error names the task): the RC stream stops,
so Betaflight's own RX-loss failsafe levels and lands the vehicle, as when the relay
dies (docs/BETAFLIGHT.md "5. The failsafe layers"); nothing is disarmed in the air.

The setpoint path (for the abort and HOLD work built on it): :meth:`BetaflightBackend.send`
-> :meth:`on_setpoint` (the arm switch decides; a disarm or the level frame goes out at
once) -> every RC tick :meth:`current_channels` -> ``rc_map.channels`` (flying with
trusted rates), ``rc_map.level_channels`` (flying without: level at
min(power, failsafe_power)) or the safe frame (not armed).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any

from relay.arm_switch import ArmPhase, ArmSwitch, Report
from relay.rc_map import (
    YAW_MIN_POWER,
    bf_heading,
    channels,
    heading_rate,
    level_channels,
    rates_problem,
)
from relay.serial_link import SerialLink
from shared.bf_arming import NO_BARO_CODE
from shared.bf_descent import BfVertical, Landing, Sample, descent_problem
from shared.checker import Checker, Event
from shared.defaults import BETAFLIGHT_LANDING_TIME_S
from shared.frame import Frame, FrameError, decode_frame
from shared.ids import Cmd, Module, ParamType, Status
from shared.messages import (
    Ack,
    CheckerEntry,
    CurrOutput,
    CurrOutputResponse,
    DisableDevice,
    EnableDevice,
    ErrorResponse,
    ListActive,
    ListActiveResponse,
    ListChecker,
    ListCheckerResponse,
    ListParam,
    ListParamResponse,
    ListSupported,
    ListSupportedResponse,
    MeasurementResponse,
    Message,
    ModuleInfo,
    Output,
    ParamInfo,
    RequestMeasurement,
    Reset,
    SetConfig,
    Setpoint,
    from_frame,
    to_frame,
)
from shared.msp import (
    BOX_ARM,
    BOX_FAILSAFE,
    Analog,
    Attitude,
    MspCmd,
    MspDecoder,
    MspDirection,
    MspFailure,
    MspFrame,
    MspPayloadError,
    Rates,
    Reject,
    encode_multiple,
    encode_rc,
    euler_to_quat,
    parse_acc,
    parse_altitude,
    parse_analog,
    parse_attitude,
    parse_gyro_dps,
    parse_multiple,
    parse_rates,
    parse_status_ex,
    parse_u16s,
    switches_problem,
)
from shared.msp_client import MspClient, MspError
from shared.schedule import Periodic

log = logging.getLogger("relay.betaflight")

RC_RATE_HZ = 50.0
RC_PERIOD_S = 1.0 / RC_RATE_HZ
POLL_RATE_HZ = 10.0
"""Telemetry polls per second: one MSP_MULTIPLE_MSP each (at most: a slow reply delays
the next), so the poller never has more than one request in flight."""
POLL_CMDS = (
    MspCmd.ATTITUDE,
    MspCmd.STATUS_EX,
    MspCmd.MOTOR,
    MspCmd.ANALOG,
    MspCmd.RAW_IMU,
    MspCmd.ALTITUDE,
)
"""What each poll asks for, in one MSP_MULTIPLE_MSP (Betaflight answers them in one
reply of about 90 bytes): the attitude for the heading loop, STATUS_EX for arming,
RAW_IMU and ALTITUDE for the landing (hover learner, descent, touchdown:
``shared.bf_descent``), the rest for telemetry. Betaflight handles one MSP command
per run of its serial task (this SITL: about 45 a second), so every command a poll does
not take is left to the RC stream (docs/BETAFLIGHT.md "3. Run the relay")."""
RC_ACK_TIMEOUT_S = 0.1
"""An RC frame not acknowledged within this is given up (the next tick may send again)."""
ACKS_LOST_S = 0.5
"""No RC acknowledgement for this long while the controller sends bytes: its replies
cannot pace the stream (garbled, refused), RC goes on the 50 Hz clock alone."""
FC_SILENT_S = 0.5
"""No valid MSP reply for this long (link up): the controller is not answering, a fault
(WARNING, LIST_CHECKER FC_NOT_ANSWERING, /healthz status ``fc_not_answering``)."""
SILENT_PROBE_S = 1.0
"""While the controller sends nothing at all, the poller asks at most this often (a
stalled reader would fly every queued command after the stall)."""
IDENTIFY_RETRY_S = 1.0
STALE_S = 0.5
"""A polled value older than this is not used or answered (heading loop off,
MODULE_DISABLED to the ground station, ``fc_armed`` unknown)."""
MIN_API = (1, 45)
"""MSP API of Betaflight 4.4, the oldest this backend (and ``relay fc-setup``) accepts."""
PID_AXES = ("roll", "pitch", "yaw", "level")


@dataclass(frozen=True, slots=True)
class BfParam:
    """One Betaflight setting offered as an ATTITUDE_CTRL parameter (i32, raw units)."""

    name: str
    get: MspCmd
    set: MspCmd
    offset: int
    lo: int
    hi: int
    doc: str


def _pid_params() -> list[BfParam]:
    out = []
    for i, axis in enumerate(PID_AXES):
        for j, term in enumerate("pid"):
            if axis == "level" and term != "p":
                continue
            name = f"{axis}_{term}" if axis != "level" else "angle_strength"
            doc = f"{axis} {term.upper()} gain" if axis != "level" else "ANGLE mode strength"
            out.append(BfParam(name, MspCmd.PID, MspCmd.SET_PID, 3 * i + j, 0, 250, doc))
    return out


BF_PARAMS: tuple[BfParam, ...] = (
    *_pid_params(),
    BfParam(
        "angle_limit",
        MspCmd.PID_ADVANCED,
        MspCmd.SET_PID_ADVANCED,
        17,
        10,
        80,
        "ANGLE mode tilt at full stick (deg)",
    ),
    BfParam("roll_rc_rate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 0, 1, 255, "x10 deg/s centre"),
    BfParam(
        "pitch_rc_rate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 12, 1, 255, "x10 deg/s centre"
    ),
    BfParam("yaw_rc_rate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 11, 1, 255, "x10 deg/s centre"),
    BfParam("roll_srate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 2, 0, 255, "x10 deg/s max"),
    BfParam("pitch_srate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 3, 0, 255, "x10 deg/s max"),
    BfParam("yaw_srate", MspCmd.RC_TUNING, MspCmd.SET_RC_TUNING, 4, 0, 255, "x10 deg/s max"),
)
"""ATTITUDE_CTRL parameters on Betaflight, in id order (docs/BETAFLIGHT.md "Parameters")."""

CONNECTION_PARAMS = ("failsafe_power", "failsafe_duration")
"""CONNECTION parameters: the relay's own failsafe settings (read-only over the link)."""

MODULES = (
    ModuleInfo(int(Module.IMU_HORIZON), "IMU_HORIZON"),
    ModuleInfo(int(Module.ATTITUDE_CTRL), "ATTITUDE_CTRL"),
    ModuleInfo(int(Module.PWM_OUT), "PWM_OUT"),
    ModuleInfo(int(Module.CONNECTION), "CONNECTION"),
)


KNOWN_MODULES = frozenset(m.module for m in MODULES)


@dataclass(slots=True)
class Telemetry:
    """The poll's answers, each with the time it came (so nothing is a cache that never
    expires: :meth:`fresh` is None past STALE_S)."""

    attitude: Attitude | None = None
    attitude_t: float = -math.inf
    gyro_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_t: float = -math.inf
    acc: tuple[int, int, int] = (0, 0, 0)
    altitude_m: float | None = None
    altitude_t: float = -math.inf
    has_baro: bool | None = None
    """MSP_STATUS_EX's sensors: a barometer (None: not known yet)."""
    motors: tuple[int, ...] = ()
    motors_t: float = -math.inf
    analog: Analog | None = None
    analog_t: float = -math.inf

    def clear(self) -> None:
        self.attitude, self.motors, self.analog = None, (), None
        self.altitude_m = None
        self.attitude_t = self.gyro_t = self.motors_t = self.analog_t = -math.inf
        self.altitude_t = -math.inf

    @staticmethod
    def fresh(t: float, now: float) -> bool:
        return now - t <= STALE_S

    def ages(self, now: float) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for name, t in (
            ("attitude", self.attitude_t),
            ("motors", self.motors_t),
            ("analog", self.analog_t),
        ):
            out[name] = round(now - t, 3) if math.isfinite(t) else None
        return out


class _CountingDecoder(MspDecoder):
    """The MSP decoder, counting every byte the controller sent (garbage too): "silent"
    means no byte at all, not only no valid frame."""

    def __init__(self) -> None:
        super().__init__()
        self.bytes_in = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[MspFrame]:
        self.bytes_in += len(data)
        return super().feed(data)


class BetaflightBackend:
    """Drives an unmodified Betaflight flight controller over MSP (see the module doc).

    ``clock`` is the one clock of the backend (``time.monotonic``, the event loop's)."""

    def __init__(
        self,
        path: str,
        baud: int,
        *,
        failsafe_power: float,
        failsafe_duration: float,
        on_frames: Callable[[list[Frame]], None],
        on_state: Callable[[bool], None],
        on_written: Callable[[float | None], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.failsafe_power = failsafe_power
        self.failsafe_duration = failsafe_duration
        self._on_frames = on_frames
        self._on_state = on_state
        self._on_written = on_written
        self.clock = clock
        self.decoder = _CountingDecoder()
        self.link = SerialLink(
            path,
            baud,
            on_frames=self._on_msp,
            on_state=self._link_state,
            on_written=lambda _t: None,
            decoder=self.decoder,
        )
        self.dropped = self.link.dropped
        self.client = MspClient(self.link.send)
        self.checker = Checker()
        self.t0 = clock()
        self.arm = ArmSwitch(self.t0)
        self.telemetry = Telemetry()
        self._sp_t_in: float | None = None
        self.rates: Rates | None = None
        self.rates_problem: str | None = "settings not read yet"
        self.unsafe_settings: str | None = None
        """Set when the controller came back armed with settings the relay cannot fly:
        then it flies level at min(power, failsafe_power) until disarmed."""
        self.api: tuple[int, int] | None = None
        self.variant = ""
        self.version = ""
        self.arm_bit: int | None = None
        self.failsafe_bit: int | None = None
        self.rc_frames = 0
        self.rc_acks = 0
        self._rc_sent_at: float | None = None
        self._rc_sent_rx = 0
        self._last_ack_t = -math.inf
        self._last_reply_t = -math.inf
        self._last_rx_t = -math.inf
        self._last_rx_bytes = 0
        self._up_t = -math.inf
        self.answering = True
        """False while the controller gives no valid reply (see FC_SILENT_S)."""
        self.not_answering_total = 0
        self._last_probe_t = -math.inf
        self.rc_last: tuple[int, ...] = ()
        self.vertical = BfVertical()
        """Hover learner, descent and touchdown (shared.bf_descent), fed by the polls."""
        self.landed = False
        """The relay landed and disarmed the vehicle: ARM setpoints are ignored until one
        with ARM clear (the ground station's end of the abort) comes."""
        self._blind_since: float | None = None
        """When the current FAILSAFE without a fresh altitude began (None: not in one)."""
        self._settings_blocker: str | None = "settings not read yet"
        self.stats: Counter[str] = Counter()
        self._tg: asyncio.TaskGroup | None = None
        self._conn = asyncio.Event()
        self._conn_id = 0

    # ------------------------------------------------------------ backend interface

    @property
    def up(self) -> bool:
        return self.link.up

    @property
    def opens(self) -> int:
        return self.link.opens

    @property
    def phase(self) -> ArmPhase:
        return self.arm.phase

    async def run(self) -> None:
        """Run the link, the RC stream and the poller until cancelled (module doc)."""
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                tg.create_task(self._guard("bf-link", self.link.run()), name="bf-link")
                tg.create_task(self._guard("bf-rc", self._rc_loop()), name="bf-rc")
                tg.create_task(self._guard("bf-poll", self._poll_loop()), name="bf-poll")
        finally:
            self._tg = None

    async def _guard(self, name: str, coro: Coroutine[Any, Any, None]) -> None:
        """Say which task crashed and why, then let the TaskGroup end the backend."""
        try:
            await coro
        except Exception:
            log.critical(
                "Betaflight backend task %s crashed: RC stops, Betaflight's own failsafe"
                " levels and lands the vehicle",
                name,
                exc_info=True,
            )
            raise

    def close(self) -> None:
        self.link.close()

    def send(self, data: bytes, *, setpoint: bool = False, t_in: float | None = None) -> bool:
        """A frame the relay forwards to the controller (already verified by the relay)."""
        try:
            frame = decode_frame(data)
            msg = from_frame(frame)
        except FrameError as exc:
            log.warning("not a quadlink frame for the controller: %s", exc)
            return False
        if isinstance(msg, Setpoint):
            if msg.vertical:
                # Betaflight here holds no height (docs/BETAFLIGHT.md "Vertical modes"): a
                # climb/height setpoint is dropped, never turned into a throttle
                self.dropped["vertical_setpoint"] += 1
                self.checker.log(self.clock() - self.t0, Module.CONNECTION, Event.BAD_REQUEST)
                log.warning("climb/height setpoint dropped: Betaflight cannot hold height")
                return False
            self.on_setpoint(msg, t_in)
            return self.link.up
        if not self.link.up:
            self.dropped["serial_down"] += 1
            return False
        self._on_written(t_in)
        reply = self._answer(frame, msg)
        if reply is not None:
            self._reply(frame, reply)
        return True

    def health(self) -> dict[str, object]:
        now = self.clock()
        rep = self.arm.fresh_report(now, STALE_S)
        out: dict[str, object] = {
            "fc": "betaflight",
            "fc_version": f"{self.variant} {self.version}".strip(),
            "fc_api": ".".join(map(str, self.api)) if self.api else None,
            "fc_armed": self.arm.fc_armed if rep is not None else None,
            "fc_answering": self.answering,
            "fc_reply_age_s": round(now - self._last_reply_t, 3)
            if math.isfinite(self._last_reply_t)
            else None,
            "fc_not_answering_total": self.not_answering_total,
            "telemetry_age_s": self.telemetry.ages(now),
            "arm_phase": self.arm.phase.value,
            "arming_disabled": rep.flag_names() if rep is not None else None,
            "rates_problem": self.rates_problem,
            "unsafe_settings": self.unsafe_settings,
            "last_arm_refusal": self.arm.last_refusal or None,
            "rc_frames": self.rc_frames,
            "rc_acks": self.rc_acks,
            "rc_ticks_unacked": self.stats["rc_ticks_unacked"],
            "rc_held_silent": self.stats["rc_held_silent"],
            "poll_errors": self.stats["poll_errors"],
            "bad_replies": self.stats["bad_replies"],
        }
        if self.link.up and not self.answering:
            out["status"] = "fc_not_answering"
        return out

    # ------------------------------------------------------------ setpoints -> RC

    def on_setpoint(self, sp: Setpoint, t_in: float | None = None) -> None:
        """A setpoint for the controller. A disarm goes out at once, whatever is in
        flight. So does the relay's FAILSAFE (level) frame, once on entering it: it never
        waits for the next tick or for the acknowledgement of a frame in flight (at most
        one frame more in Betaflight's queue; fc-setup's feedforward_transition keeps
        Betaflight's feedforward out of that step to centred sticks; docs/BETAFLIGHT.md)."""
        now = self.clock()
        was = self.arm.phase
        self._sp_t_in = t_in
        if self.landed:
            if sp.armed:
                return  # landed and disarmed by the relay: no re-arm without a disarm first
            self.landed = False
        if not sp.failsafe and self.vertical.landing is not None:
            self.vertical.end_landing()  # the ground station has control again
            log.warning("landing ended: the ground station has control again")
        urgent = self.arm.setpoint(sp, now)
        if self.arm.phase == ArmPhase.DISARMED and was != ArmPhase.DISARMED:
            self.unsafe_settings = None  # disarmed: the next arm checks the settings again
        self._drain_events()
        if urgent:
            self._send_rc(now, urgent=True)

    def current_channels(self, now: float) -> tuple[int, ...]:
        """The RC frame for this tick (module doc: "The setpoint path")."""
        sp = self.arm.sp
        switch = self.arm.switch_high
        if not self.arm.flying or sp is None:
            return channels(
                power=0.0,
                angle_x=0.0,
                angle_y=0.0,
                yaw_rate_dps=None,
                arm_switch=switch,
                rates=None,
            )
        power, ax, ay = sp.power, sp.angle_x, sp.angle_y
        if sp.failsafe and (landing := self._landing(now, sp.power)) is not None:
            # the relay lands it: level, a controlled descent, a disarm on touchdown
            # (shared.bf_descent; docs/BETAFLIGHT.md "Abort, link loss and the end of a table")
            return level_channels(power=landing.throttle, arm_switch=switch)
        if sp.failsafe or self.rates is None or self.unsafe_settings is not None:
            # PROTOCOL.md s. 7: the relay applies min(last power, failsafe_power); so it
            # does without rates it can trust, or without a fresh altitude: centred
            # sticks are level whatever the rates curve
            return level_channels(power=min(power, self.failsafe_power), arm_switch=switch)
        yaw: float | None = None
        att = self.telemetry.attitude
        if (
            power >= YAW_MIN_POWER
            and att is not None
            and Telemetry.fresh(self.telemetry.attitude_t, now)
        ):
            yaw = heading_rate(bf_heading(sp.angle_z), att.yaw_deg)
        return channels(
            power=power,
            angle_x=ax,
            angle_y=ay,
            yaw_rate_dps=yaw,
            arm_switch=switch,
            rates=self.rates,
        )

    def _landing(self, now: float, last_power: float) -> Landing | None:
        """The relay's landing (started on the first FAILSAFE frame), or None without a
        fresh altitude (then the fixed failsafe power, as before; a landing whose
        altitude goes stale falls back to it until the altitude comes back)."""
        v = self.vertical
        tel = self.telemetry
        if tel.altitude_m is None or not Telemetry.fresh(tel.altitude_t, now):
            return None
        if v.landing is not None:
            return v.landing
        landing = v.start_landing(now, last_power)
        log.warning(
            "FAILSAFE: landing at %.1f m/s from %.1f m (hover throttle %.3f, %s)",
            v.cfg.descent_rate_mps,
            tel.altitude_m,
            landing.controller.hover,
            "learned" if v.learner.hover is not None else "the last throttle: nothing learned",
        )
        return landing

    def _rc_hold(self, now: float) -> str | None:
        """Why this tick sends no RC frame (None: it sends). Paced by the controller's
        acknowledgements: while the previous frame is unacknowledged (up to
        RC_ACK_TIMEOUT_S) a tick is skipped, so a controller slower than 50 commands/s
        never gets a backlog. A controller that sends bytes but no acknowledgement
        (garbled or refused replies) does not slow the stream (50 Hz on the clock); one
        that sends nothing at all gets nothing more after the frame in flight: a stalled
        reader would fly every queued frame after the stall."""
        sent = self._rc_sent_at
        if sent is None:
            return None
        talked = self.decoder.bytes_in > self._rc_sent_rx
        if now - sent < RC_ACK_TIMEOUT_S:
            if now - self._last_ack_t <= ACKS_LOST_S or not talked:
                return "rc_ticks_unacked"
            return None
        return None if talked else "rc_held_silent"

    def _send_rc(self, now: float, urgent: bool = False) -> None:
        """One MSP_SET_RAW_RC with the current channels (``urgent``: a disarm, the
        watchdog's level frame: regardless of the pacing)."""
        if not self.link.up:
            self.stats["rc_link_down"] += 1
            return
        if not urgent and (why := self._rc_hold(now)) is not None:
            self.stats[why] += 1
            return
        ch = self.current_channels(now)
        if self.link.send(encode_rc(ch), setpoint=True):
            self._rc_sent_at = now
            self._rc_sent_rx = self.decoder.bytes_in
            self.rc_frames += 1
            self.rc_last = ch
            t_in, self._sp_t_in = self._sp_t_in, None
            self._on_written(t_in)

    async def _rc_loop(self) -> None:
        # the first frame one period after the start; overrun deadlines are skipped,
        # never sent in a burst
        await Periodic(RC_PERIOD_S, self._rc_tick, offset_s=RC_PERIOD_S).run()

    def _rc_tick(self, _k: int) -> bool:
        now = self.clock()
        self.arm.tick(now)
        self._drain_events()
        self._check_answering(now)
        self._send_rc(now)
        return True

    # ------------------------------------------------------------ the controller's side

    def _on_msp(self, frames: list[MspFrame]) -> None:
        now = self.clock()
        rest = []
        for f in frames:
            if f.direction == MspDirection.TO_FC:
                # our own request echoed (a loop back on the wire): never an answer
                self.decoder.rejects[Reject.ECHO] += 1
                continue
            if f.cmd == MspCmd.SET_RAW_RC:
                if f.direction == MspDirection.FROM_FC:
                    self._rc_sent_at = None
                    self._last_ack_t = now
                    self.rc_acks += 1
                else:
                    self.stats["rc_refused"] += 1  # $M!: not an acknowledgement
                    continue
            else:
                rest.append(f)
            self._last_reply_t = now
        if rest:
            self.client.on_frames(rest)

    def _check_answering(self, now: float) -> None:
        """The controller-not-answering fault: raised once per episode."""
        if self.decoder.bytes_in != self._last_rx_bytes:
            self._last_rx_bytes = self.decoder.bytes_in
            self._last_rx_t = now
        if not self.link.up:
            return
        since = max(self._last_reply_t, self._up_t)
        if self.answering and now - since > FC_SILENT_S:
            self.answering = False
            self.not_answering_total += 1
            silent = now - max(self._last_rx_t, self._up_t) > FC_SILENT_S
            log.warning(
                "the flight controller is not answering: no valid MSP reply for %.1f s (%s;"
                " bad frames so far: %s); its telemetry is stale",
                now - since,
                "no bytes at all" if silent else "bytes, but no valid reply",
                dict(self.decoder.rejects) or "none",
            )
            self.checker.log(now - self.t0, Module.CONNECTION, Event.FC_NOT_ANSWERING)
        elif not self.answering and now - self._last_reply_t <= FC_SILENT_S:
            self.answering = True
            log.warning("the flight controller answers again")

    def _silent(self, now: float) -> bool:
        return now - max(self._last_rx_t, self._up_t) > FC_SILENT_S

    def _link_state(self, up: bool) -> None:
        now = self.clock()
        if up:
            self._conn_id += 1
            self._up_t = now
            self.answering = True
            self._conn.set()
        else:
            self._conn.clear()
            self.client.link_lost()
            self._rc_sent_at = None
            self.telemetry.clear()
            self.arm.link_lost(now)
        self._on_state(up)

    def _drain_events(self) -> None:
        for t, code in self.arm.events:
            if code < 0x100:
                self.checker.log(t - self.t0, Module.ATTITUDE_CTRL, Event(code))
            else:
                self.checker.log_code(t - self.t0, Module.ATTITUDE_CTRL, code)
        self.arm.events.clear()

    # ------------------------------------------------------------ polling

    async def _poll_loop(self) -> None:
        while True:
            await self._conn.wait()
            conn = self._conn_id
            try:
                await self._identify()
            except MspFailure as exc:
                log.warning("controller not identified: %s; retrying", exc)
                await asyncio.sleep(IDENTIFY_RETRY_S)
                continue

            async def poll(_k: int, conn: int = conn) -> bool:
                if not (self._conn.is_set() and self._conn_id == conn):
                    return False  # the link went down or was reopened: identify again
                now = self.clock()
                if self._silent(now) and now - self._last_probe_t < SILENT_PROBE_S:
                    self.stats["polls_held_silent"] += 1
                    return True
                self._last_probe_t = now
                try:
                    await self._poll_once()
                except MspFailure as exc:
                    self.stats["poll_errors"] += 1
                    log.debug("poll: %s", exc)
                return True

            # a slow reply delays the next poll; deadlines it overran are skipped
            await Periodic(1.0 / POLL_RATE_HZ, poll).run()

    async def _identify(self) -> None:
        req = self.client.request
        api = await req(MspCmd.API_VERSION)
        if len(api) < 3:
            raise MspPayloadError("MSP_API_VERSION: short reply")
        self.api = (api[1], api[2])
        self.variant = (await req(MspCmd.FC_VARIANT)).decode("ascii", "replace")
        ver = await req(MspCmd.FC_VERSION)
        self.version = ".".join(str(b) for b in ver[:3])
        problem: str | None = None
        if self.variant != "BTFL":
            problem = f"controller firmware is {self.variant!r}, not Betaflight (BTFL)"
        elif self.api < MIN_API:
            problem = (
                f"MSP API {self.api[0]}.{self.api[1]} (Betaflight {self.version}) is older than "
                f"{MIN_API[0]}.{MIN_API[1]} (Betaflight 4.4)"
            )
        boxes = list(await req(MspCmd.BOXIDS))
        self.arm_bit = boxes.index(BOX_ARM) if BOX_ARM in boxes else None
        self.failsafe_bit = boxes.index(BOX_FAILSAFE) if BOX_FAILSAFE in boxes else None
        if self.arm_bit is None and problem is None:
            problem = "MSP_BOXIDS has no ARM box"
        before = self.rates
        rates, rproblem = await self._read_rates()
        problem = problem or rproblem
        if problem is None:
            problem = switches_problem(await req(MspCmd.MODE_RANGES))
        self._settings_read(rates, problem, before)
        log.info(
            "controller: %s %s, MSP API %d.%d, %s",
            self.variant,
            self.version,
            *self.api,
            problem or "settings usable",
        )

    def _settings_read(self, rates: Rates, problem: str | None, before: Rates | None) -> None:
        """What the relay flies with after (re)reading the settings. Armed (a reconnect,
        a controller back from a reboot) with settings it cannot fly: level at
        min(power, failsafe_power) until the ground station disarms, loudly;
        with other usable settings: the new ones, said so."""
        self.rates_problem = problem
        self.rates = rates if problem is None else None
        self._settings_blocker = (
            None if problem is None else f"settings: {problem} (run `relay fc-setup`)"
        )
        self._update_blocker()
        flying = self.arm.phase in (ArmPhase.ARMED, ArmPhase.ARM_HIGH)
        now = self.clock()
        if flying and problem is not None and self.unsafe_settings is None:
            self.unsafe_settings = problem
            log.warning(
                "controller settings unusable while armed (%s): flying level at"
                " min(power, failsafe_power %.2f) until disarmed",
                problem,
                self.failsafe_power,
            )
            self.checker.log(now - self.t0, Module.ATTITUDE_CTRL, Event.FC_SETTINGS_UNSAFE)
        elif flying and before is not None and self.rates is not None and self.rates != before:
            log.warning("controller settings changed while armed: flying with the new rates")
            self.checker.log(now - self.t0, Module.CONFIG_PARAM, Event.CONFIG_CHANGED)

    def _update_blocker(self) -> None:
        """What blocks an arm: unusable settings first, then no controlled descent (no
        barometer: ARM_REFUSED followed by the relay's NO_BARO entry)."""
        descent = descent_problem(self.telemetry.has_baro is not False)
        self.arm.blocker = self._settings_blocker or descent
        self.arm.blocker_code = (
            NO_BARO_CODE if self._settings_blocker is None and descent is not None else None
        )

    async def _read_rates(self) -> tuple[Rates, str | None]:
        rates = parse_rates(
            await self.client.request(MspCmd.RC_TUNING),
            await self.client.request(MspCmd.PID_ADVANCED),
        )
        return rates, rates_problem(rates)

    async def _poll_once(self) -> None:
        """One MSP_MULTIPLE_MSP with every POLL_CMDS, awaited; each answer kept with its
        time. A payload out of range or short is a bad reply (counted), never a value."""
        got = parse_multiple(
            await self.client.request(MspCmd.MULTIPLE_MSP, encode_multiple(POLL_CMDS)),
            POLL_CMDS,
        )
        now = self.clock()
        tel = self.telemetry
        for cmd, data in got.items():
            try:
                if cmd == MspCmd.ATTITUDE:
                    tel.attitude, tel.attitude_t = parse_attitude(data), now
                elif cmd == MspCmd.STATUS_EX:
                    self._on_status(data, now)
                elif cmd == MspCmd.MOTOR:
                    tel.motors, tel.motors_t = parse_u16s(data, "MSP_MOTOR"), now
                elif cmd == MspCmd.ANALOG:
                    tel.analog, tel.analog_t = parse_analog(data), now
                elif cmd == MspCmd.RAW_IMU:
                    tel.gyro_dps, tel.gyro_t = parse_gyro_dps(data), now
                    tel.acc = parse_acc(data)
                elif cmd == MspCmd.ALTITUDE and tel.has_baro:
                    tel.altitude_m, tel.altitude_t = parse_altitude(data), now
            except MspPayloadError as exc:
                self.stats["bad_replies"] += 1
                self.decoder.rejects[Reject.BAD_PAYLOAD] += 1
                log.debug("poll: %s", exc)
        self._vertical_sample(now)

    def _blind_landing(self, now: float) -> None:
        """A FAILSAFE without a fresh altitude descends at the fixed failsafe power
        (:meth:`current_channels`) and, like Betaflight's own AUTO-LAND, is disarmed after
        BETAFLIGHT_LANDING_TIME_S of that: no touchdown can be seen without the altitude, and
        the relay's failsafe_duration (120 s) is only the backstop of a landing it sees."""
        sp = self.arm.sp
        tel = self.telemetry
        blind = (
            sp is not None
            and sp.failsafe
            and self.arm.flying
            and not (tel.altitude_m is not None and Telemetry.fresh(tel.altitude_t, now))
        )
        if not blind:
            self._blind_since = None
            return
        if self._blind_since is None:
            self._blind_since = now
            log.warning("FAILSAFE without a fresh altitude: level at the failsafe power")
        elif now - self._blind_since >= BETAFLIGHT_LANDING_TIME_S:
            log.warning(
                "FAILSAFE without altitude for %.0f s (Betaflight's own landing time): disarming",
                now - self._blind_since,
            )
            self._blind_since = None
            self.landed = True
            self.vertical.end_landing()
            self.arm.setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, 0), now)
            self.checker.log(now - self.t0, Module.CONNECTION, Event.WATCHDOG_DISARMED)
            self._drain_events()
            self._send_rc(now, urgent=True)

    def _vertical_sample(self, now: float) -> None:
        """Feed this poll to the landing's estimator; disarm on a touchdown."""
        self._blind_landing(now)
        tel = self.telemetry
        att = tel.attitude
        if att is None or not Telemetry.fresh(tel.gyro_t, now):
            return
        flying = self.arm.flying and self.arm.fc_armed is True
        throttle = (self.rc_last[2] - 1000) / 1000.0 if flying and len(self.rc_last) > 2 else 0.0
        altitude = tel.altitude_m if Telemetry.fresh(tel.altitude_t, now) else None
        s = Sample(throttle, att.roll_deg, att.pitch_deg, tel.gyro_dps, tel.acc, altitude)
        if self.vertical.sample(now, s, flying):
            self._touchdown(now)
        landing = self.vertical.landing
        if landing is not None and log.isEnabledFor(logging.DEBUG):
            d = landing.detector
            log.debug(
                "landing: alt %s vz %s acc %s thr %.3f still %s",
                altitude,
                self.vertical.vz,
                s.acc,
                landing.throttle,
                d.still_since,
            )

    def _touchdown(self, now: float) -> None:
        """The landing is down: disarm at once, say so (LANDED_DISARMED)."""
        landing = self.vertical.landing
        t_down = landing.detector.touchdown_t if landing is not None else None
        still = now - t_down if t_down is not None else 0.0
        log.warning(
            "landing: touchdown (still for %.1f s at %s m): disarming",
            still,
            "?" if self.telemetry.altitude_m is None else f"{self.telemetry.altitude_m:.1f}",
        )
        self.landed = True
        self.vertical.end_landing()
        self.arm.setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, 0), now)
        self.checker.log(now - self.t0, Module.ATTITUDE_CTRL, Event.LANDED_DISARMED)
        self._drain_events()
        self._send_rc(now, urgent=True)

    def _on_status(self, data: bytes, now: float) -> None:
        st = parse_status_ex(data)
        if self.telemetry.has_baro != st.has_baro:
            self.telemetry.has_baro = st.has_baro
            if not st.has_baro:
                log.warning("Betaflight reports no barometer: %s", descent_problem(False))
            self._update_blocker()
        if self.arm_bit is None:
            return
        armed = bool(st.mode_flags >> self.arm_bit & 1)
        self.arm.status(Report(armed, st.arming_disable_flags, st.arming_flag_count), now)
        self._drain_events()

    # ------------------------------------------------------------ requests

    def _reply(self, req: Frame, msg: Message) -> None:
        self._on_frames([to_frame(msg, req.seq)])

    def _answer(self, frame: Frame, msg: Message) -> Message | None:
        """The answer to a request from :data:`_HANDLERS` (None: answered later by a task)."""
        handler = _HANDLERS.get(type(msg))
        if handler is None:
            return ErrorResponse(frame.cmd, Status.UNKNOWN_CMD)
        return handler(self, frame, msg)

    def _not_on_betaflight(self, frame: Frame, msg: Message) -> Message:
        log.info("%s: not available on Betaflight (NOT_ALLOWED)", Cmd(frame.cmd).name)
        return ErrorResponse(frame.cmd, Status.NOT_ALLOWED)

    def _list_supported(self, frame: Frame, msg: Message) -> Message:
        return ListSupportedResponse(MODULES)

    def _list_active(self, frame: Frame, msg: Message) -> Message:
        return ListActiveResponse(tuple(m.module for m in MODULES))

    def _list_checker(self, frame: Frame, msg: Message) -> Message:
        entries = list(self.checker.entries)[-70:]
        return ListCheckerResponse(tuple(CheckerEntry(*e) for e in entries))

    def _measurement(self, frame: Frame, msg: Message) -> Message:
        assert isinstance(msg, RequestMeasurement)
        module = msg.module
        if module not in KNOWN_MODULES:
            return ErrorResponse(frame.cmd, Status.UNKNOWN_MODULE)
        now = self.clock()
        tel = self.telemetry
        att = tel.attitude if Telemetry.fresh(tel.attitude_t, now) else None
        if module in (Module.IMU_HORIZON, Module.ATTITUDE_CTRL) and att is None:
            return ErrorResponse(frame.cmd, Status.MODULE_DISABLED)
        if module == Module.IMU_HORIZON and att is not None:
            return MeasurementResponse(
                module, euler_to_quat(att.roll_deg, att.pitch_deg, att.yaw_deg)
            )
        if module == Module.ATTITUDE_CTRL and att is not None:
            heading = -((att.yaw_deg + 180.0) % 360.0 - 180.0)
            gyro = tel.gyro_dps if Telemetry.fresh(tel.gyro_t, now) else (0.0, 0.0, 0.0)
            return MeasurementResponse(module, (att.roll_deg, att.pitch_deg, heading, *gyro))
        if module == Module.PWM_OUT:
            if tel.analog is None or not Telemetry.fresh(tel.analog_t, now):
                return ErrorResponse(frame.cmd, Status.MODULE_DISABLED)
            # Betaflight extra: battery voltage (V) and current (A) from MSP_ANALOG
            return MeasurementResponse(module, (tel.analog.voltage_v, tel.analog.current_a))
        return MeasurementResponse(module, ())

    def _curr_output(self, frame: Frame, msg: Message) -> Message:
        assert isinstance(msg, CurrOutput)
        if msg.module not in KNOWN_MODULES:
            return ErrorResponse(frame.cmd, Status.UNKNOWN_MODULE)
        if msg.module != Module.PWM_OUT:
            return CurrOutputResponse(())
        tel = self.telemetry
        if not tel.motors or not Telemetry.fresh(tel.motors_t, self.clock()):
            return ErrorResponse(frame.cmd, Status.MODULE_DISABLED)
        return CurrOutputResponse(
            tuple(max(0.0, min(1.0, (m - 1000) / 1000)) for m in tel.motors[:4])
        )

    def _list_param(self, frame: Frame, msg: Message) -> Message | None:
        assert isinstance(msg, ListParam)
        if msg.module == Module.CONNECTION:
            ps = [
                ParamInfo(0, ParamType.F32, self.failsafe_power, "failsafe_power"),
                ParamInfo(1, ParamType.F32, self.failsafe_duration, "failsafe_duration"),
            ]
            return ListParamResponse.fill(p for p in ps if p.param >= msg.first)
        if msg.module == Module.ATTITUDE_CTRL:
            self._spawn(frame, self._list_params(frame, msg.first))
            return None
        if msg.module in KNOWN_MODULES:
            return ListParamResponse(())
        return ErrorResponse(frame.cmd, Status.UNKNOWN_MODULE)

    def _set_config(self, frame: Frame, msg: Message) -> Message | None:
        assert isinstance(msg, SetConfig)
        if msg.module == Module.ATTITUDE_CTRL:
            if msg.param >= len(BF_PARAMS):
                return ErrorResponse(frame.cmd, Status.UNKNOWN_PARAM)
            fresh = self.arm.fresh_report(self.clock(), STALE_S)
            if fresh is None or fresh.armed or self.arm.fc_armed is not False:
                # never in flight, nor on a status too old to say it is not
                return ErrorResponse(frame.cmd, Status.NOT_ALLOWED)
            self._spawn(frame, self._set_param(frame, msg))
            return None
        if msg.module == Module.CONNECTION:
            log.info("CONNECTION parameters are the relay's settings: set them in its config")
            return ErrorResponse(frame.cmd, Status.NOT_ALLOWED)
        status = Status.UNKNOWN_MODULE if msg.module not in KNOWN_MODULES else Status.UNKNOWN_PARAM
        return ErrorResponse(frame.cmd, status)

    def _spawn(self, frame: Frame, coro: Coroutine[Any, Any, None]) -> None:
        """A request answered over MSP (param list/set), owned by run()'s TaskGroup; an
        unexpected error is logged and answered (NOT_ALLOWED), never lost, never fatal."""
        if self._tg is None:
            coro.close()
            self._reply(frame, ErrorResponse(frame.cmd, Status.NOT_ALLOWED))
            return

        async def answered() -> None:
            try:
                await coro
            except Exception:
                log.error("request %s failed", Cmd(frame.cmd).name, exc_info=True)
                self._reply(frame, ErrorResponse(frame.cmd, Status.NOT_ALLOWED))

        self._tg.create_task(answered(), name=f"bf-request-{Cmd(frame.cmd).name.lower()}")

    async def _read_param_sources(self) -> dict[MspCmd, bytes]:
        out: dict[MspCmd, bytes] = {}
        for c in (MspCmd.PID, MspCmd.PID_ADVANCED, MspCmd.RC_TUNING):
            out[c] = await self.client.request(c)
        return out

    def _param_infos(self, src: dict[MspCmd, bytes]) -> list[ParamInfo]:
        out = []
        for i, p in enumerate(BF_PARAMS):
            data = src[p.get]
            if p.offset >= len(data):
                continue
            out.append(ParamInfo(i, ParamType.I32, data[p.offset], p.name))
        return out

    async def _list_params(self, frame: Frame, first: int) -> None:
        try:
            infos = self._param_infos(await self._read_param_sources())
        except MspFailure as exc:
            log.warning("param list: %s", exc)
            self._reply(frame, ErrorResponse(frame.cmd, Status.NOT_ALLOWED))
            return
        self._reply(frame, ListParamResponse.fill(p for p in infos if p.param >= first))

    async def _set_param(self, frame: Frame, msg: SetConfig) -> None:
        p = BF_PARAMS[msg.param]
        value = msg.as_i32()
        if not p.lo <= value <= p.hi:
            self._reply(frame, ErrorResponse(frame.cmd, Status.OUT_OF_RANGE))
            return
        try:
            data = bytearray(await self.client.request(p.get))
            if p.offset >= len(data):
                raise MspError(p.get, "reply too short for this setting")
            old = data[p.offset]
            data[p.offset] = value
            await self.client.request(p.set, bytes(data))
            await self.client.request(MspCmd.EEPROM_WRITE, timeout=1.0)
            rates, problem = await self._read_rates()
            self._settings_read(rates, problem or self._identity_problem(), self.rates)
        except MspFailure as exc:
            log.warning("param set %s: %s", p.name, exc)
            self._reply(frame, ErrorResponse(frame.cmd, Status.NOT_ALLOWED))
            return
        log.info("Betaflight %s: %d -> %d (saved)", p.name, old, value)
        self.checker.log(self.clock() - self.t0, Module.CONFIG_PARAM, Event.CONFIG_CHANGED)
        self._reply(frame, Ack(Cmd.SET_CONFIG))

    def _identity_problem(self) -> str | None:
        if self.variant != "BTFL":
            return f"controller firmware is {self.variant!r}, not Betaflight (BTFL)"
        if self.api is not None and self.api < MIN_API:
            return f"MSP API {self.api[0]}.{self.api[1]} is older than Betaflight 4.4"
        return None


_Handler = Callable[[BetaflightBackend, Frame, Message], "Message | None"]

_HANDLERS: dict[type[Message], _Handler] = {
    ListSupported: BetaflightBackend._list_supported,
    ListActive: BetaflightBackend._list_active,
    ListChecker: BetaflightBackend._list_checker,
    Reset: BetaflightBackend._not_on_betaflight,
    EnableDevice: BetaflightBackend._not_on_betaflight,
    DisableDevice: BetaflightBackend._not_on_betaflight,
    Output: BetaflightBackend._not_on_betaflight,
    RequestMeasurement: BetaflightBackend._measurement,
    CurrOutput: BetaflightBackend._curr_output,
    ListParam: BetaflightBackend._list_param,
    SetConfig: BetaflightBackend._set_config,
}
"""The ground station's requests -> handler (SETPOINT is not a request: :meth:`send`
hands it to the arm switch). Anything else: UNKNOWN_CMD."""
