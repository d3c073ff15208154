"""The pure watchdog state machine in virtual time (PROTOCOL.md section 7)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from relay.watchdog import DISARM, Watchdog, WatchdogConfig
from shared.ids import RelayState, SetpointFlag
from shared.messages import Setpoint

ARM = int(SetpointFlag.ARM)
ARM_FS = int(SetpointFlag.ARM | SetpointFlag.FAILSAFE)
CFG = WatchdogConfig(link_timeout_s=0.5, failsafe_power=0.3, failsafe_duration_s=10.0)


def state(wd: Watchdog) -> RelayState:
    return wd.state  # a call, so that mypy does not narrow the state across calls


def run(wd: Watchdog, t0: float, t1: float, step: float = 0.01) -> list[tuple[float, Setpoint]]:
    """Poll every ``step`` from t0 to t1, as a driver would; collect what the relay writes."""
    out = []
    n = round((t1 - t0) / step)
    for i in range(n + 1):
        t = t0 + i * step
        sp = wd.poll(t)
        if sp is not None:
            out.append((t, sp))
    return out


def fly(wd: Watchdog, t0: float, seconds: float, sp: Setpoint) -> float:
    """The ground station at 10 Hz; returns the time of the last setpoint."""
    t = t0
    for k in range(round(seconds * 10)):
        t = t0 + k * 0.1
        assert wd.poll(t) is None
        assert wd.setpoint(sp, t) == sp
    return t


def test_waiting_until_heard_then_linked() -> None:
    wd = Watchdog(CFG, 0.0)
    assert state(wd) == RelayState.WAITING
    assert wd.deadline() == float("inf")
    assert run(wd, 0, 5) == []
    wd.heard(5.0)
    assert state(wd) == RelayState.LINKED


def test_silence_while_disarmed_returns_to_waiting_and_writes_nothing() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 2.0, Setpoint(0.0, flags=0))
    assert run(wd, last, last + 0.49) == []
    assert state(wd) == RelayState.LINKED
    assert run(wd, last + 0.5, last + 20) == []
    assert state(wd) == RelayState.WAITING
    assert wd.failsafe_count == 0


def test_failsafe_values_rate_and_landing() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 3.0, Setpoint(0.55, 4.0, -2.0, 123.0, ARM))
    out = run(wd, last, last + 12.0, step=0.001)
    assert wd.failsafe_count == 1
    t_fs = out[0][0]
    assert t_fs == pytest.approx(last + 0.5, abs=0.0011)
    fs = [(t, s) for t, s in out if s.flags == ARM_FS]
    disarm = [(t, s) for t, s in out if s.flags == 0]
    assert len(fs) == 100  # 10 s at 10 Hz
    for i, (t, s) in enumerate(fs):
        assert t == pytest.approx(t_fs + i * 0.1, abs=0.0011)
        # power = the last commanded one (the controller's hover hint; PROTOCOL.md 7)
        assert s.power == 0.55 and s.angle_x == 0 and s.angle_y == 0 and s.angle_z == 123.0
    assert disarm[0][0] == pytest.approx(t_fs + 10.0, abs=0.0011)
    assert all(s == DISARM for _, s in disarm)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(disarm)]
    assert all(g == pytest.approx(0.1, abs=0.0011) for g in gaps)
    assert state(wd) == RelayState.LANDED
    assert wd.transitions[(RelayState.LINKED, RelayState.FAILSAFE)] == 1
    assert wd.transitions[(RelayState.FAILSAFE, RelayState.LANDED)] == 1
    assert [e.new for e in wd.events] == [
        RelayState.LINKED,
        RelayState.FAILSAFE,
        RelayState.LANDED,
    ]


def test_failsafe_power_is_min_of_last_and_limit() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.1, 0.0, 0.0, -45.0, ARM))
    _t, sp = run(wd, last, last + 1)[0]
    assert sp.power == 0.1 and sp.angle_z == -45.0 and sp.flags == ARM_FS


def test_schedule_stays_on_the_grid_when_polled_late() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.4, flags=ARM))
    start = last + 0.5
    assert wd.poll(start) is not None
    assert wd.poll(start + 0.35) is not None  # late by several ticks: one setpoint
    assert wd.deadline() == pytest.approx(start + 0.4)


def test_three_consecutive_setpoints_hand_control_back() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.4, flags=ARM))
    run(wd, last, last + 2.0)
    assert state(wd) == RelayState.FAILSAFE
    gs = Setpoint(0.35, 0.0, 0.0, 10.0, ARM)
    t = last + 2.0
    assert wd.setpoint(gs, t) is None
    assert wd.setpoint(gs, t + 0.1) is None
    assert state(wd) == RelayState.FAILSAFE
    assert wd.setpoint(gs, t + 0.2) == gs
    assert state(wd) == RelayState.LINKED
    assert wd.poll(t + 0.25) is None


def test_a_gap_restarts_the_count() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.4, flags=ARM))
    run(wd, last, last + 1.0)
    gs = Setpoint(0.3, flags=ARM)
    t = last + 1.0
    assert wd.setpoint(gs, t) is None
    assert wd.setpoint(gs, t + 0.1) is None
    assert wd.setpoint(gs, t + 0.7) is None  # gap > link_timeout: count starts at 1
    assert wd.setpoint(gs, t + 0.8) is None
    assert state(wd) == RelayState.FAILSAFE
    assert wd.setpoint(gs, t + 0.9) == gs


def test_landed_repeats_disarm_and_recovers_only_after_three() -> None:
    cfg = WatchdogConfig(link_timeout_s=0.5, failsafe_power=0.3, failsafe_duration_s=1.0)
    wd = Watchdog(cfg, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.6, flags=ARM))
    out = run(wd, last, last + 5.0)
    assert state(wd) == RelayState.LANDED
    assert out[-1][1] == DISARM
    assert not wd.armed
    gs = Setpoint(0.0, flags=ARM)
    t = last + 5.0
    assert wd.setpoint(gs, t) is None
    assert wd.poll(t + 0.05) in (None, DISARM)
    assert state(wd) == RelayState.LANDED
    assert wd.setpoint(gs, t + 0.1) is None
    assert wd.setpoint(gs, t + 0.2) == gs
    assert state(wd) == RelayState.LINKED
    assert wd.armed
    # Silence again: FAILSAFE again, counted twice.
    run(wd, t + 0.2, t + 1.0)
    assert state(wd) == RelayState.FAILSAFE and wd.failsafe_count == 2


def test_other_datagrams_do_not_feed_the_watchdog() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.4, flags=ARM))
    for k in range(10):
        wd.heard(last + 0.05 * k)  # HELLO, requests: not setpoints
    assert run(wd, last, last + 0.6)
    assert state(wd) == RelayState.FAILSAFE


def test_zero_failsafe_duration_disarms_at_once() -> None:
    cfg = WatchdogConfig(link_timeout_s=0.5, failsafe_power=0.3, failsafe_duration_s=0.0)
    wd = Watchdog(cfg, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.4, flags=ARM))
    out = run(wd, last, last + 1)
    assert out[0][1] == DISARM and state(wd) == RelayState.LANDED
    assert wd.failsafe_count == 1


def test_disarm_in_failsafe_is_forwarded_at_once_and_lands() -> None:
    wd = Watchdog(CFG, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.5, 0.0, 0.0, 30.0, ARM))
    run(wd, last, last + 1.0)
    assert state(wd) == RelayState.FAILSAFE
    t = last + 1.0
    kill = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
    assert wd.setpoint(kill, t) == kill  # the first one, not the third
    assert state(wd) == RelayState.LANDED
    assert not wd.armed
    out = run(wd, t, t + 1.0)
    assert out and all(s == DISARM for _, s in out)  # no failsafe setpoint after a disarm
    assert wd.events[-1].reason == "disarm from the ground station"
    # ARM setpoints are still held back by the hysteresis: 3 in a row hand control back.
    gs = Setpoint(0.0, flags=ARM)
    assert wd.setpoint(gs, t + 1.05) is None
    assert wd.setpoint(gs, t + 1.15) is None
    assert state(wd) == RelayState.LANDED
    assert wd.setpoint(gs, t + 1.25) == gs
    assert state(wd) == RelayState.LINKED


def test_disarm_in_landed_is_forwarded_at_once() -> None:
    cfg = WatchdogConfig(link_timeout_s=0.5, failsafe_power=0.3, failsafe_duration_s=0.5)
    wd = Watchdog(cfg, 0.0)
    last = fly(wd, 0.0, 1.0, Setpoint(0.5, flags=ARM))
    run(wd, last, last + 3.0)
    assert state(wd) == RelayState.LANDED
    kill = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
    assert wd.setpoint(kill, last + 3.0) == kill
    assert state(wd) == RelayState.LANDED


@given(
    st.lists(
        st.tuples(
            st.floats(0.0, 2.0),  # time step
            st.sampled_from(["poll", "heard", "sp_armed", "sp_disarmed"]),
            st.floats(0.0, 1.0),  # power
            st.floats(-180.0, 180.0),  # heading
        ),
        max_size=60,
    )
)
def test_invariants_under_any_sequence(steps: list[tuple[float, str, float, float]]) -> None:
    wd = Watchdog(CFG, 0.0)
    t = 0.0
    last_gs: Setpoint | None = None
    for dt, action, power, heading in steps:
        t += dt
        if action == "poll":
            sp = wd.poll(t)
            if sp is not None:
                # The relay only ever writes failsafe or disarm setpoints ...
                assert sp == DISARM or sp.flags == ARM_FS
                if sp.flags == ARM_FS:
                    # ... level, never stronger than the pilot's last (the controller's
                    # hover hint: it lands itself, PROTOCOL.md 7).
                    assert sp.angle_x == 0 and sp.angle_y == 0
                    assert last_gs is not None and sp.power <= last_gs.power
                    assert sp.angle_z == last_gs.angle_z
        elif action == "heard":
            wd.heard(t)
        else:
            flags = ARM if action == "sp_armed" else 0
            msg = Setpoint(power, 0.0, 0.0, heading, flags)
            out = wd.setpoint(msg, t)
            if not flags:
                assert out == msg  # a disarm is forwarded at once, in every state
            if out is not None:
                assert out == msg
                last_gs = msg
        if state(wd) == RelayState.WAITING:
            assert not wd.armed
