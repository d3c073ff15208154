"""Reports tell the truth, with the real `groundstation fly --sim` (relay and
quad-sim behind it): a disarm in the air and the fall after it are reported as what they
are, with the touchdown speed and the height of the fall; a normal flight reports its
touchdown speed."""

from __future__ import annotations

import asyncio
import json
import re
import signal
from pathlib import Path

from .helpers import GS
from .test_sim import leftovers, sim_env

SQUARE = Path(__file__).resolve().parents[2] / "tables" / "square.csv"


def _height(logs: Path) -> float:
    """The simulator's newest true height, from the flight log's ``truth`` records (each
    line is written to the OS at once; another process's file, so it is polled)."""
    for log in logs.glob("*.jsonl"):
        for line in reversed(log.read_text().splitlines()):
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("type") == "truth":
                return float(rec["height"])
    return 0.0


async def test_two_ctrl_c_at_1_2_m_is_a_disarm_in_the_air_and_a_hard_landing(
    tmp_path: Path,
) -> None:
    logs = tmp_path / "logs"
    proc = await asyncio.create_subprocess_exec(
        GS, "fly", str(SQUARE), "--sim", "--log", str(logs), "--no-plot",
        env=sim_env(tmp_path), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        async with asyncio.timeout(40):  # the truth log is another process's file: polled
            while _height(logs) < 1.0:  # noqa: ASYNC110
                await asyncio.sleep(0.05)
        proc.send_signal(signal.SIGINT)  # abort: level, descend ...
        await asyncio.sleep(0.15)
        proc.send_signal(signal.SIGINT)  # ... no: disarm now, ~1 m up
        out, err = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    report = out.decode()
    first = next(line for line in report.splitlines() if line.startswith("flight report:"))
    assert "disarmed in the air at" in first, report
    assert "landed" not in first and "levelled, descended, disarmed" not in first, report
    m = re.search(
        r"touchdown: (\d+\.\d+) m/s: (HARD LANDING|CRASH), fall from (\d+\.\d+) m", report
    )
    # (the simulator may be stopped before the fall ends: then the free fall's speed)
    expected = re.search(
        r"touchdown: not in the log: (HARD LANDING|CRASH) expected, disarmed in the air at "
        r"(\d+\.\d+) m, ~(\d+\.\d+) m/s in free fall",
        report,
    )
    assert m or expected, report
    if m:
        assert float(m.group(1)) > 1.5 and float(m.group(3)) > 0.8
    else:
        assert expected is not None and float(expected.group(3)) > 1.5
    assert leftovers(tmp_path) == []
    assert proc.returncode == 1, err.decode()


async def test_a_normal_flight_reports_its_touchdown_speed(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    proc = await asyncio.create_subprocess_exec(
        GS, "fly", str(SQUARE), "--sim", "--log", str(logs), "--no-plot",
        env=sim_env(tmp_path), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 90)
    assert proc.returncode == 0, err.decode()
    report = out.decode()
    m = re.search(r"touchdown: (\d+\.\d+) m/s \(simulator truth log\)", report)
    assert m, report
    assert float(m.group(1)) <= 1.5
    assert re.search(r"landed at \d+\.\d+ m/s; completed the table and disarmed", report), report
