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

from shared.ids import CheckerEvent, Module

CHECKER_CAPACITY = 64
REPEAT_INTERVAL_S = 1.0


Event = CheckerEvent
"""The event codes: one definition, :class:`shared.ids.CheckerEvent` (a wire fact)."""

__all__ = ["CHECKER_CAPACITY", "REPEAT_INTERVAL_S", "Checker", "Event"]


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
