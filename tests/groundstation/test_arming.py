"""The pure part of the arming check: which LIST_CHECKER entries confirm arming."""

from __future__ import annotations

from groundstation.flight import arm_state, new_entries, refusal_message
from onboard.checker import Event
from shared.ids import Module
from shared.messages import CheckerEntry

A = int(Module.ATTITUDE_CTRL)


def e(ms: int, ev: Event) -> CheckerEntry:
    return CheckerEntry(ms, A, int(ev))


def test_only_entries_after_the_baseline_count() -> None:
    old = (e(10, Event.ARMED), e(20, Event.DISARMED))
    base = old[-1]
    assert new_entries(old, base) == ()
    assert arm_state(old, base) == (None, False)
    log = (*old, e(30, Event.ARM_REFUSED), e(40, Event.ARMED))
    assert arm_state(log, base) == (e(40, Event.ARMED), True)
    assert arm_state(log, None) == (e(40, Event.ARMED), True)  # no baseline: all entries


def test_an_armed_followed_by_a_disarm_is_not_armed() -> None:
    for off in (Event.DISARMED, Event.WATCHDOG_DISARMED, Event.RESET):
        log = (e(10, Event.ARMED), e(20, off))
        assert arm_state(log, None) == (None, False)


def test_baseline_rolled_out_of_the_bounded_log() -> None:
    base = e(5, Event.CONFIG_CHANGED)  # no longer in the log: by time
    log = (e(4, Event.ARMED), e(6, Event.ARM_REFUSED))
    assert new_entries(log, base) == (e(6, Event.ARM_REFUSED),)
    assert arm_state(log, base) == (None, True)


def test_messages_name_the_reason() -> None:
    assert "ARM_REFUSED" in refusal_message(True, True)
    assert "groundstation errors" in refusal_message(True, True)
    assert "no answer" in refusal_message(False, False)
    assert "did not arm" in refusal_message(False, True)


def test_controller_faults_after_the_confirming_armed() -> None:
    from groundstation.flight import controller_faults

    armed = CheckerEntry(1000, 5, Event.ARMED)
    fired = CheckerEntry(2000, 7, Event.WATCHDOG_FIRED)
    off = CheckerEntry(3500, 7, Event.WATCHDOG_DISARMED)
    other = CheckerEntry(2500, 2, Event.GYRO_SATURATED)
    assert controller_faults((armed,), armed) == (None, None)
    assert controller_faults((armed, fired, other), armed) == (fired, None)
    assert controller_faults((armed, fired, other, off), armed) == (fired, off)
    assert controller_faults((armed, fired, other, off), off) == (None, None)  # each once
