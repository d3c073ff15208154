"""The Betaflight arm switch (relay/arm_switch.py) in virtual time: no sockets, no clock.

Each RC frame is one :meth:`ArmSwitch.tick` 20 ms apart; each poll one
:meth:`ArmSwitch.status` 100 ms apart, as the backend drives it."""

from __future__ import annotations

import pytest

from relay.arm_switch import (
    ARM_CONFIRM_S,
    ARM_LOW_FRAMES,
    DISARM_CONFIRM_POLLS,
    ArmPhase,
    ArmSwitch,
    Report,
)
from shared.bf_arming import flag_codes
from shared.ids import CheckerEvent, SetpointFlag
from shared.messages import Setpoint

ARM = int(SetpointFlag.ARM)
FAILSAFE = int(SetpointFlag.FAILSAFE)
TICK_S = 0.02
ARM_SWITCH_FLAG = 1 << 28  # ARM_SWITCH is the top of 29 flags (Betaflight 4.6)


def report(armed: bool, flags: int = 0) -> Report:
    return Report(armed, flags, 29)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def step(self, s: float = TICK_S) -> float:
        self.t += s
        return self.t


def phase(m: ArmSwitch) -> ArmPhase:
    """The phase, read through a call (mypy narrows ``m.phase`` across calls otherwise)."""
    return m.phase


def codes(m: ArmSwitch) -> list[int]:
    out = [c for _, c in m.events]
    m.events.clear()
    return out


def armed_machine() -> tuple[ArmSwitch, Clock]:
    """A machine that went DISARMED -> ARM_LOW -> ARM_HIGH -> ARMED."""
    c = Clock()
    m = ArmSwitch(c.t)
    m.blocker = None
    m.status(report(False), c.t)
    assert m.fc_armed is False and not codes(m)
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.t)
    assert phase(m) == ArmPhase.ARM_LOW and not m.switch_high
    for _ in range(ARM_LOW_FRAMES):
        m.tick(c.step())
    assert phase(m) == ArmPhase.ARM_HIGH and m.switch_high and not m.flying
    m.status(report(True), c.step(0.1))
    m.tick(c.step())
    assert phase(m) == ArmPhase.ARMED and m.flying
    assert codes(m) == [CheckerEvent.ARMED]
    return m, c


def test_arming_low_then_high_then_confirmed() -> None:
    armed_machine()


def test_arm_refusals_name_why() -> None:
    c = Clock()
    m = ArmSwitch(c.t)
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.t)
    assert phase(m) == ArmPhase.REFUSED and "settings not read" in m.last_refusal
    assert codes(m) == [CheckerEvent.ARM_REFUSED]
    m.setpoint(Setpoint(0.0, 0, 0, 0, 0), c.step())
    m.blocker = None
    m.setpoint(Setpoint(0.2, 0, 0, 0, ARM), c.step())
    assert phase(m) == ArmPhase.REFUSED and "power 0.20" in m.last_refusal
    # a refused arm needs a new ARM edge: more ARM setpoints stay refused
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.step())
    assert phase(m) == ArmPhase.REFUSED
    m.setpoint(Setpoint(0.0, 0, 0, 0, 0), c.step())
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM | FAILSAFE), c.step())
    assert "FAILSAFE" in m.last_refusal


def test_no_confirmation_refuses_with_betaflight_flags() -> None:
    c = Clock()
    m = ArmSwitch(c.t)
    m.blocker = None
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.t)
    rxloss = 1 << 2
    t_high = None
    while phase(m) != ArmPhase.REFUSED:
        m.tick(c.step())
        if phase(m) == ArmPhase.ARM_HIGH and t_high is None:
            t_high = c.t
        m.status(report(False, rxloss), c.t)
        assert c.t < 110
    assert t_high is not None and c.t - t_high == pytest.approx(ARM_CONFIRM_S, abs=TICK_S)
    assert codes(m) == [CheckerEvent.ARM_REFUSED, *flag_codes(rxloss, 29)]
    assert "RXLOSS" in m.last_refusal and not m.switch_high


def test_only_arm_switch_blocking_flicks_the_switch_again() -> None:
    c = Clock()
    m = ArmSwitch(c.t)
    m.blocker = None
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.t)
    for _ in range(ARM_LOW_FRAMES):
        m.tick(c.step())
    assert phase(m) == ArmPhase.ARM_HIGH
    m.status(report(False, ARM_SWITCH_FLAG), c.step(0.2))
    m.tick(c.step())
    assert phase(m) == ArmPhase.ARM_LOW  # low again, then high again
    for _ in range(ARM_LOW_FRAMES):
        m.tick(c.step())
    assert phase(m) == ArmPhase.ARM_HIGH


def test_disarm_setpoint_is_urgent_and_immediate() -> None:
    m, c = armed_machine()
    assert m.setpoint(Setpoint(0.0, 0, 0, 0, 0), c.step()) is True
    assert phase(m) == ArmPhase.DISARMED and not m.switch_high
    # the controller agreeing with a commanded disarm is believed at once
    m.status(report(False), c.step(0.1))
    assert m.fc_armed is False and codes(m) == [CheckerEvent.DISARMED]


def test_level_frame_is_urgent_once() -> None:
    m, c = armed_machine()
    assert m.setpoint(Setpoint(0.5, 5, 0, 0, ARM | FAILSAFE), c.step()) is True
    assert m.setpoint(Setpoint(0.5, 5, 0, 0, ARM | FAILSAFE), c.step()) is False
    assert m.setpoint(Setpoint(0.5, 5, 0, 0, ARM), c.step()) is False


def test_one_disarmed_report_in_flight_changes_nothing() -> None:
    """Issue 20.1: one bad MSP_STATUS_EX (8-bit XOR checksum) never disarms."""
    m, c = armed_machine()
    for _ in range(3):  # isolated lies between good reports
        for _ in range(DISARM_CONFIRM_POLLS - 1):
            m.status(report(False), c.step(0.1))
        m.status(report(True), c.step(0.1))
    assert m.fc_armed is True and m.phase == ArmPhase.ARMED and m.switch_high
    assert not codes(m)


def test_a_confirmed_disarm_report_is_shown_but_never_commanded() -> None:
    m, c = armed_machine()
    for _ in range(DISARM_CONFIRM_POLLS):
        m.status(report(False), c.step(0.1))
    assert m.fc_armed is False
    assert codes(m) == [CheckerEvent.DISARMED]
    # the switch stays high and the frames keep the setpoint until the ground station
    # disarms: a controller that lied keeps flying, one that disarmed cannot re-arm
    m.tick(c.step())
    assert phase(m) == ArmPhase.ARMED and m.switch_high and m.flying
    m.status(report(True), c.step(0.1))
    assert m.fc_armed is True and codes(m) == [CheckerEvent.ARMED]


def test_reconnect_resumes_armed_and_never_disarms_on_a_first_report() -> None:
    m, c = armed_machine()
    m.link_lost(c.step())
    assert m.fc_armed is None and m.phase == ArmPhase.ARMED
    m.status(report(True), c.step(0.5))
    assert phase(m) == ArmPhase.ARMED and m.fc_armed is True and not codes(m)
    m.link_lost(c.step())
    m.status(report(False), c.step(0.5))  # after a long outage: Betaflight's failsafe
    assert m.fc_armed is None and m.switch_high  # one report: not believed yet
    for _ in range(DISARM_CONFIRM_POLLS - 1):
        m.status(report(False), c.step(0.1))
    assert m.fc_armed is False and codes(m) == [CheckerEvent.DISARMED]
    assert m.switch_high  # the ground station disarms, the report does not
    m.setpoint(Setpoint(0.0, 0, 0, 0, 0), c.step())
    assert phase(m) == ArmPhase.DISARMED
    m.setpoint(Setpoint(0.0, 0, 0, 0, ARM), c.step())
    assert phase(m) == ArmPhase.ARM_LOW  # a new arm at zero power


def test_armed_at_connection_without_an_arm_request_stays_disarmed() -> None:
    c = Clock()
    m = ArmSwitch(c.t)
    m.blocker = None
    m.status(report(True), c.t)
    assert phase(m) == ArmPhase.DISARMED and not m.switch_high and m.fc_armed is True
