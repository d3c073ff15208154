"""End to end: a real `groundstation fly TABLE --sim --dashboard` watched in Chromium.

groundstation -> UDP -> relay -> pty -> quad-sim, all real subprocesses; the page is
loaded during the flight and must show it moving.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import sys
from pathlib import Path

from playwright.async_api import Browser

from tests.dashboard.conftest import ARTIFACTS
from tests.dashboard.synth import event, start_record, tick_records
from tests.dashboard.test_browser import COUNT_MEAS_PIXELS

GS = str(Path(sys.executable).parent / "groundstation")
WAIT_MS = 15_000
TABLE = "power,angle_x,angle_y,angle_z,duration\n60,0,0,0,1\n60,8,0,0,3\n50,0,-8,20,3\n"


async def test_fly_sim_with_dashboard_in_chromium(browser: Browser, tmp_path: Path) -> None:
    table = tmp_path / "short.csv"
    table.write_text(TABLE)
    proc = await asyncio.create_subprocess_exec(
        GS,
        "fly",
        str(table),
        "--sim",
        "--dashboard",
        "127.0.0.1:0",
        "--log",
        str(tmp_path / "logs"),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=dict(os.environ, TMPDIR=str(tmp_path)),
    )
    assert proc.stdout is not None and proc.stderr is not None
    stderr_lines: list[str] = []
    drain: asyncio.Task[None] | None = None
    try:
        url = None
        while url is None:
            raw = await asyncio.wait_for(proc.stderr.readline(), 30)
            assert raw, f"groundstation ended before serving the dashboard: {stderr_lines}"
            line = raw.decode().strip()
            stderr_lines.append(line)
            if line.startswith("dashboard: http://"):
                url = line.split(" ", 1)[1]

        async def keep_draining(stream: asyncio.StreamReader) -> None:
            async for raw_line in stream:
                stderr_lines.append(raw_line.decode().rstrip())

        drain = asyncio.create_task(keep_draining(proc.stderr))
        page = await browser.new_page(viewport={"width": 1400, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        await page.goto(url, timeout=WAIT_MS)
        await page.wait_for_function(
            "() => window.__dash && __dash.connected && __dash.byType.attitude > 10",
            timeout=WAIT_MS,
        )
        horizon0 = await page.get_attribute("#horizon-world", "transform")
        # The table's rows tilt 8 degrees about X, then about Y: the horizon must follow.
        try:
            await page.wait_for_function(
                "() => __dash.attitude && Math.max(Math.abs(__dash.attitude.x), "
                "Math.abs(__dash.attitude.y)) > 3",
                timeout=WAIT_MS,
            )
        except Exception:
            print(await page.evaluate("() => JSON.stringify(__dash)"))
            print("\n".join(stderr_lines))
            raise
        assert await page.get_attribute("#horizon-world", "transform") != horizon0
        # >= 10 Hz of updates (the ground station logs at 10 Hz; slack for a loaded machine)
        msgs0 = await page.evaluate("() => __dash.messages")
        await page.wait_for_timeout(1000)
        assert await page.evaluate("() => __dash.messages") - msgs0 >= 8
        await page.wait_for_function(
            "() => document.body.dataset.relayState === 'LINKED'", timeout=WAIT_MS
        )
        assert (await page.text_content("#serial")) == "serial up"
        assert (await page.text_content("#tb-row") or "").startswith("row ")
        assert await page.evaluate(COUNT_MEAS_PIXELS, "chart-x") > 50
        assert await page.locator("#banner").is_hidden()
        ARTIFACTS.mkdir(exist_ok=True)
        await page.screenshot(path=str(ARTIFACTS / "dashboard-e2e.png"), full_page=True)
        # The flight ends; the page saw the end record before the ground station stopped.
        await page.wait_for_function(
            "() => document.getElementById('events').textContent.includes('end — completed')",
            timeout=WAIT_MS,
        )
        rc = await asyncio.wait_for(proc.wait(), 30)
        out = (await proc.stdout.read()).decode()
        assert rc == 0, "\n".join(stderr_lines)
        assert "flight report: completed" in out
        # Ground station gone: the page notices and keeps retrying on its own.
        await page.wait_for_function("() => !__dash.connected", timeout=WAIT_MS)
        assert errors == []
        await page.close()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        if drain is not None:
            drain.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await drain


async def _url_from_stdout(proc: asyncio.subprocess.Process, lines: list[str]) -> str:
    out = proc.stdout
    assert out is not None
    while True:
        raw = await asyncio.wait_for(out.readline(), 30)
        assert raw, f"groundstation ended before serving the dashboard: {lines}"
        line = raw.decode().strip()
        lines.append(line)
        if line.startswith("dashboard: http://"):
            return line.split(" ", 1)[1]


async def test_groundstation_replay_plays_a_log_through_the_page(
    browser: Browser, tmp_path: Path
) -> None:
    """`groundstation replay LOG --dashboard` (the ground station's command) into Chromium."""
    log = tmp_path / "flight.jsonl"
    recs = [start_record()]
    for k in range(60):  # 6 s at 10 Hz
        recs += tick_records(k, 10.0, "FAILSAFE" if 30 <= k < 45 else "LINKED")
        if k == 30:
            recs.append(event(3.0, "failsafe", "relay: link lost"))
        if k == 45:
            recs.append(event(4.5, "control_back"))
    log.write_text("".join(json.dumps(r) + "\n" for r in recs) + "{torn last line")
    proc = await asyncio.create_subprocess_exec(
        GS,
        "replay",
        str(log),
        "--dashboard",
        "127.0.0.1:0",
        "--speed",
        "1",
        "--linger",
        "0",
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.DEVNULL,
    )
    lines: list[str] = []
    try:
        url = await _url_from_stdout(proc, lines)
        page = await browser.new_page(viewport={"width": 1400, "height": 900})
        await page.goto(url, timeout=WAIT_MS)
        await page.wait_for_function(
            "() => window.__dash && __dash.connected && __dash.byType.attitude > 5",
            timeout=WAIT_MS,
        )
        t0 = await page.evaluate("() => __dash.lastT")
        await page.locator("#banner").wait_for(state="visible", timeout=WAIT_MS)
        assert "FAILSAFE" in (await page.text_content("#banner-title") or "")
        await page.locator("#banner").wait_for(state="hidden", timeout=WAIT_MS)
        assert await page.evaluate("() => __dash.lastT") > t0
        assert await page.evaluate(COUNT_MEAS_PIXELS, "chart-x") > 100
        await page.close()
        assert await asyncio.wait_for(proc.wait(), 30) == 0, lines
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
