"""The watchdog's two stages in v3 sessions (PROTOCOL.md 8), pure, in virtual time:
HOLD after link_timeout, resume at once, FAILSAFE after hold_timeout, disarm at once,
nothing to hold on the ground or during an abort, a v2 takeover during a hold."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from relay.watchdog import DISARM, Watchdog, WatchdogConfig
from shared.ids import RelayState, SetpointFlag
from shared.messages import Setpoint
from tests.relay.test_watchdog import fly, run, state

ARM = int(SetpointFlag.ARM)
ARM_HOLD = int(SetpointFlag.ARM | SetpointFlag.HOLD)
ARM_FS = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)
CFG = WatchdogConfig(
    link_timeout_s=0.5, failsafe_power=0.3, failsafe_duration_s=10.0, hold_timeout_s=3.0
)
FLY = Setpoint(0.55, 4.0, -3.0, 30.0, ARM)


def v3() -> Watchdog:
    wd = Watchdog(CFG, 0.0)
    assert wd.set_two_stage(True, 0.0) is None
    return wd


def test_hold_after_link_timeout_at_10_hz_level_last_power_and_heading() -> None:
    wd = v3()
    last = fly(wd, 0.0, 2.0, FLY)
    assert run(wd, last, last + 0.49) == []
    out = run(wd, last + 0.5, last + 1.5)
    assert state(wd) == RelayState.HOLD and wd.hold_count == 1 and wd.failsafe_count == 0
    assert out[0][0] == pytest.approx(last + 0.5)
    assert all(sp == Setpoint(0.55, 0.0, 0.0, 30.0, ARM_HOLD) for _, sp in out)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(out)]
    assert all(g == pytest.approx(0.1) for g in gaps)
    assert wd.hold_s(last + 1.5) == pytest.approx(1.0)


def test_a_fresh_setpoint_resumes_control_at_once() -> None:
    wd = v3()
    last = fly(wd, 0.0, 1.0, FLY)
    run(wd, last, last + 1.2)
    assert state(wd) == RelayState.HOLD
    back = Setpoint(0.6, 2.0, 0.0, 30.0, ARM)
    assert wd.setpoint(back, last + 1.2) == back  # the first one, no hysteresis
    assert state(wd) == RelayState.LINKED
    assert wd.hold_s(last + 5.0) == pytest.approx(0.7)  # the hold's length, kept
    assert run(wd, last + 1.2, last + 1.69) == []  # and a second hold only after link_timeout
    assert wd.poll(last + 1.7) is not None and wd.hold_count == 2


def test_hold_becomes_failsafe_after_hold_timeout_then_v2_rules() -> None:
    wd = v3()
    last = fly(wd, 0.0, 1.0, FLY)
    out = run(wd, last, last + 0.5 + 3.0 + 0.35)
    fs_start = last + 0.5 + 3.0
    holds = [t for t, sp in out if sp.flags == ARM_HOLD]
    failsafes = [(t, sp) for t, sp in out if sp.flags == ARM_FS]
    assert state(wd) == RelayState.FAILSAFE and wd.failsafe_count == 1
    assert max(holds) < fs_start
    assert failsafes[0][0] == pytest.approx(fs_start)
    assert failsafes[0][1] == Setpoint(0.55, 0.0, 0.0, 30.0, ARM_FS)
    assert wd.hold_s(fs_start + 1.0) == pytest.approx(3.0)
    # stage 2 is today's FAILSAFE: three consecutive setpoints to get control back
    t = fs_start + 0.4
    assert wd.setpoint(FLY, t) is None
    assert wd.setpoint(FLY, t + 0.1) is None
    assert wd.setpoint(FLY, t + 0.2) == FLY and state(wd) == RelayState.LINKED


def test_a_disarm_during_a_hold_goes_through_at_once() -> None:
    wd = v3()
    last = fly(wd, 0.0, 1.0, FLY)
    run(wd, last, last + 0.8)
    assert state(wd) == RelayState.HOLD
    assert wd.setpoint(DISARM, last + 0.85) == DISARM
    assert not wd.armed and state(wd) == RelayState.LINKED
    assert run(wd, last + 0.85, last + 10) == []  # nothing armed after it
    assert state(wd) == RelayState.WAITING


def test_nothing_to_hold_on_the_ground_or_during_an_abort() -> None:
    for sp in (Setpoint(0.0, 0.0, 0.0, 10.0, ARM), Setpoint(0.4, 0.0, 0.0, 10.0, ARM_FS)):
        wd = v3()
        last = fly(wd, 0.0, 1.0, sp)
        out = run(wd, last, last + 0.6)
        assert state(wd) == RelayState.FAILSAFE and wd.hold_count == 0
        assert out[0][1].failsafe


def test_v2_session_keeps_one_stage() -> None:
    wd = Watchdog(CFG, 0.0)  # two_stage off: a v2 session
    last = fly(wd, 0.0, 1.0, FLY)
    out = run(wd, last, last + 0.6)
    assert state(wd) == RelayState.FAILSAFE and wd.hold_count == 0
    assert out[0][1].flags == ARM_FS


def test_a_v2_takeover_during_a_hold_is_failsafe_at_once() -> None:
    wd = v3()
    last = fly(wd, 0.0, 1.0, FLY)
    run(wd, last, last + 1.0)
    sp = wd.set_two_stage(False, last + 1.0)
    assert sp is not None and sp.flags == ARM_FS
    assert state(wd) == RelayState.FAILSAFE
    assert wd.setpoint(FLY, last + 1.1) is None  # the v2 hysteresis


def test_polled_late_the_stages_keep_their_absolute_times() -> None:
    wd = v3()
    last = fly(wd, 0.0, 1.0, FLY)
    sp = wd.poll(last + 4.2)  # the first poll after the whole hold
    assert sp is not None and sp.flags == ARM_FS and state(wd) == RelayState.FAILSAFE
    assert wd.hold_s(last + 4.2) == pytest.approx(3.0)
    assert wd.deadline() == pytest.approx(last + 4.3)


@given(gaps=st.lists(st.floats(0.0, 6.0), min_size=1, max_size=12))
def test_disarm_is_never_held_back_and_failsafe_only_after_the_whole_hold(
    gaps: list[float],
) -> None:
    wd = v3()
    t = fly(wd, 0.0, 1.0, FLY)
    for gap in gaps:
        end = t + gap
        for at, sp in run(wd, t, end, step=0.05):
            if sp.failsafe:
                assert at - t >= 0.5 + 3.0 - 1e-6 or wd.failsafe_count > 0
        t = end
        if state(wd) in (RelayState.LINKED, RelayState.HOLD):
            assert wd.setpoint(FLY, t) == FLY  # stage 1 never holds a setpoint back
    assert wd.setpoint(DISARM, t + 0.01) == DISARM
