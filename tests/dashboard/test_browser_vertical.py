"""The dashboard's table of rows for a table with height / climb / land rows, in a real
headless Chromium: the vertical forms are shown as written, anything else as a dash."""

from __future__ import annotations

from playwright.async_api import Browser

from groundstation.dashboard import Dashboard
from tests.dashboard.synth import event, start_record, tick_records
from tests.dashboard.test_browser import LAPTOP, _open


async def test_vertical_rows_show_their_height_climb_and_land(
    browser: Browser, dash: Dashboard
) -> None:
    dash.publish(start_record())
    dash.publish(event(0.0, "armed", "arm"))
    for k in range(40):
        for r in tick_records(k):
            if r["type"] == "setpoint":
                r.update(power=1.0, mode="height", target=3.0)
            if r["type"] == "progress":
                r["next_rows"] = [
                    [0, 5.0, 0, 0, 1.5],
                    [0, 0, 0, 0, 2],
                    [0, 0, 0, 0, 8],
                    [0, 0, 0, 0, 1],
                ]
                r["next_kinds"] = ["3 m", "climb -0.5", "land", "<img src=x onerror=alert(1)>"]
            dash.publish(r)
    page, errors = await _open(browser, dash.url, LAPTOP)
    await page.wait_for_function(
        "() => document.querySelectorAll('#tb-next tr').length >= 5", timeout=8000
    )
    cells = await page.eval_on_selector_all(
        "#tb-next tr td:nth-child(2)", "els => els.map(e => e.textContent)"
    )
    assert cells == ["3.0 m", "3 m", "climb -0.5", "land", "—"], cells
    assert await page.locator("#tb-next img").count() == 0
    assert not errors, errors
