"""Fixtures for the dashboard tests: a started Dashboard, a synthetic 20 Hz flight."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from playwright.async_api import Browser, async_playwright

from groundstation.dashboard import Dashboard
from tests.dashboard.synth import RATE_HZ, start_record, tick_records

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


def require_chromium() -> None:
    """Skip where the machine has no Chromium; in CI a missing Chromium is a failure."""
    if CHROMIUM.exists():
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true but {CHROMIUM} is missing: .ci/run must install Debian's chromium")
    pytest.skip(f"browser tests need Debian's chromium at {CHROMIUM} (apt-get install chromium)")


@pytest.fixture
async def dash() -> AsyncIterator[Dashboard]:
    d = Dashboard("127.0.0.1", 0)
    await d.start()
    try:
        yield d
    finally:
        await d.stop()


@dataclass
class Flight:
    """A synthetic flight published on an absolute 20 Hz schedule, with timing stats."""

    dash: Dashboard
    rate_hz: float = RATE_HZ
    k: int = 0
    publish_s: list[float] = field(default_factory=list)
    lateness_s: list[float] = field(default_factory=list)
    state: str = "LINKED"
    extra: Callable[[int], list[dict[str, Any]]] | None = None

    async def run(self, seconds: float | None = None) -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        first = self.k
        while seconds is None or (self.k - first) < seconds * self.rate_hz:
            records = tick_records(self.k, self.rate_hz, self.state)
            if self.extra is not None:
                records += self.extra(self.k)
            for r in records:
                t0 = time.perf_counter()
                self.dash.publish(r)
                self.publish_s.append(time.perf_counter() - t0)
            self.k += 1
            due = start + (self.k - first) / self.rate_hz
            await asyncio.sleep(max(0.0, due - loop.time()))
            self.lateness_s.append(loop.time() - due)

    def publish_now(self, record: dict[str, Any]) -> None:
        """Publish an extra record stamped with the flight's current time."""
        self.dash.publish({"t": self.k / self.rate_hz, "utc": "", **record})


@pytest.fixture
async def flight(dash: Dashboard) -> AsyncIterator[Flight]:
    """A flight publishing continuously in the background for the test's duration."""
    f = Flight(dash)
    dash.publish(start_record())
    task = asyncio.create_task(f.run())
    try:
        yield f
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.fixture
async def browser() -> AsyncIterator[Browser]:
    """A real headless Debian Chromium driven by Playwright (never `playwright install`)."""
    require_chromium()
    async with async_playwright() as pw:
        b = await pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            await b.close()
