"""The page in a real headless Chromium (Debian's), driven by Playwright."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Any

import pytest
from playwright.async_api import Browser, Page

from groundstation.dashboard import Dashboard
from tests.dashboard.conftest import ARTIFACTS, Flight
from tests.dashboard.synth import event, start_record, tick_records

WAIT_MS = 8000
LAPTOP = {"width": 1400, "height": 900}
PHONE = {"width": 390, "height": 844}

# Pixels of the chart canvas that are close to the measured-series colour (#39c5ff).
COUNT_MEAS_PIXELS = """(id) => {
  const c = document.getElementById(id);
  const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  let n = 0;
  for (let i = 0; i < d.length; i += 4)
    if (Math.abs(d[i] - 57) < 40 && Math.abs(d[i + 1] - 197) < 40 && d[i + 2] > 200) n++;
  return n;
}"""


async def _open(browser: Browser, url: str, viewport: dict[str, int]) -> tuple[Page, list[str]]:
    page = await browser.new_page(viewport=viewport)  # type: ignore[arg-type]
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    await page.goto(url, timeout=WAIT_MS)
    await page.wait_for_function(
        "() => window.__dash && __dash.connected && __dash.byType.attitude > 5", timeout=WAIT_MS
    )
    return page, errors


async def _dash(page: Page) -> dict[str, Any]:
    d = await page.evaluate("JSON.parse(JSON.stringify(window.__dash))")
    assert isinstance(d, dict)
    return d


@pytest.fixture
async def flight_with_history(dash: Dashboard) -> AsyncIterator[Flight]:
    """25 s of flight already published (the page's snapshot), then live at 20 Hz."""
    dash.publish(start_record())
    dash.publish(event(0.0, "armed", "arm"))
    fl = Flight(dash)
    for k in range(500):
        for r in tick_records(k):
            dash.publish(r)
    fl.k = 500
    task = asyncio.create_task(fl.run())
    try:
        yield fl
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_page_updates_live_shows_failsafe_banner_and_survives_reload(
    browser: Browser, dash: Dashboard, flight_with_history: Flight
) -> None:
    flight = flight_with_history
    page, errors = await _open(browser, dash.url, LAPTOP)
    d0 = await _dash(page)
    horizon0 = await page.get_attribute("#horizon-world", "transform")
    compass0 = await page.get_attribute("#compass-card", "transform")
    chart0 = await page.evaluate("document.getElementById('chart-x').toDataURL()")
    shot0 = await page.locator("#horizon").screenshot()
    await page.wait_for_timeout(2000)
    d1 = await _dash(page)
    # Data keeps arriving (20 messages a second are sent; test_stream.py checks the rate
    # exactly, this bound leaves slack for a loaded machine).
    assert d1["messages"] - d0["messages"] >= 15, (d0, d1)
    assert d1["lastT"] > d0["lastT"]
    # The horizon and heading move, and are really drawn differently.
    assert await page.get_attribute("#horizon-world", "transform") != horizon0
    assert await page.get_attribute("#compass-card", "transform") != compass0
    assert await page.locator("#horizon").screenshot() != shot0
    # The charts redraw, with the measured line on them.
    assert await page.evaluate("document.getElementById('chart-x').toDataURL()") != chart0
    for cid in ("chart-x", "chart-y", "chart-z"):
        assert await page.evaluate(COUNT_MEAS_PIXELS, cid) > 100, cid
    # Link and relay state, table progress.
    assert (await page.text_content("#relay-state")) == "relay LINKED"
    assert await page.get_attribute("body", "data-relay-state") == "LINKED"
    assert (await page.text_content("#serial")) == "serial up"
    assert "ms" in (await page.text_content("#st-rtt") or "")
    # The link's quality over the last 30 s: rtt p50/p95, loss, the longest silence.
    assert " s" in (await page.text_content("#st-gap") or "")
    assert "gap 0." in (await page.text_content("#link-summary") or "")
    # Every chart's title fits its chart at a laptop's width (none cut short).
    titles = (await _dash(page))["titles"]
    assert len(titles) == 7 and all(v["shown"] == v["title"] for v in titles.values()), titles
    assert (await page.text_content("#tb-row") or "").startswith("row ")
    assert await page.locator("#tb-next tr").count() >= 2
    assert await page.locator("#banner").is_hidden()
    ARTIFACTS.mkdir(exist_ok=True)
    await page.screenshot(path=str(ARTIFACTS / "dashboard.png"), full_page=True)

    # A failsafe: the relay reports FAILSAFE and the ground station logs the event.
    flight.state = "FAILSAFE"
    flight.publish_now({"type": "event", "name": "failsafe", "detail": "relay: link lost"})
    banner = page.locator("#banner")
    await banner.wait_for(state="visible", timeout=WAIT_MS)
    assert "FAILSAFE" in (await page.text_content("#banner-title") or "")
    box = await banner.bounding_box()
    assert box is not None and box["y"] < 120 and box["height"] > 60 and box["width"] > 1000
    await page.wait_for_function(
        "() => document.body.dataset.relayState === 'FAILSAFE'", timeout=WAIT_MS
    )
    assert (await page.text_content("#relay-state")) == "relay FAILSAFE"
    await page.screenshot(path=str(ARTIFACTS / "dashboard-failsafe.png"))
    # Control comes back: the banner goes away.
    flight.state = "LINKED"
    flight.publish_now({"type": "event", "name": "control_back", "detail": ""})
    await banner.wait_for(state="hidden", timeout=WAIT_MS)
    # An abort (Ctrl-C) shows it until the flight ends.
    flight.publish_now({"type": "event", "name": "abort", "detail": "Ctrl-C"})
    await banner.wait_for(state="visible", timeout=WAIT_MS)
    assert (await page.text_content("#banner-title")) == "ABORT"
    # Reload: the page reconnects and the snapshot fills the charts and keeps the banner.
    await page.reload(timeout=WAIT_MS)
    await page.wait_for_function("() => window.__dash && __dash.snapshots === 1", timeout=WAIT_MS)
    d2 = await _dash(page)
    assert d2["byType"]["attitude"] >= 20, d2
    await page.wait_for_function("() => __dash.chartDraws > 0", timeout=WAIT_MS)
    assert await page.evaluate(COUNT_MEAS_PIXELS, "chart-x") > 100
    assert (await page.text_content("#banner-title")) == "ABORT"
    flight.publish_now({"type": "end", "result": "aborted", "exit_code": 1})
    await banner.wait_for(state="hidden", timeout=WAIT_MS)
    assert "end — aborted" in (await page.text_content("#events") or "")
    assert errors == []
    await page.close()


async def test_page_reconnects_when_the_ground_station_restarts(browser: Browser) -> None:
    d1 = Dashboard("127.0.0.1", 0)
    await d1.start()
    port = int(d1.url.rsplit(":", 1)[1].strip("/"))
    url = d1.url
    fl1 = Flight(d1)
    d1.publish(start_record())
    task = asyncio.create_task(fl1.run())
    d2: Dashboard | None = None
    try:
        page, errors = await _open(browser, url, LAPTOP)
        await d1.stop()
        await page.wait_for_function("() => !__dash.connected", timeout=WAIT_MS)
        assert await page.get_attribute("body", "data-connected") == "false"
        assert "reconnecting" in (await page.text_content("#conn") or "")
        await page.wait_for_timeout(1500)  # the page keeps retrying with backoff
        d2 = Dashboard("127.0.0.1", port)
        await d2.start()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        d2.publish(start_record())
        task = asyncio.create_task(Flight(d2).run())
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await page.wait_for_function(
            "() => __dash.connected && __dash.connects === 2", timeout=WAIT_MS
        )
        # backoff is capped at 2 s, so the page is back within about that (+ slack for load)
        assert loop.time() - t0 < 6.0
        await page.wait_for_function("() => __dash.snapshots === 2 && __dash.lastT > 0.5")
        assert (await page.text_content("#conn")) == "live"
        assert errors == [] or all("WebSocket" in e for e in errors), errors
        await page.close()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await d1.stop()
        if d2 is not None:
            await d2.stop()


async def test_joystick_flight_on_a_phone(browser: Browser, dash: Dashboard) -> None:
    dash.publish(start_record("joystick"))

    def sticks(k: int) -> list[dict[str, Any]]:
        t = k / 20
        return [
            {
                "t": t,
                "utc": "",
                "type": "sticks",
                "power": 0.5,
                "angle_x": 15.0 if k % 40 < 20 else -15.0,
                "angle_y": -10.0,
                "yaw_rate": 30.0,
                "angle_z": t * 30.0,
                "armed": True,
            }
        ]

    fl = Flight(dash, extra=sticks)
    task = asyncio.create_task(fl.run())
    try:
        page, errors = await _open(browser, dash.url, PHONE)
        await page.locator("#stick-view").wait_for(state="visible", timeout=WAIT_MS)
        assert await page.locator("#table-view").is_hidden()
        assert (await page.text_content("#sk-armed")) == "ARMED"
        cx0 = await page.get_attribute("#stick-right-dot", "cx")
        await page.wait_for_function(
            f"() => document.getElementById('stick-right-dot').getAttribute('cx') !== '{cx0}'",
            timeout=WAIT_MS,
        )
        # left stick: power 50 % is mid-travel, yaw rate 30 of 90 deg/s a third to the right
        assert float(await page.get_attribute("#stick-left-dot", "cy") or "nan") == 0.0
        assert float(await page.get_attribute("#stick-left-dot", "cx") or "nan") > 10.0
        # Readable on a phone: nothing wider than the screen, the horizon fills the width.
        width = await page.evaluate("document.documentElement.scrollWidth")
        assert width <= PHONE["width"], width
        box = await page.locator("#horizon").bounding_box()
        assert box is not None and box["width"] > 180
        ARTIFACTS.mkdir(exist_ok=True)
        await page.screenshot(path=str(ARTIFACTS / "dashboard-phone.png"), full_page=True)
        assert errors == []
        await page.close()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_a_replay_page_says_replay_not_live(browser: Browser) -> None:
    # the dashboard's replay runner serves the page as "replay"; a flight's own as "live"
    live = Dashboard("127.0.0.1", 0)
    replay = Dashboard("127.0.0.1", 0, mode="replay")
    for d in (live, replay):
        await d.start()
        d.publish(start_record())
        for k in range(10):
            for r in tick_records(k):
                d.publish(r)
    try:
        for d, want in ((live, "live"), (replay, "replay")):
            page, errors = await _open(browser, d.url, {"width": 1200, "height": 800})
            await page.wait_for_function(f"() => __dash.mode === {want!r}", timeout=WAIT_MS)
            assert await page.inner_text("#mode") == want
            assert await page.inner_text("#conn") == want
            assert await page.title() == f"quadlink · {want}"
            assert errors == []
            await page.close()
    finally:
        for d in (live, replay):
            await d.stop()
