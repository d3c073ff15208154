"""Suite-wide settings.

Hypothesis profiles: ``ci`` (chosen when CI is set) runs the full budget of
generated inputs, at least 100,000 across the protocol fuzz tests; ``dev``
runs a tenth of it. Both are derandomized: the same inputs every run, so a
green run stays green. (A 16-bit CRC lets a corrupted frame through with
probability 2**-16; with random seeds that is a rare flake, not a bug: see
docs/PROTOCOL.md "Integrity".)
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "dev",
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci" if os.environ.get("CI") else os.environ.get("HYPOTHESIS_PROFILE", "dev"))


# ---------------------------------------------------------------------- leak check

LEAK_GRACE_ITERATIONS = 20
"""Loop iterations a test's clean-up may still need (cancelled tasks finishing)."""
LEAK_GRACE_S = 2.0
"""How long tasks still finishing their clean-up (a WebSocket closing, a handler returning)
are awaited before they count as leaked: on the loaded machine that takes real time."""


def _closed_ws_heartbeat(h: asyncio.TimerHandle) -> bool:
    """aiohttp (3.14) re-arms a WebSocket's heartbeat when data arrives after the close
    cancelled it; the timer belongs to a closed socket and does nothing: not our leak."""
    owner = getattr(getattr(h, "_callback", None), "__self__", None)
    return type(owner).__name__ == "WebSocketResponse" and bool(getattr(owner, "closed", False))


def _leftovers(loop: asyncio.AbstractEventLoop) -> list[str]:
    me = asyncio.current_task()
    tasks = [t for t in asyncio.all_tasks(loop) if t is not me and not t.done()]
    scheduled: list[asyncio.TimerHandle] = getattr(loop, "_scheduled", [])
    timers = [h for h in scheduled if not h.cancelled() and not _closed_ws_heartbeat(h)]
    return [f"task {t.get_name()}: {t.get_coro()!r}" for t in tasks] + [
        f"timer {h!r}" for h in timers
    ]


@pytest.fixture(autouse=True)
async def no_leaked_tasks(request: pytest.FixtureRequest) -> AsyncIterator[None]:
    """Fail a test that leaves asyncio tasks or timers running when it (and its fixtures) end.

    Autouse fixtures are set up first and torn down last, so every other fixture (a
    dashboard, a simulator stack) has stopped by the time this looks. Tasks still
    finishing get LEAK_GRACE_S; a task that keeps running, or a live timer, fails the test.
    """
    yield
    loop = asyncio.get_running_loop()
    for _ in range(LEAK_GRACE_ITERATIONS):
        if not _leftovers(loop):
            return
        await asyncio.sleep(0)
    me = asyncio.current_task()
    finishing = [t for t in asyncio.all_tasks(loop) if t is not me and not t.done()]
    if finishing:  # synchronise on the tasks themselves, not on a sleep
        await asyncio.wait(finishing, timeout=LEAK_GRACE_S)
    left = _leftovers(loop)
    if not left:
        return
    for t in asyncio.all_tasks(loop):
        if t is not asyncio.current_task():
            t.cancel()
    pytest.fail("left running after the test: " + "; ".join(left[:5]), pytrace=False)
