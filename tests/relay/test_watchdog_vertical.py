"""The relay's watchdog treats SETPOINT_V (protocol v3) as a setpoint (PROTOCOL.md 7, 8)."""

from __future__ import annotations

from relay.watchdog import Watchdog
from shared.ids import Cmd, RelayState, SetpointFlag, VerticalMode
from shared.messages import Setpoint

from .test_watchdog import ARM, ARM_FS, CFG, fly, run, state


def test_a_climb_setpoint_feeds_the_watchdog_and_its_failsafe_is_a_v2_frame() -> None:
    wd = Watchdog(CFG, 0.0)
    sp = Setpoint(1.0, 5.0, 0.0, 30.0, ARM, VerticalMode.CLIMB, 0.5)
    last = fly(wd, 0.0, 2.0, sp)
    assert state(wd) == RelayState.LINKED and wd.armed and wd.last_setpoint == sp
    assert wd.poll(last + 0.4) is None  # fresh SETPOINT_Vs keep the link
    (_t, fs), *_ = run(wd, last + 0.45, last + 0.6)
    assert state(wd) == RelayState.FAILSAFE
    # level, heading kept, ARM|FAILSAFE, power = the last one (the loop's ceiling): the
    # controller's own descent, as a plain SETPOINT
    assert fs == Setpoint(1.0, 0.0, 0.0, 30.0, ARM_FS) and fs.cmd == Cmd.SETPOINT
    assert not fs.vertical and fs.flags & SetpointFlag.FAILSAFE
