"""The Betaflight backend: quadlink frames in, MSP out (docs/BETAFLIGHT.md).

The relay's network side hands this backend the same frames it would write to a
quadlink controller (:meth:`BetaflightBackend.send`); the answers come back
through ``on_frames`` as quadlink response frames, so the daemon, the watchdog
and the ground station do not know which controller flies.

Tasks (owned here, started by :meth:`run`, cancelled with it)::

    link     SerialLink with an MspDecoder (device path or socket:// URL, reconnects)
    rc       MSP_SET_RAW_RC at RC_RATE_HZ on an absolute schedule, whatever the network does
    poll     identify once per connection (API version, variant, boxes, rates), then
             one MSP_MULTIPLE_MSP per 1 / POLL_RATE_HZ (POLL_CMDS: attitude, STATUS_EX,
             MOTOR, ANALOG, RAW_IMU in one command); the answers are cached, telemetry
             requests are answered from the cache at once

Arming (Betaflight arms through a switch, AUX1, with its own checks)::

    DISARMED --ARM setpoint, power < 0.05, no FAILSAFE, settings usable--> ARM_LOW
    ARM_LOW  (switch low for ARM_LOW_FRAMES frames: ARM_SWITCH / NOT_DISARMED rules) --> ARM_HIGH
    ARM_HIGH (switch high) --STATUS_EX says armed--> ARMED   (LIST_CHECKER: ARMED)
             --ARM_CONFIRM_S without--> REFUSED (switch low; ARM_REFUSED, Betaflight's
               arming-disable flags named in the log)
    any      --ARM clear--> DISARMED at once (an RC frame goes out immediately, not on
               the next tick; Betaflight disarms after > 3 frames low)
    REFUSED  --ARM clear--> DISARMED (a new arm request needs a new ARM edge)

LIST_CHECKER entries come from what the controller reports: ARMED / DISARMED when
STATUS_EX's ARM mode flag changes, ARM_REFUSED from the state machine above.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from enum import Enum
from typing import Any

from onboard.checker import Checker, Event
from relay.msp import (
    Analog,
    Attitude,
    MspCmd,
    MspPayloadError,
    StatusEx,
    arming_disable_names,
    encode_multiple,
    encode_rc,
    parse_analog,
    parse_attitude,
    parse_multiple,
    parse_status_ex,
    parse_u16s,
)
from relay.msp_client import MspClient, MspClientError, MspError
from relay.rc_map import (
    YAW_MIN_POWER,
    Rates,
    bf_heading,
    channels,
    heading_rate,
    rates_problem,
)
from relay.serial_link import SerialLink
from shared.bf_arming import flag_codes
from shared.frame import Frame, FrameError, decode_frame
from shared.ids import RESPONSE_BIT, Cmd, Module, ParamType, Status
from shared.messages import (
    Ack,
    CheckerEntry,
    CurrOutputResponse,
    ErrorResponse,
    ListActiveResponse,
    ListCheckerResponse,
    ListParamResponse,
    ListSupportedResponse,
    MeasurementResponse,
    Message,
    ModuleInfo,
    ParamInfo,
    SetConfig,
    Setpoint,
    from_frame,
    to_frame,
)
from shared.msp import MspDecoder, MspFrame
from shared.schedule import Periodic

log = logging.getLogger("relay.betaflight")

RC_RATE_HZ = 50.0
RC_PERIOD_S = 1.0 / RC_RATE_HZ
POLL_RATE_HZ = 10.0
"""Telemetry polls per second: one MSP_MULTIPLE_MSP each (at most: a slow reply delays
the next), so the poller never has more than one request in flight."""
POLL_CMDS = (MspCmd.ATTITUDE, MspCmd.STATUS_EX, MspCmd.MOTOR, MspCmd.ANALOG, MspCmd.RAW_IMU)
"""What each poll asks for, in one MSP_MULTIPLE_MSP (Betaflight answers them in one
reply of about 80 bytes): the attitude for the heading loop, STATUS_EX for arming, the
rest for telemetry. Betaflight handles one MSP command per run of its serial task (this
SITL: about 45 a second), so every command a poll does not take is left to the RC
stream (docs/BETAFLIGHT.md "3. Run the relay")."""
RC_ACK_TIMEOUT_S = 0.1
"""An RC frame not acknowledged within this is given up (the next tick sends again)."""
IDENTIFY_RETRY_S = 1.0
ARM_LOW_FRAMES = 5
"""RC frames with the switch low before it goes high (Betaflight needs > 3 to disarm,
and an ARM_SWITCH / NOT_DISARMED block clears on a low switch)."""
ARM_CONFIRM_S = 2.0
"""Switch high this long without Betaflight reporting ARMED: the arm is refused (the
ground station waits 3 s for ARMED)."""
ARM_RETOGGLES = 2
"""Within ARM_CONFIRM_S, the switch goes low and high again at most this often when
Betaflight's only block is ARM_SWITCH (see ``_only_arm_switch``)."""
ARM_STATUS_SETTLE_S = 0.15
"""A status read this soon after the switch went high may predate Betaflight seeing it."""
ARM_POWER_MAX = 0.05
STALE_S = 0.5
"""Cached attitude / status older than this is not used (heading loop off, no answer)."""
MIN_API = (1, 45)
"""MSP API of Betaflight 4.4, the oldest this backend (and ``relay fc-setup``) accepts."""
BOX_ARM = 0
BOX_ANGLE = 1
BOX_FAILSAFE = 27
PID_AXES = ("roll", "pitch", "yaw", "level")


class ArmPhase(Enum):
    DISARMED = "disarmed"
    ARM_LOW = "arm_low"
    ARM_HIGH = "arm_high"
    ARMED = "armed"
    REFUSED = "refused"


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


def parse_rates(rc_tuning: bytes, pid_advanced: bytes) -> Rates:
    """Rates from MSP_RC_TUNING (API >= 1.43) and MSP_PID_ADVANCED (angle_limit at 17)."""
    if len(rc_tuning) < 23 or len(pid_advanced) < 18:
        raise MspPayloadError(
            f"MSP_RC_TUNING {len(rc_tuning)} B / MSP_PID_ADVANCED {len(pid_advanced)} B: too short"
        )
    t = rc_tuning
    return Rates(
        angle_limit_deg=float(pid_advanced[17]),
        rc_rate=(t[0], t[12], t[11]),
        srate=(t[2], t[3], t[4]),
        expo=(t[1], t[13], t[10]),
        rates_type=t[22],
    )


ARM_AUX = 0
ANGLE_AUX = 1
SWITCH_HIGH_STEP = (2000 - 900) // 25
SWITCH_LOW_STEP = (1000 - 900) // 25


def switches_problem(mode_ranges: bytes) -> str | None:
    """None when ARM is on AUX1 and ANGLE on AUX2 (on at 2000 µs, off at 1000 µs) and no
    other mode uses those channels (MSP_MODE_RANGES: 4 bytes per slot: permanent id,
    aux index, start step, end step; step = (µs - 900) / 25)."""
    found = {BOX_ARM: False, BOX_ANGLE: False}
    want = {BOX_ARM: ARM_AUX, BOX_ANGLE: ANGLE_AUX}
    for i in range(0, len(mode_ranges) - 3, 4):
        perm, aux, start, end = mode_ranges[i : i + 4]
        if start >= end:
            continue
        on_hi = start <= SWITCH_HIGH_STEP < end
        on_lo = start <= SWITCH_LOW_STEP < end
        if perm in want and aux == want[perm] and on_hi and not on_lo:
            found[perm] = True
        elif aux in (ARM_AUX, ANGLE_AUX):
            return f"mode {perm} also uses AUX{aux + 1}"
    missing = [
        n for n, k in (("ARM on AUX1", BOX_ARM), ("ANGLE on AUX2", BOX_ANGLE)) if not found[k]
    ]
    return "no " + " and ".join(missing) + " mode range" if missing else None


def euler_to_quat(roll_deg: float, pitch_deg: float, yaw_bf_deg: float) -> tuple[float, ...]:
    """Betaflight attitude -> quadlink's attitude quaternion (body to world, Z up).

    quadlink angles: angle_x = roll, angle_y = pitch (both agree with Betaflight),
    heading = -yaw; the quaternion is yaw(heading) * pitch(angle_y) * roll(angle_x)
    about Z, Y, X."""
    r = math.radians(roll_deg) / 2
    p = math.radians(pitch_deg) / 2
    y = math.radians(-yaw_bf_deg) / 2
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return (
        cy * cp * cr + sy * sp * sr,
        cy * cp * sr - sy * sp * cr,
        cy * sp * cr + sy * cp * sr,
        sy * cp * cr - cy * sp * sr,
    )


class BetaflightBackend:
    """Drives an unmodified Betaflight flight controller over MSP (see the module doc)."""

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
    ) -> None:
        self.failsafe_power = failsafe_power
        self.failsafe_duration = failsafe_duration
        self._on_frames = on_frames
        self._on_state = on_state
        self._on_written = on_written
        self.link = SerialLink(
            path,
            baud,
            on_frames=self._on_msp,
            on_state=self._link_state,
            on_written=lambda _t: None,
            decoder=MspDecoder(),
        )
        self.decoder = self.link.decoder
        self.dropped = self.link.dropped
        self.client = MspClient(self._write)
        self.checker = Checker()
        self.t0 = time.monotonic()
        self.sp: Setpoint | None = None
        self._sp_t_in: float | None = None
        self.phase = ArmPhase.DISARMED
        self._phase_frames = 0
        self._phase_t0 = 0.0
        self._retoggles = 0
        self._arm_deadline = 0.0
        self.rates: Rates | None = None
        self.rates_problem: str | None = "settings not read yet"
        self.last_refusal = ""
        self.api: tuple[int, int] | None = None
        self.variant = ""
        self.version = ""
        self.arm_bit: int | None = None
        self.failsafe_bit: int | None = None
        self.attitude: Attitude | None = None
        self.attitude_t = -math.inf
        self.gyro_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.status: StatusEx | None = None
        self.status_t = -math.inf
        self.fc_armed: bool | None = None
        self.motors: tuple[int, ...] = ()
        self.analog: Analog | None = None
        self.rc_frames = 0
        self.rc_acks = 0
        self._rc_sent_at: float | None = None
        self.rc_last: tuple[int, ...] = ()
        self.stats: Counter[str] = Counter()
        self._tasks: list[asyncio.Task[None]] = []
        self._requests: set[asyncio.Task[None]] = set()
        self._conn = asyncio.Event()
        self._conn_id = 0

    # ------------------------------------------------------------ backend interface

    @property
    def up(self) -> bool:
        return self.link.up

    @property
    def opens(self) -> int:
        return self.link.opens

    async def run(self) -> None:
        """Run the link, the RC stream and the poller until cancelled."""
        self._tasks = [
            asyncio.create_task(self.link.run(), name="bf-link"),
            asyncio.create_task(self._rc_loop(), name="bf-rc"),
            asyncio.create_task(self._poll_loop(), name="bf-poll"),
        ]
        try:
            done, _ = await asyncio.wait(self._tasks, return_when=asyncio.FIRST_EXCEPTION)
            for t in done:
                t.result()
        finally:
            tasks = [*self._tasks, *self._requests]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self._tasks = []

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
                self.checker.log(self._t(), Module.CONNECTION, Event.BAD_REQUEST)
                log.warning("climb/height setpoint dropped: Betaflight cannot hold height")
                return False
            self.on_setpoint(msg, t_in)
            return self.link.up
        if not self.link.up:
            self.dropped["serial_down"] += 1
            return False
        self._on_written(t_in)
        reply = self._answer_now(frame, msg)
        if reply is not None:
            self._reply(frame, reply)
        return True

    def health(self) -> dict[str, object]:
        st = self.status
        return {
            "fc": "betaflight",
            "fc_version": f"{self.variant} {self.version}".strip(),
            "fc_api": ".".join(map(str, self.api)) if self.api else None,
            "fc_armed": self.fc_armed,
            "arm_phase": self.phase.value,
            "arming_disabled": arming_disable_names(st.arming_disable_flags, st.arming_flag_count)
            if st is not None
            else None,
            "rates_problem": self.rates_problem,
            "last_arm_refusal": self.last_refusal or None,
            "rc_frames": self.rc_frames,
            "rc_acks": self.rc_acks,
            "rc_ticks_unacked": self.stats["rc_ticks_unacked"],
            "poll_errors": self.stats["poll_errors"],
        }

    # ------------------------------------------------------------ setpoints -> RC

    def on_setpoint(self, sp: Setpoint, t_in: float | None = None) -> None:
        # A disarm goes out at once, whatever is in flight. So does the relay's FAILSAFE
        # (level) frame, once on entering it: it never waits for the next tick or for the
        # acknowledgement of a frame in flight (at most one frame more in Betaflight's
        # queue; fc-setup's feedforward_transition keeps Betaflight's feedforward out of
        # that step to centred sticks, so its timing does not matter; docs/BETAFLIGHT.md).
        level = sp.failsafe and sp.armed and not (self.sp is not None and self.sp.failsafe)
        self.sp = sp
        self._sp_t_in = t_in
        if level and self.phase == ArmPhase.ARMED:
            self._send_rc(urgent=True)
        if not sp.armed:
            if self.phase != ArmPhase.DISARMED:
                if self.phase in (ArmPhase.ARMED, ArmPhase.ARM_HIGH):
                    log.info("disarm requested")
                self._set_phase(ArmPhase.DISARMED)
                self._send_rc(urgent=True)  # a disarm is never delayed to the next tick
            return
        if self.phase == ArmPhase.DISARMED:
            self._arm_request(sp)

    def _arm_request(self, sp: Setpoint) -> None:
        why = None
        if sp.failsafe:
            why = "a FAILSAFE setpoint never arms"
        elif not sp.power < ARM_POWER_MAX:
            why = f"power {sp.power:.2f} >= {ARM_POWER_MAX}"
        elif self.rates_problem is not None:
            why = f"settings: {self.rates_problem} (run `relay fc-setup`)"
        elif self.arm_bit is None:
            why = "controller not identified yet"
        if why is not None:
            self._refuse(why)
            return
        log.info("arming: switch low for %d frames, then high", ARM_LOW_FRAMES)
        self._set_phase(ArmPhase.ARM_LOW)

    def _refuse(self, why: str, flags: bool = False) -> None:
        """ARM_REFUSED in LIST_CHECKER; with ``flags``, followed by one entry per
        arming-disable flag Betaflight reports (``shared.bf_arming``), so the operator
        reads Betaflight's reasons, not only the relay's log."""
        log.warning("arm refused: %s", why)
        t = self._t()
        self.checker.log(t, Module.ATTITUDE_CTRL, Event.ARM_REFUSED)
        if flags:
            self._log_flags(t)
        self.last_refusal = why
        self._set_phase(ArmPhase.REFUSED)

    def _log_flags(self, t: float) -> None:
        st = self.status
        if st is None or time.monotonic() - self.status_t > STALE_S:
            return
        for code in flag_codes(st.arming_disable_flags, st.arming_flag_count):
            self.checker.log_code(t, Module.ATTITUDE_CTRL, code)

    def _set_phase(self, phase: ArmPhase, retoggle: bool = False) -> None:
        self.phase = phase
        self._phase_frames = 0
        self._phase_t0 = time.monotonic()
        if phase == ArmPhase.ARM_LOW and not retoggle:
            self._retoggles = 0
        if phase == ArmPhase.ARM_HIGH and not retoggle:
            self._arm_deadline = time.monotonic() + ARM_CONFIRM_S

    def _only_arm_switch(self) -> bool:
        """Betaflight's only arming block is ARM_SWITCH, in a status read after the switch
        went high: another flag was set for a moment while the switch was high (RXLOSS
        in an RC gap, LOAD on a busy SITL), which latches ARM_SWITCH until the switch is
        seen low; a pilot would flick the switch again."""
        st = self.status
        if st is None or self.status_t < self._phase_t0 + ARM_STATUS_SETTLE_S:
            return False
        names = arming_disable_names(st.arming_disable_flags, st.arming_flag_count)
        return names == ["ARM_SWITCH"]

    def _step_phase(self) -> None:
        """Advance the arming state machine by one RC frame."""
        self._phase_frames += 1
        if self.phase == ArmPhase.ARM_LOW and self._phase_frames >= ARM_LOW_FRAMES:
            self._set_phase(ArmPhase.ARM_HIGH, retoggle=self._retoggles > 0)
        elif self.phase == ArmPhase.ARM_HIGH:
            if self.fc_armed:
                log.info("armed (confirmed by MSP_STATUS_EX)")
                self._set_phase(ArmPhase.ARMED)
            elif time.monotonic() >= self._arm_deadline:
                self._refuse(
                    f"Betaflight did not arm within {ARM_CONFIRM_S:g} s: {self._flags()}",
                    flags=True,
                )
            elif self._retoggles < ARM_RETOGGLES and self._only_arm_switch():
                self._retoggles += 1
                log.info("Betaflight blocks arming with ARM_SWITCH only: switch low and high again")
                self._set_phase(ArmPhase.ARM_LOW, retoggle=True)

    def _flags(self) -> str:
        st = self.status
        if st is None or time.monotonic() - self.status_t > STALE_S:
            return "no status from the controller"
        names = arming_disable_names(st.arming_disable_flags, st.arming_flag_count)
        return "arming disabled by " + " ".join(names) if names else "no arming-disable flag set"

    def current_channels(self) -> tuple[int, ...]:
        sp = self.sp
        armed_out = self.phase == ArmPhase.ARMED and sp is not None and sp.armed
        switch = self.phase in (ArmPhase.ARM_HIGH, ArmPhase.ARMED)
        if not armed_out or sp is None:
            return channels(
                power=0.0,
                angle_x=0.0,
                angle_y=0.0,
                yaw_rate_dps=None,
                arm_switch=switch,
                rates=self.rates,
            )
        power, ax, ay = sp.power, sp.angle_x, sp.angle_y
        if sp.failsafe:  # PROTOCOL.md s. 7: the relay applies min(last power, failsafe_power)
            power, ax, ay = min(power, self.failsafe_power), 0.0, 0.0
        yaw: float | None = None
        att = self.attitude
        if (
            power >= YAW_MIN_POWER
            and att is not None
            and time.monotonic() - self.attitude_t <= STALE_S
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

    def _send_rc(self, urgent: bool = False) -> None:
        """One MSP_SET_RAW_RC with the current channels. Paced by the controller's acks:
        while the previous frame is unacknowledged (for up to RC_ACK_TIMEOUT_S) a tick is
        skipped, so a controller slower than 50 commands/s never gets a backlog (which
        would only add latency and overflow its receive buffer). ``urgent`` (a disarm,
        the watchdog's level frame) goes out regardless."""
        if not self.link.up:
            self.stats["rc_link_down"] += 1
            return
        now = time.monotonic()
        if (
            not urgent
            and self._rc_sent_at is not None
            and now - self._rc_sent_at < RC_ACK_TIMEOUT_S
        ):
            self.stats["rc_ticks_unacked"] += 1
            return
        ch = self.current_channels()
        if self.link.send(encode_rc(ch), setpoint=True):
            self._rc_sent_at = now
            self.rc_frames += 1
            self.rc_last = ch
            t_in, self._sp_t_in = self._sp_t_in, None
            self._on_written(t_in)

    async def _rc_loop(self) -> None:
        # the first frame one period after the start; overrun deadlines are skipped,
        # never sent in a burst
        await Periodic(RC_PERIOD_S, self._rc_tick, offset_s=RC_PERIOD_S).run()

    def _rc_tick(self, _k: int) -> bool:
        self._step_phase()
        self._send_rc()
        return True

    # ------------------------------------------------------------ polling

    def _write(self, data: bytes) -> bool:
        return self.link.send(data)

    def _on_msp(self, frames: list[MspFrame]) -> None:
        rest = []
        for f in frames:
            if f.cmd == MspCmd.SET_RAW_RC:
                self._rc_sent_at = None
                self.rc_acks += 1
            else:
                rest.append(f)
        if rest:
            self.client.on_frames(rest)

    def _link_state(self, up: bool) -> None:
        if up:
            self._conn_id += 1
            self._conn.set()
        else:
            self._conn.clear()
            self.client.link_lost()
            self._rc_sent_at = None
            self.fc_armed = None
            self.status = None
            self.attitude = None
            if self.phase != ArmPhase.DISARMED:
                log.warning("serial link lost while %s", self.phase.value)
        self._on_state(up)

    async def _poll_loop(self) -> None:
        while True:
            await self._conn.wait()
            conn = self._conn_id
            try:
                await self._identify()
            except (MspClientError, MspPayloadError) as exc:
                log.warning("controller not identified: %s; retrying", exc)
                await asyncio.sleep(IDENTIFY_RETRY_S)
                continue

            async def poll(_k: int, conn: int = conn) -> bool:
                if not (self._conn.is_set() and self._conn_id == conn):
                    return False  # the link went down or was reopened: identify again
                try:
                    await self._poll_once()
                except (MspClientError, MspPayloadError) as exc:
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
        if self.variant != "BTFL":
            self.rates_problem = f"controller firmware is {self.variant!r}, not Betaflight (BTFL)"
        elif self.api < MIN_API:
            self.rates_problem = (
                f"MSP API {self.api[0]}.{self.api[1]} (Betaflight {self.version}) is older than "
                f"{MIN_API[0]}.{MIN_API[1]} (Betaflight 4.4)"
            )
        boxes = list(await req(MspCmd.BOXIDS))
        self.arm_bit = boxes.index(BOX_ARM) if BOX_ARM in boxes else None
        self.failsafe_bit = boxes.index(BOX_FAILSAFE) if BOX_FAILSAFE in boxes else None
        await self._read_rates()
        if self.rates_problem is None:
            self.rates_problem = switches_problem(await req(MspCmd.MODE_RANGES))
        log.info(
            "controller: %s %s, MSP API %d.%d, %s",
            self.variant,
            self.version,
            *self.api,
            self.rates_problem or "settings usable",
        )

    async def _read_rates(self) -> None:
        rates = parse_rates(
            await self.client.request(MspCmd.RC_TUNING),
            await self.client.request(MspCmd.PID_ADVANCED),
        )
        problem = rates_problem(rates)
        if self.variant == "BTFL" and self.api is not None and self.api >= MIN_API:
            self.rates_problem = problem
        self.rates = rates if problem is None else None

    async def _poll_once(self) -> None:
        """One MSP_MULTIPLE_MSP with every POLL_CMDS, awaited; the answers are cached."""
        got = parse_multiple(
            await self.client.request(MspCmd.MULTIPLE_MSP, encode_multiple(POLL_CMDS)),
            POLL_CMDS,
        )
        now = time.monotonic()
        if (data := got.get(MspCmd.ATTITUDE)) is not None:
            self.attitude = parse_attitude(data)
            self.attitude_t = now
        if (data := got.get(MspCmd.STATUS_EX)) is not None:
            self._on_status(parse_status_ex(data), now)
        if (data := got.get(MspCmd.MOTOR)) is not None:
            self.motors = parse_u16s(data, "MSP_MOTOR")
        if (data := got.get(MspCmd.ANALOG)) is not None:
            self.analog = parse_analog(data)
        if (data := got.get(MspCmd.RAW_IMU)) is not None and len(data) >= 12:
            g = struct.unpack_from("<3h", data, 6)
            # Betaflight's gyro: roll, pitch, yaw rates (deg/s); see docs/BETAFLIGHT.md
            self.gyro_dps = (float(g[0]), float(g[1]), float(-g[2]))

    def _on_status(self, st: StatusEx, now: float) -> None:
        self.status = st
        self.status_t = now
        if self.arm_bit is None:
            return
        armed = bool(st.mode_flags >> self.arm_bit & 1)
        was = self.fc_armed
        self.fc_armed = armed
        if was is None:
            self._first_status(armed)
            return
        if was == armed:
            return
        t = self._t()
        if armed:
            self.checker.log(t, Module.ATTITUDE_CTRL, Event.ARMED)
            log.info("Betaflight reports ARMED")
        else:
            self.checker.log(t, Module.ATTITUDE_CTRL, Event.DISARMED)
            if self.phase == ArmPhase.ARMED:
                log.warning("Betaflight disarmed itself (%s)", self._flags())
                self._log_flags(t)  # e.g. RUNAWAY or CRASH: why it did
                self._set_phase(ArmPhase.DISARMED)
            else:
                log.info("Betaflight reports DISARMED")

    def _first_status(self, armed: bool) -> None:
        """The first status after (re)connecting: carry on with what the controller is.

        A short USB glitch leaves Betaflight armed and flying: the relay resumes (the
        switch stays high when the ground station still asks for ARM; never a disarm in
        the air because the relay lost track). After a longer outage Betaflight went
        through its own failsafe and disarmed: the relay logs DISARMED and needs a new
        arm at zero power, as Betaflight does (NOT_DISARMED)."""
        sp = self.sp
        if armed and sp is not None and sp.armed:
            if self.phase != ArmPhase.ARMED:
                log.warning("Betaflight is armed at (re)connection: resuming control")
            self._set_phase(ArmPhase.ARMED)
        elif not armed and self.phase in (ArmPhase.ARMED, ArmPhase.ARM_HIGH):
            log.warning("Betaflight disarmed while the link was down (%s)", self._flags())
            self.checker.log(self._t(), Module.ATTITUDE_CTRL, Event.DISARMED)
            self._set_phase(ArmPhase.DISARMED)

    # ------------------------------------------------------------ requests

    def _t(self) -> float:
        return time.monotonic() - self.t0

    def _reply(self, req: Frame, msg: Message) -> None:
        self._on_frames([to_frame(msg, req.seq)])

    def _answer_now(self, frame: Frame, msg: Message) -> Message | None:
        """The answer to a request, or None when it is answered later (a task)."""
        cmd = frame.cmd & ~RESPONSE_BIT

        def err(s: Status) -> Message:
            return ErrorResponse(cmd, s)

        if cmd == Cmd.LIST_SUPPORTED:
            return ListSupportedResponse(MODULES)
        if cmd == Cmd.LIST_ACTIVE:
            return ListActiveResponse(tuple(m.module for m in MODULES))
        if cmd == Cmd.LIST_CHECKER:
            entries = list(self.checker.entries)[-70:]
            return ListCheckerResponse(tuple(CheckerEntry(*e) for e in entries))
        if cmd in (Cmd.RESET, Cmd.ENABLE_DEVICE, Cmd.DISABLE_DEVICE, Cmd.OUTPUT):
            log.info("%s: not available on Betaflight (NOT_ALLOWED)", Cmd(cmd).name)
            return err(Status.NOT_ALLOWED)
        module = getattr(msg, "module", None)
        known = {m.module for m in MODULES}
        if cmd == Cmd.REQUEST_MEASUREMENT:
            return (
                self._measurement(int(module or 0))
                if module in known
                else err(Status.UNKNOWN_MODULE)
            )
        if cmd == Cmd.CURR_OUTPUT:
            if module not in known:
                return err(Status.UNKNOWN_MODULE)
            if module == Module.PWM_OUT:
                if not self.motors:
                    return err(Status.MODULE_DISABLED)
                return CurrOutputResponse(
                    tuple(max(0.0, min(1.0, (m - 1000) / 1000)) for m in self.motors[:4])
                )
            return CurrOutputResponse(())
        if cmd == Cmd.LIST_PARAM:
            first = getattr(msg, "first", 0)
            if module == Module.CONNECTION:
                ps = [
                    ParamInfo(0, ParamType.F32, self.failsafe_power, "failsafe_power"),
                    ParamInfo(1, ParamType.F32, self.failsafe_duration, "failsafe_duration"),
                ]
                return ListParamResponse.fill(p for p in ps if p.param >= first)
            if module == Module.ATTITUDE_CTRL:
                self._spawn(self._list_params(frame, first))
                return None
            if module in known:
                return ListParamResponse(())
            return err(Status.UNKNOWN_MODULE)
        if cmd == Cmd.SET_CONFIG:
            assert isinstance(msg, SetConfig)
            if msg.module == Module.ATTITUDE_CTRL:
                if msg.param >= len(BF_PARAMS):
                    return err(Status.UNKNOWN_PARAM)
                if self.fc_armed is not False:
                    return err(Status.NOT_ALLOWED)  # never rewrite settings in flight
                self._spawn(self._set_param(frame, msg))
                return None
            if msg.module == Module.CONNECTION:
                log.info("CONNECTION parameters are the relay's settings: set them in its config")
                return err(Status.NOT_ALLOWED)
            return err(Status.UNKNOWN_MODULE if msg.module not in known else Status.UNKNOWN_PARAM)
        return err(Status.UNKNOWN_CMD)

    def _measurement(self, module: int) -> Message:
        att = self.attitude
        fresh = att is not None and time.monotonic() - self.attitude_t <= STALE_S
        if module in (Module.IMU_HORIZON, Module.ATTITUDE_CTRL) and not fresh:
            return ErrorResponse(int(Cmd.REQUEST_MEASUREMENT), Status.MODULE_DISABLED)
        if module == Module.IMU_HORIZON and att is not None:
            return MeasurementResponse(
                module, euler_to_quat(att.roll_deg, att.pitch_deg, att.yaw_deg)
            )
        if module == Module.ATTITUDE_CTRL and att is not None:
            heading = -((att.yaw_deg + 180.0) % 360.0 - 180.0)
            return MeasurementResponse(
                module, (att.roll_deg, att.pitch_deg, heading, *self.gyro_dps)
            )
        if module == Module.PWM_OUT and self.analog is not None:
            # Betaflight extra: battery voltage (V) and current (A) from MSP_ANALOG
            return MeasurementResponse(module, (self.analog.voltage_v, self.analog.current_a))
        return MeasurementResponse(module, ())

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        """A request answered over MSP (param list/set): owned here, cancelled by run()'s
        shutdown; an unexpected error is logged, never lost."""
        t = asyncio.create_task(coro, name="bf-request")
        self._requests.add(t)
        t.add_done_callback(self._request_done)

    def _request_done(self, t: asyncio.Task[None]) -> None:
        self._requests.discard(t)
        if not t.cancelled() and t.exception() is not None:
            log.error("request failed", exc_info=t.exception())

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
        cmd = int(Cmd.LIST_PARAM)
        try:
            infos = self._param_infos(await self._read_param_sources())
        except (MspClientError, MspPayloadError) as exc:
            log.warning("param list: %s", exc)
            self._reply(frame, ErrorResponse(cmd, Status.NOT_ALLOWED))
            return
        self._reply(frame, ListParamResponse.fill(p for p in infos if p.param >= first))

    async def _set_param(self, frame: Frame, msg: SetConfig) -> None:
        cmd = int(Cmd.SET_CONFIG)
        p = BF_PARAMS[msg.param]
        value = msg.as_i32()
        if not p.lo <= value <= p.hi:
            self._reply(frame, ErrorResponse(cmd, Status.OUT_OF_RANGE))
            return
        try:
            data = bytearray(await self.client.request(p.get))
            if p.offset >= len(data):
                raise MspError(p.get, "reply too short for this setting")
            old = data[p.offset]
            data[p.offset] = value
            await self.client.request(p.set, bytes(data))
            await self.client.request(MspCmd.EEPROM_WRITE, timeout=1.0)
            await self._read_rates()
        except (MspClientError, MspPayloadError) as exc:
            log.warning("param set %s: %s", p.name, exc)
            self._reply(frame, ErrorResponse(cmd, Status.NOT_ALLOWED))
            return
        log.info("Betaflight %s: %d -> %d (saved)", p.name, old, value)
        self.checker.log(self._t(), Module.CONFIG_PARAM, Event.CONFIG_CHANGED)
        self._reply(frame, Ack(Cmd.SET_CONFIG))
