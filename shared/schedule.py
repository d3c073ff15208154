"""Periodic work on an absolute schedule: deadline k = start + k * period.

A tick that comes late is run once, late; the ticks it overran are skipped (never
burst to catch up), so a 10 Hz stream stays 10 Hz for hours and never floods the
link after a stall. Lateness of every tick is recorded for the cadence bench.

The one absolute-schedule loop of the suite: the ground station's streams (setpoints,
telemetry, housekeeping, truth feed, joystick/keyboard ticks), the relay's RELAY_STATUS and
systemd watchdog pings, the dashboard's broadcast, the Betaflight backend's 50 Hz RC and
10 Hz polls (``relay/betaflight.py``). A first tick one period after the start
is ``offset_s=period_s``. Also the controller's real-time runner (``onboard/realtime.py``)
and the client's rejoin keeper, whose tick is a coroutine (it awaits a handshake round):
a tick that returns an awaitable is awaited before the next deadline is looked at, and
the deadlines it overran are skipped like any other late tick's.

A late tick still yields to the event loop first (``sleep(0)``): a schedule whose ticks
always overrun can never starve the loop's I/O.
"""

from __future__ import annotations

import asyncio
import inspect
import math
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

JITTER_SAMPLES = 100_000


@dataclass
class ScheduleStats:
    ticks: int = 0
    skipped: int = 0
    lateness_s: deque[float] = field(default_factory=lambda: deque(maxlen=JITTER_SAMPLES))


TickFn = Callable[[int], bool | Awaitable[bool]]
"""Called with the tick index k; return (or, a coroutine, resolve to) False to stop the
schedule."""


class Periodic:
    """Runs ``tick(k)`` at ``start + k * period`` until it returns False or is cancelled."""

    def __init__(self, period_s: float, tick: TickFn, offset_s: float = 0.0) -> None:
        if period_s <= 0:
            raise ValueError("period must be > 0")
        self.period_s = period_s
        self.offset_s = offset_s
        self._tick = tick
        self.stats = ScheduleStats()
        self.start: float | None = None

    async def run(self, start: float | None = None) -> None:
        loop = asyncio.get_running_loop()
        self.start = (loop.time() if start is None else start) + self.offset_s
        k = 0
        while True:
            deadline = self.start + k * self.period_s
            delay = deadline - loop.time()
            # late or not, give the loop a turn (a late tick must not starve it)
            await asyncio.sleep(delay if delay > 0 else 0)
            now = loop.time()
            late = now - deadline
            if late >= self.period_s:
                # Overran one or more deadlines: skip to the latest one passed, no burst.
                skip = math.floor(late / self.period_s)
                k += skip
                self.stats.skipped += skip
                late -= skip * self.period_s
            self.stats.lateness_s.append(late)
            self.stats.ticks += 1
            going = self._tick(k)
            if inspect.isawaitable(going):
                going = await going
            if not going:
                return
            k += 1
