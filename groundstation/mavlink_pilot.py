"""The MAVLink pilot: a GCS's MANUAL_CONTROL flies, through the joystick's own rules.

``groundstation mavlink`` flies with this :class:`MavlinkPilot` (a
:class:`~groundstation.flight.Pilot`): MANUAL_CONTROL is one more input device of a
:class:`~groundstation.joystick.StickPilot` (axes x, y, r, z as device axes 0..3), with
the shipped default mapping's deadzones, expo and limits (:data:`MAVLINK_MAPPING`; the
tilt capped by ``--max-tilt``), so arming only at zero power with the sticks centred,
power held at 0 until the controller confirms, the power slew and the tilt and yaw
limits are the joystick's. One GCS flies: the first (system, component) that sends
MANUAL_CONTROL owns the sticks until it goes silent while disarmed; others are ignored.

MANUAL_CONTROL silence is link loss, never "keep the last stick": after
:data:`MANUAL_CONTROL_TIMEOUT_S` armed the vehicle **holds** (level, heading kept, the
last power) for :data:`MANUAL_HOLD_S`, then **lands** (the abort's FAILSAFE setpoint:
level, ARM|FAILSAFE, power :func:`~groundstation.flight.abort_power`, so the controller
descends at its ``descent_rate`` and disarms on touchdown); before the controller
confirmed arming, or at idle power (on the ground), it disarms at once instead, as the
session's abort does. Sticks coming back during
the hold take over again; the landing is not taken back (a GCS that flickers does not
fly a vehicle that has started down); it ends with the controller's LANDED_DISARMED (or
the failsafe duration, the backstop), and the pilot may arm again. Each step is a
flight-log event (``mavlink_hold``, ``mavlink_control_back``, ``mavlink_land``), so the
operator sees it on the GCS (STATUSTEXT) and in the log.

Time is the injected ``clock`` (the event loop's by default), as everywhere in the
session.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import asdict

from groundstation.flight import (
    DEFAULT_FAILSAFE_DURATION_S,
    IDLE_POWER,
    Command,
    FlightSession,
    Phase,
    abort_power,
    abort_setpoint,
    controller_word,
)
from groundstation.joystick import Action, Mapping, StickPilot, mapping_for
from groundstation.mavlink_translate import Source
from shared.defaults import LINK_TIMEOUT_S
from shared.ids import RelayState, SetpointFlag
from shared.messages import RelayStatus, Setpoint

MANUAL_CONTROL_TIMEOUT_S = LINK_TIMEOUT_S
"""No MANUAL_CONTROL for this long: the GCS link counts as lost (the relay's own link
timeout: the same rule one hop further)."""
MANUAL_HOLD_S = 1.0
"""After the timeout, hold level at the last power this long, then land."""

AX_X, AX_Y, AX_R, AX_Z = 0, 1, 2, 3
"""MANUAL_CONTROL's axes as device axes: x (pitch, forward +), y (roll, right +), r (yaw,
right +), z (thrust 0..1000)."""


def mavlink_mapping(max_tilt: float | None = None) -> Mapping:
    """The shipped default mapping (deadzones, expo, limits) on MANUAL_CONTROL's axes.

    x forward is angle_y +, y right is angle_x +, r is the yaw rate; z is the power on
    its upper half (0..1000; negative thrust is zero power). The buttons are numbered
    but never pressed: MANUAL_CONTROL buttons are the GCS's own (QGC maps arm, disarm to
    commands), arm and disarm arrive as COMMAND_LONG.
    """
    base = mapping_for("", max_tilt)
    axes = base.axes.model_copy(
        update={
            "angle_x": base.axes.angle_x.model_copy(update={"id": AX_Y, "invert": False}),
            "angle_y": base.axes.angle_y.model_copy(update={"id": AX_X, "invert": False}),
            "yaw": base.axes.yaw.model_copy(update={"id": AX_R, "invert": False}),
            "power": base.axes.power.model_copy(
                update={"id": AX_Z, "invert": False, "range": "half"}
            ),
        }
    )
    buttons = base.buttons.model_copy(update={"arm": 0, "disarm": 1, "kill": 2})
    return base.model_copy(
        update={"name": "MAVLink MANUAL_CONTROL", "match": [], "axes": axes, "buttons": buttons}
    )


def _device_id(src: Source) -> int:
    return 1_000_000 + src.system * 256 + src.component


class MavlinkPilot:
    """The session's pilot for ``groundstation mavlink``: MANUAL_CONTROL via a StickPilot."""

    mode = "mavlink"

    def __init__(self, mapping: Mapping, clock: Callable[[], float] | None = None) -> None:
        self.sticks = StickPilot(mapping)
        self._clock = clock
        self.session: FlightSession | None = None
        self.source: Source | None = None
        self.last_input: float | None = None
        self.holding = False
        self.landing = False
        self.confirmed = False
        """The controller confirmed the current arming (the session's check)."""
        self._land_t = 0.0
        self._land_power = 0.0
        self.on_arm_result: Callable[[bool, str], None] | None = None
        self.ignored: set[Source] = set()

    def now(self) -> float:
        return self._clock() if self._clock is not None else asyncio.get_running_loop().time()

    def _event(self, name: str, detail: str) -> None:
        if self.session is not None:
            self.session.flog.event(name, detail)

    # ------------------------------------------------------------------ input

    def silent_for(self) -> float:
        return float("inf") if self.last_input is None else self.now() - self.last_input

    def manual_control(self, src: Source, x: float, y: float, z: float, r: float) -> bool:
        """One MANUAL_CONTROL (axes -1..1); False when this source does not fly."""
        s = self.sticks
        if self.source != src:
            if self.source is not None or s.armed or self.landing:
                if src not in self.ignored:
                    self.ignored.add(src)
                    who = f"{self.source.system}/{self.source.component}" if self.source else "-"
                    self._event(
                        "mavlink_ignored",
                        f"MANUAL_CONTROL from {src.system}/{src.component} ignored: "
                        f"{who} has the sticks",
                    )
                return False
            axes = {AX_X: x, AX_Y: y, AX_R: r, AX_Z: z}
            oc = s.added(_device_id(src), f"MAVLink {src.system}/{src.component}", axes, 3)
            if oc.action != Action.DEVICE_ADDED:
                return False
            self.source = src
            self._event("device_added", f"MANUAL_CONTROL from system {src.system}")
        dev = _device_id(src)
        for axis, value in ((AX_X, x), (AX_Y, y), (AX_R, r), (AX_Z, z)):
            s.axis(dev, axis, value)
        self.last_input = self.now()
        if self.holding and not self.landing:
            self.holding = False
            self._event("mavlink_control_back", "MANUAL_CONTROL is back: the sticks fly again")
        return True

    # ------------------------------------------------------------------ arming

    def arm(self) -> tuple[str, str]:
        """An ARM command: ("in_progress" | "accepted" | "denied", why)."""
        s, session = self.sticks, self.session
        if self.landing:
            return "denied", "landing after MANUAL_CONTROL was lost: wait for touchdown"
        if session is not None:
            st = session.client.status
            if st is not None and st.state == RelayState.FAILSAFE:
                return "denied", "the relay is in FAILSAFE (the vehicle lands itself)"
            if session.phase != Phase.FLYING:
                return "denied", "the session is ending (abort or disarm running)"
        if self.silent_for() > MANUAL_CONTROL_TIMEOUT_S:
            return "denied", "no MANUAL_CONTROL: enable the GCS's joystick, power at zero"
        if s.armed:
            armed = session is not None and session.controller_armed
            return ("accepted" if armed else "in_progress"), ""
        oc = s.try_arm()
        if oc.action == Action.ARMED:
            return "in_progress", ""
        return "denied", oc.detail or "refused"

    def disarm(self) -> None:
        """Disarmed here at once (the session's kill sends the disarm): arm again to fly."""
        self.sticks.relay_landed()
        self.holding = self.landing = self.confirmed = False

    # ------------------------------------------------------------------ the session's Pilot

    def status_word(self, session: FlightSession) -> str:
        """The progress line's word: the truth, as for a joystick flight."""
        if self.landing:
            return "landing (MANUAL_CONTROL lost)"
        if self.holding:
            return "holding (no MANUAL_CONTROL)"
        if not self.sticks.armed:
            return "waiting for MANUAL_CONTROL" if self.sticks.device is None else "not armed"
        return controller_word(session) if session.controller_armed else "arming"

    def command(self, t: float) -> Command | None:
        s = self.sticks
        silent = self.silent_for()
        if self.landing:
            session = self.session
            duration = session.failsafe_duration if session else DEFAULT_FAILSAFE_DURATION_S
            if self.now() - self._land_t >= duration:
                self._event("abort_timeout", f"no touchdown in {duration:g} s: disarming")
                self.disarm()
            else:
                last = session.last_sp if session is not None else Setpoint(0.0)
                return Command(abort_setpoint(last, self._land_power), "mavlink_land")
        elif s.armed and silent > MANUAL_CONTROL_TIMEOUT_S and not self._flying():
            # not confirmed yet, or at idle power on the ground: nothing to hold or land
            self._event("mavlink_lost", f"no MANUAL_CONTROL for {silent:.1f} s: disarmed")
            self.disarm()
        elif s.armed and silent > MANUAL_CONTROL_TIMEOUT_S:
            if silent > MANUAL_CONTROL_TIMEOUT_S + MANUAL_HOLD_S:
                return self._start_landing(silent)
            if not self.holding:
                self.holding = True
                self._event(
                    "mavlink_hold",
                    f"no MANUAL_CONTROL for {silent:.1f} s: holding level at "
                    f"{s.power * 100:.0f} % power; landing in {MANUAL_HOLD_S:g} s",
                )
            hold = Setpoint(s.power, 0.0, 0.0, s.heading, int(SetpointFlag.ARM))
            return Command(hold, "mavlink_hold")
        elif not s.armed and s.device is not None and silent > MANUAL_CONTROL_TIMEOUT_S:
            s.removed(s.device)  # disarmed: a plain removal; the next MANUAL_CONTROL adds it
            self._event("device_removed", "MANUAL_CONTROL silent (disarmed)")
            self.source = None
            self.ignored.clear()
        st = s.sticks(t)
        if self.session is not None:
            self.session.flog.write("sticks", **asdict(st))
        return Command(s.setpoint(st), "mavlink")

    def _flying(self) -> bool:
        """Armed as the controller confirmed, above idle power: what a hold is for (the
        session's abort rule: at or below idle power it disarms at once)."""
        return self.confirmed and self.sticks.power > IDLE_POWER

    def _start_landing(self, silent: float) -> Command:
        session = self.session
        self.holding, self.landing = False, True
        self._land_t = self.now()
        hover = session.hover if session is not None else None
        self._land_power = abort_power(self.sticks.power, hover)
        self._event(
            "mavlink_land",
            f"no MANUAL_CONTROL for {silent:.1f} s: landing (level, descending, disarm on "
            "touchdown)",
        )
        last = session.last_sp if session is not None else Setpoint(0.0)
        return Command(abort_setpoint(last, self._land_power), "mavlink_land")

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        if fresh and status.state == RelayState.LANDED and self.sticks.armed:
            self.disarm()

    def housekeeping(self, session: FlightSession, t: float) -> None:
        pass

    def arm_result(self, session: FlightSession, confirmed: bool, message: str) -> None:
        self.confirmed = confirmed
        if confirmed:
            self.sticks.controller_armed()
        else:
            self.sticks.controller_not_armed()
        if self.on_arm_result is not None:
            self.on_arm_result(confirmed, message)

    def controller_fault(self, session: FlightSession, disarmed: bool, message: str) -> None:
        if disarmed:  # touchdown after a landing, or the controller's own watchdog
            self.disarm()
