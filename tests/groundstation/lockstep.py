"""An event loop on a virtual clock, for lockstep tests of the ground station's schedules.

Real sockets still work (loopback delivers at once): each turn polls the real selector
without blocking, and when nothing is ready the clock jumps straight to the next timer.
A 15 s flight runs in a fraction of a second, deterministically.
"""

from __future__ import annotations

import asyncio
import selectors
from typing import Any


class _Selector(selectors.DefaultSelector):
    def __init__(self) -> None:
        super().__init__()
        self.clock = 0.0

    def select(self, timeout: float | None = None) -> list[tuple[Any, int]]:
        ready = super().select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:  # no timer at all: really wait for I/O
            return super().select(1.0)
        self.clock += timeout
        return []


class LockstepLoop(asyncio.SelectorEventLoop):
    def __init__(self) -> None:
        self._vsel = _Selector()
        super().__init__(self._vsel)

    def time(self) -> float:
        return self._vsel.clock
