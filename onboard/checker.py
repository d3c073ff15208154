"""LIST_CHECKER: a bounded log of real events, with the project's event codes.

Each entry is ``(time_ms, module, code)``, ``time_ms`` counted from controller
start (or the last RESET). The log keeps the newest :data:`CHECKER_CAPACITY`
entries; LIST_CHECKER returns them oldest first and does not clear them.
Events that can repeat at loop rate (saturation, bad frames) are logged on
their first occurrence and then at most once per :data:`REPEAT_INTERVAL_S`
per (module, code); the full counts are in :attr:`Checker.counts`.
"""

from __future__ import annotations

from collections import Counter, deque
from enum import IntEnum

from shared.ids import Module

CHECKER_CAPACITY = 64
REPEAT_INTERVAL_S = 1.0


class Event(IntEnum):
    """Event codes (u16) of LIST_CHECKER entries; docs/ONBOARD.md lists them."""

    ARMED = 1
    """ATTITUDE_CTRL: armed on an ARM setpoint with power < 0.05."""
    DISARMED = 2
    """ATTITUDE_CTRL: disarmed by a setpoint with ARM clear."""
    ARM_REFUSED = 3
    """ATTITUDE_CTRL: ARM setpoint refused (power >= 0.05, FAILSAFE set, module disabled)."""
    WATCHDOG_FIRED = 4
    """CONNECTION: no SETPOINT for watchdog_timeout while armed: levelling, descending."""
    WATCHDOG_DISARMED = 5
    """CONNECTION: failsafe_duration elapsed: disarmed."""
    WATCHDOG_CLEARED = 6
    """CONNECTION: SETPOINTs came back during the failsafe descent."""
    GYRO_SATURATED = 7
    """MPU6050: a gyro axis at full scale."""
    ACCEL_SATURATED = 8
    """MPU6050: an accelerometer axis at full scale."""
    BAD_FRAME = 9
    """CONNECTION: bytes rejected by the frame decoder (bad length, crc, truncated)."""
    BAD_REQUEST = 10
    """CONNECTION: a frame answered with UNKNOWN_CMD or BAD_ARGS, or a bad SETPOINT dropped."""
    REFUSED_COMMAND = 11
    """CONNECTION: a command refused with NOT_ALLOWED or MODULE_DISABLED."""
    RELAY_CMD_IGNORED = 12
    """CONNECTION: a relay-level command (0x20..0x2F) arrived on serial and was ignored."""
    RESET = 13
    """CONNECTION: RESET executed (the log restarts with this entry)."""
    BENCH_OUTPUT_TIMEOUT = 14
    """PWM_OUT: bench OUTPUT not repeated within watchdog_timeout: motors stopped."""
    CONFIG_CHANGED = 15
    """CONFIG_PARAM: a SET_CONFIG was applied."""
    LANDED_DISARMED = 16
    """ATTITUDE_CTRL: failsafe descent ended on the ground (touchdown, or already down)."""


_RATE_LIMITED = frozenset(
    {Event.GYRO_SATURATED, Event.ACCEL_SATURATED, Event.BAD_FRAME, Event.BAD_REQUEST}
)


class Checker:
    def __init__(self, capacity: int = CHECKER_CAPACITY) -> None:
        self.entries: deque[tuple[int, int, int]] = deque(maxlen=capacity)
        self.counts: Counter[Event] = Counter()
        self._last: dict[tuple[int, int], float] = {}

    def clear(self) -> None:
        self.entries.clear()
        self.counts.clear()
        self._last.clear()

    def log(self, t: float, module: Module, event: Event) -> None:
        """Record ``event`` of ``module`` at time ``t`` (s since start)."""
        self.counts[event] += 1
        if event in _RATE_LIMITED:
            key = (int(module), int(event))
            last = self._last.get(key)
            if last is not None and t - last < REPEAT_INTERVAL_S:
                return
            self._last[key] = t
        ms = max(0, min(0xFFFFFFFF, int(t * 1000.0)))
        self.entries.append((ms, int(module), int(event)))

    def log_code(self, t: float, module: Module, code: int) -> None:
        """Record a code that is not one of :class:`Event` (the relay's Betaflight backend
        passes Betaflight's arming-disable flags on this way: ``shared.bf_arming``)."""
        ms = max(0, min(0xFFFFFFFF, int(t * 1000.0)))
        self.entries.append((ms, int(module), code & 0xFFFF))
