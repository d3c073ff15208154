"""Betaflight's arm switch (AUX1) as a pure state machine, with an injected clock.

No asyncio, no I/O and no clock inside: every input takes ``now`` (seconds, any
monotonic origin), so the unit tests drive it in virtual time
(``tests/relay/test_arm_switch.py``) and the backend (:mod:`relay.betaflight`) only
feeds it setpoints, one :meth:`ArmSwitch.tick` per RC frame and each fresh
MSP_STATUS_EX, and reads :attr:`ArmSwitch.switch_high` / :attr:`ArmSwitch.flying`.

Phases (Betaflight arms through a switch, with its own checks)::

    DISARMED --ARM setpoint, power < ARM_MAX_POWER, no FAILSAFE, nothing blocks--> ARM_LOW
    ARM_LOW  (switch low for ARM_LOW_FRAMES frames: ARM_SWITCH / NOT_DISARMED rules) --> ARM_HIGH
    ARM_HIGH (switch high) --STATUS_EX says armed--> ARMED   (LIST_CHECKER: ARMED)
             --ARM_CONFIRM_S without--> REFUSED (switch low; ARM_REFUSED, Betaflight's
               arming-disable flags as entries)
             --only ARM_SWITCH blocks--> ARM_LOW again (at most ARM_RETOGGLES times)
    any      --ARM clear--> DISARMED at once (the caller sends an RC frame now)
    REFUSED  --ARM clear--> DISARMED (a new arm request needs a new ARM edge)

What the controller *reports* never moves the switch low: an MSP_STATUS_EX
with the ARM bit clear while the relay flies is believed only after DISARM_CONFIRM_POLLS
consecutive polls (MSP v1 has an 8-bit XOR checksum), and even then it is logged
(DISARMED, with Betaflight's flags) and shown (``fc_armed`` false), while the switch
stays where the ground station asks: a controller that really disarmed itself cannot
re-arm with the switch held high (Betaflight's ARM_SWITCH rule), one that lied keeps
flying. Only a setpoint with ARM clear (the ground station's, or the relay watchdog's
LANDED) disarms. A disarm report that agrees with what the relay commands is believed
at once.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum

from shared.bf_arming import flag_codes, flag_names
from shared.ids import CheckerEvent
from shared.messages import ARM_MAX_POWER, Setpoint

log = logging.getLogger("relay.betaflight")

ARM_LOW_FRAMES = 5
"""RC frames with the switch low before it goes high (Betaflight needs > 3 to disarm,
and an ARM_SWITCH / NOT_DISARMED block clears on a low switch)."""
ARM_CONFIRM_S = 2.0
"""Switch high this long without Betaflight reporting ARMED: the arm is refused (the
ground station waits 3 s for ARMED)."""
ARM_RETOGGLES = 2
"""Within ARM_CONFIRM_S, the switch goes low and high again at most this often when
Betaflight's only block is ARM_SWITCH (see :meth:`ArmSwitch._only_arm_switch`)."""
ARM_STATUS_SETTLE_S = 0.15
"""A status read this soon after the switch went high may predate Betaflight seeing it."""
DISARM_CONFIRM_POLLS = 3
"""Consecutive MSP_STATUS_EX with the ARM bit clear before a disarm the relay did not
command is believed (0.3 s at 10 Hz polls)."""


class ArmPhase(Enum):
    DISARMED = "disarmed"
    ARM_LOW = "arm_low"
    ARM_HIGH = "arm_high"
    ARMED = "armed"
    REFUSED = "refused"


@dataclass(frozen=True, slots=True)
class Report:
    """One MSP_STATUS_EX as the machine needs it."""

    armed: bool
    arming_disable_flags: int
    arming_flag_count: int

    def flag_names(self) -> list[str]:
        return flag_names(self.arming_disable_flags, self.arming_flag_count)


class ArmSwitch:
    """Pure, clock-injected arming state machine (see the module doc).

    ``events`` collects LIST_CHECKER entries ``(now, code)`` for the caller to log (it
    drains the list); ``code`` is a :class:`~shared.ids.CheckerEvent` or one of
    Betaflight's arming-disable flags (``shared.bf_arming.flag_codes``)."""

    def __init__(self, now: float) -> None:
        self.phase = ArmPhase.DISARMED
        self.sp: Setpoint | None = None
        self.blocker: str | None = "settings not read yet"
        """Why an arm is refused before it starts (settings, identification); None: none."""
        self.blocker_code: int | None = None
        """A LIST_CHECKER code logged after that ARM_REFUSED (e.g. ``bf_arming.NO_BARO_CODE``)."""
        self.fc_armed: bool | None = None
        """What the controller reports, confirmed (None: not known since the link came up)."""
        self.last_refusal = ""
        self.events: list[tuple[float, int]] = []
        self.report: Report | None = None
        self.report_t = -math.inf
        self._disarm_reports = 0
        self._phase_frames = 0
        self._phase_t0 = now
        self._retoggles = 0
        self._arm_deadline = now

    # ---------------------------------------------------------------- outputs

    @property
    def switch_high(self) -> bool:
        return self.phase in (ArmPhase.ARM_HIGH, ArmPhase.ARMED)

    @property
    def flying(self) -> bool:
        """The RC frames carry the setpoint (armed and confirmed); otherwise the safe frame."""
        return self.phase == ArmPhase.ARMED and self.sp is not None and self.sp.armed

    # ---------------------------------------------------------------- inputs

    def setpoint(self, sp: Setpoint, now: float) -> bool:
        """A setpoint for the controller; True when an RC frame must go out now (a disarm,
        or the relay's level frame on entering FAILSAFE), not on the next tick."""
        # v3's HOLD (level, last throttle: PROTOCOL.md 8) is entered the same way
        entering = self.sp is None or self.sp.flags != sp.flags
        level = (sp.failsafe or sp.hold) and sp.armed and entering
        self.sp = sp
        if not sp.armed:
            if self.phase == ArmPhase.DISARMED:
                return False
            if self.phase in (ArmPhase.ARMED, ArmPhase.ARM_HIGH):
                log.info("disarm requested")
            self._set_phase(ArmPhase.DISARMED, now)
            return True  # a disarm is never delayed to the next tick
        if self.phase == ArmPhase.DISARMED:
            self._arm_request(sp, now)
        return level and self.phase == ArmPhase.ARMED

    def tick(self, now: float) -> None:
        """Advance by one RC frame (called just before each frame is built)."""
        self._phase_frames += 1
        if self.phase == ArmPhase.ARM_LOW and self._phase_frames >= ARM_LOW_FRAMES:
            self._set_phase(ArmPhase.ARM_HIGH, now, retoggle=self._retoggles > 0)
        elif self.phase == ArmPhase.ARM_HIGH:
            if self.fc_armed:
                log.info("armed (confirmed by MSP_STATUS_EX)")
                self._set_phase(ArmPhase.ARMED, now)
            elif now >= self._arm_deadline:
                self._refuse(
                    f"Betaflight did not arm within {ARM_CONFIRM_S:g} s: {self.flags(now)}",
                    now,
                    flags=True,
                )
            elif self._retoggles < ARM_RETOGGLES and self._only_arm_switch():
                self._retoggles += 1
                log.info("Betaflight blocks arming with ARM_SWITCH only: switch low and high again")
                self._set_phase(ArmPhase.ARM_LOW, now, retoggle=True)

    def status(self, rep: Report, now: float) -> None:
        """A fresh MSP_STATUS_EX (the first since the link came up when ``fc_armed`` is
        None: then an ARM report is carried on with, never a new ARMED entry)."""
        first = self.fc_armed is None
        self.report = rep
        self.report_t = now
        if rep.armed:
            self._disarm_reports = 0
            if first:
                self._first_armed(now)
            elif self.fc_armed is False:
                log.info("Betaflight reports ARMED")
                self.events.append((now, int(CheckerEvent.ARMED)))
            self.fc_armed = True
            return
        self._disarm_reports += 1
        if self.fc_armed is False:
            return
        commanded = self.phase not in (ArmPhase.ARMED, ArmPhase.ARM_HIGH)
        if commanded and first:
            self.fc_armed = False  # what the relay commands, from the first status on
            return
        if not commanded and self._disarm_reports < DISARM_CONFIRM_POLLS:
            return  # not believed yet: fc_armed keeps its value
        self.fc_armed = False
        self.events.append((now, int(CheckerEvent.DISARMED)))
        if self.phase == ArmPhase.ARMED:
            log.warning(
                "Betaflight reports DISARMED %s (%d polls in a row; %s): the arm switch stays"
                " high until the ground station disarms",
                "after the link came back" if first else "in flight",
                self._disarm_reports,
                self.flags(now),
            )
            self._log_flags(now)  # e.g. RUNAWAY or CRASH: why it did
        else:
            log.info("Betaflight reports DISARMED")

    def link_lost(self, now: float) -> None:
        """The serial link went down: what the controller reports is unknown."""
        if self.phase != ArmPhase.DISARMED:
            log.warning("serial link lost while %s", self.phase.value)
        self.fc_armed = None
        self.report = None
        self.report_t = -math.inf
        self._disarm_reports = 0

    # ---------------------------------------------------------------- queries

    def fresh_report(self, now: float, max_age_s: float) -> Report | None:
        if self.report is None or now - self.report_t > max_age_s:
            return None
        return self.report

    def flags(self, now: float, max_age_s: float = 0.5) -> str:
        rep = self.fresh_report(now, max_age_s)
        if rep is None:
            return "no status from the controller"
        names = rep.flag_names()
        return "arming disabled by " + " ".join(names) if names else "no arming-disable flag set"

    # ---------------------------------------------------------------- internals

    def _first_armed(self, now: float) -> None:
        """Betaflight is armed at (re)connection: a short USB glitch left it flying. The
        relay resumes when the ground station still asks for ARM (never a disarm in the
        air because the relay lost track)."""
        sp = self.sp
        if sp is not None and sp.armed and self.phase != ArmPhase.ARMED:
            log.warning("Betaflight is armed at (re)connection: resuming control")
            self._set_phase(ArmPhase.ARMED, now)

    def _arm_request(self, sp: Setpoint, now: float) -> None:
        why = None
        if sp.failsafe:
            why = "a FAILSAFE setpoint never arms"
        elif not sp.power < ARM_MAX_POWER:
            why = f"power {sp.power:.2f} >= {ARM_MAX_POWER}"
        elif self.blocker is not None:
            why = self.blocker
        if why is not None:
            self._refuse(why, now)
            if why is self.blocker and self.blocker_code is not None:
                self.events.append((now, self.blocker_code))
            return
        log.info("arming: switch low for %d frames, then high", ARM_LOW_FRAMES)
        self._set_phase(ArmPhase.ARM_LOW, now)

    def _refuse(self, why: str, now: float, flags: bool = False) -> None:
        """ARM_REFUSED in LIST_CHECKER; with ``flags``, followed by one entry per
        arming-disable flag Betaflight reports (``shared.bf_arming``), so the operator
        reads Betaflight's reasons, not only the relay's log."""
        log.warning("arm refused: %s", why)
        self.events.append((now, int(CheckerEvent.ARM_REFUSED)))
        if flags:
            self._log_flags(now)
        self.last_refusal = why
        self._set_phase(ArmPhase.REFUSED, now)

    def _log_flags(self, now: float) -> None:
        rep = self.fresh_report(now, 0.5)
        if rep is not None:
            for code in flag_codes(rep.arming_disable_flags, rep.arming_flag_count):
                self.events.append((now, code))

    def _set_phase(self, phase: ArmPhase, now: float, retoggle: bool = False) -> None:
        self.phase = phase
        self._phase_frames = 0
        self._phase_t0 = now
        if phase == ArmPhase.ARM_LOW and not retoggle:
            self._retoggles = 0
        if phase == ArmPhase.ARM_HIGH and not retoggle:
            self._arm_deadline = now + ARM_CONFIRM_S

    def _only_arm_switch(self) -> bool:
        """Betaflight's only arming block is ARM_SWITCH, in a status read after the switch
        went high: another flag was set for a moment while the switch was high (RXLOSS
        in an RC gap, LOAD on a busy SITL), which latches ARM_SWITCH until the switch is
        seen low; a pilot would flick the switch again."""
        rep = self.report
        if rep is None or self.report_t < self._phase_t0 + ARM_STATUS_SETTLE_S:
            return False
        return rep.flag_names() == ["ARM_SWITCH"]
