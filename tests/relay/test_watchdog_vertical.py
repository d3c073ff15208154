"""The relay's watchdog treats SETPOINT_V (protocol v3) as a setpoint (PROTOCOL.md 7, 8)."""

from __future__ import annotations

from relay.serial_link import is_quadlink_disarm
from relay.watchdog import Watchdog
from shared.ids import Cmd, RelayState, SetpointFlag, VerticalMode
from shared.messages import Setpoint, encode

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


def test_a_setpoint_v_with_arm_clear_is_a_disarm_for_the_serial_queue() -> None:
    """The serial queue writes a disarm before everything queued: a SETPOINT_V without
    ARM disarms the controller as a SETPOINT does, so it counts as one."""
    assert is_quadlink_disarm(encode(Setpoint(0.0)))
    assert is_quadlink_disarm(encode(Setpoint(1.0, mode=VerticalMode.HEIGHT, target=2.0)))
    assert not is_quadlink_disarm(encode(Setpoint(1.0, 0, 0, 0, ARM, VerticalMode.CLIMB, 1.0)))
    assert not is_quadlink_disarm(encode(Setpoint(0.0, flags=ARM)))
