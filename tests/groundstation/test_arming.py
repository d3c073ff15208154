"""The pure part of the arming check: which LIST_CHECKER entries confirm arming."""

from __future__ import annotations

from groundstation.admin import checker_event_name
from groundstation.flight import arm_state, new_entries, refusal_message, refusal_reasons
from shared import bf_arming
from shared.checker import Event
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


def test_betaflight_flags_after_arm_refused_name_betaflight_reasons() -> None:
    """The relay's Betaflight backend logs one entry per arming-disable flag after its
    ARM_REFUSED (shared.bf_arming); the operator's line names them with advice."""
    base = e(5, Event.DISARMED)
    codes = bf_arming.flag_codes((1 << 9) | (1 << 12), 29)  # BOOTGRACE, CALIB
    log = (base, e(10, Event.ARM_REFUSED), *(CheckerEntry(10, A, c) for c in codes))
    assert arm_state(log, base) == (None, True)  # the flag entries change nothing else
    reasons = refusal_reasons(log, base)
    assert reasons == ["BOOTGRACE", "CALIB"]
    msg = refusal_message(True, True, reasons)
    assert "Betaflight refused to arm" in msg and "BOOTGRACE CALIB" in msg, msg
    assert "wait" in msg and "keep the vehicle still" in msg, msg
    assert refusal_reasons(log, log[-1]) == []  # only entries after the baseline


def test_flag_codes_round_trip_and_arm_switch_is_the_top_bit() -> None:
    for i, name in enumerate(bf_arming.ARMING_DISABLE_NAMES[:-1]):
        (code,) = bf_arming.flag_codes(1 << i, 29)
        assert bf_arming.flag_name(code) == name
        assert bf_arming.event_name(code) == f"BF_{name}"
        assert bf_arming.is_flag_code(code) and code >= 0x100
    # ARM_SWITCH is the highest bit of the count the firmware reports (4.4 has 25 flags)
    assert bf_arming.flag_names(1 << 24, 25) == ["ARM_SWITCH"]
    assert bf_arming.flag_names(1 << 30, 29) == ["FLAG30"]
    assert bf_arming.flag_name(int(Event.ARMED)) is None
    assert checker_event_name(bf_arming.flag_codes(1 << 2)[0]) == "BF_RXLOSS"
    assert checker_event_name(int(Event.ARM_REFUSED)) == "ARM_REFUSED"
    assert checker_event_name(0x7777) == str(0x7777)
