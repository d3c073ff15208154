"""replay(): a flight log played through the dashboard on its original timing."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from groundstation.dashboard import Dashboard, replay
from groundstation.dashboard.cli import main as cli_main
from groundstation.dashboard.replay import replay_with_stats
from groundstation.logreader import LogInvalid
from tests.dashboard.synth import event, start_record, tick_records
from tests.groundstation.helpers import run_module

NET_TIMEOUT_S = 5.0


class Recorder:
    """Notes when each record was published (loop clock)."""

    def __init__(self) -> None:
        self.got: list[tuple[float, dict[str, Any]]] = []

    def publish(self, record: Any) -> None:
        self.got.append((asyncio.get_running_loop().time(), record))


def _write_log(path: Path, seconds: float, rate_hz: float = 10.0, bad: bool = False) -> int:
    lines = [json.dumps(start_record())]
    n = int(seconds * rate_hz)
    for k in range(n + 1):
        lines += [json.dumps(r) for r in tick_records(k, rate_hz)]
    if bad:
        lines.insert(3, "{not json")
        lines.insert(5, "[1, 2, 3]")
        lines.insert(7, '{"type": "attitude"}')
        lines.insert(9, '{"t": "soon", "type": "attitude"}')
        lines.insert(11, "")
    lines.append(json.dumps(event(seconds, "disarmed")))
    path.write_text("\n".join(lines) + "\n")
    return len([ln for ln in lines if ln.strip()])


@pytest.mark.parametrize("speed", [1.0, 2.5])
async def test_replay_keeps_the_original_timing_scaled_by_speed(
    tmp_path: Path, speed: float
) -> None:
    log = tmp_path / "flight.jsonl"
    good = _write_log(log, seconds=1.5)
    rec = Recorder()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    stats = await replay_with_stats(log, rec, speed)
    elapsed = loop.time() - t0
    assert stats.published == good == len(rec.got)
    # the absolute schedule: record i at start + t_i / speed
    assert 1.5 / speed - 0.05 <= elapsed <= 1.5 / speed + 0.5
    start = rec.got[0][0]
    errors = [abs((at - start) - r["t"] / speed) for at, r in rec.got]
    assert max(errors) < 0.25, max(errors)
    assert sorted(errors)[len(errors) // 2] < 0.05


async def test_replay_rejects_bad_speed_missing_file_and_bad_lines(tmp_path: Path) -> None:
    log = tmp_path / "f.jsonl"
    _write_log(log, 0.2)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="speed must be a positive number"):
            await replay(log, Recorder(), bad)
    with pytest.raises(LogInvalid, match="no such log file"):
        await replay(tmp_path / "missing.jsonl", Recorder())
    _write_log(log, 0.2, bad=True)  # every line is validated before anything is published
    rec = Recorder()
    with pytest.raises(LogInvalid, match=r"f\.jsonl:4: not JSON"):
        await replay(log, rec)
    assert rec.got == []


async def test_replay_through_a_real_dashboard_reaches_a_websocket_client(
    tmp_path: Path, dash: Dashboard
) -> None:
    log = tmp_path / "flight.jsonl"
    good = _write_log(log, seconds=1.0, bad=False)
    async with aiohttp.ClientSession() as s, s.ws_connect(dash.url + "ws") as ws:
        msg = await asyncio.wait_for(ws.receive_json(), NET_TIMEOUT_S)
        assert msg["type"] == "state"
        task = asyncio.create_task(replay(log, dash, speed=4.0))
        got: list[dict[str, Any]] = []
        try:
            while len(got) < good:
                msg = await asyncio.wait_for(ws.receive_json(), NET_TIMEOUT_S)
                got += msg["records"]
        finally:
            await task
    assert got[0]["type"] == "start" and got[-1]["type"] == "event"
    assert len(got) == good


async def _run_cli(*args: str, limit_s: float = 20.0) -> tuple[int, str, str]:
    r = await run_module("groundstation.dashboard", *args, timeout_s=limit_s)
    return r.rc, r.out, r.err


async def test_module_cli_replay_serves_the_log(tmp_path: Path) -> None:
    log = tmp_path / "flight.jsonl"
    _write_log(log, seconds=2.0)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "groundstation.dashboard",
        "replay",
        str(log),
        "--dashboard",
        "127.0.0.1:0",
        "--speed",
        "2",
        "--linger",
        "1",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), 15)).decode()
        assert line.startswith("dashboard: http://127.0.0.1:"), line
        url = line.split(" ", 1)[1].strip()
        types: list[str] = []
        async with aiohttp.ClientSession() as s, s.ws_connect(url + "ws") as ws:
            while "event" not in types:
                msg = await asyncio.wait_for(ws.receive_json(), NET_TIMEOUT_S)
                if msg["type"] == "state":
                    assert msg["meta"]["mode"] == "replay"  # the page says replay, not live
                types += [r["type"] for r in msg["records"]]
        assert types.count("attitude") == 21
        out, err = await asyncio.wait_for(proc.communicate(), 10)
        assert proc.returncode == 0, err
        assert "replay finished: " in out.decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


def test_module_cli_bad_input_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # In-process (main() is the whole CLI); the real subprocess is exercised above.
    log = tmp_path / "f.jsonl"
    _write_log(log, 0.1)
    cases = [
        (["replay", str(tmp_path / "nope.jsonl")], "no such file"),
        (["replay", str(log), "--dashboard", "localhost"], "--dashboard"),
        (["replay", str(log), "--dashboard", "127.0.0.1:99999"], "--dashboard"),
        (["replay", str(log), "--speed", "0"], "--speed"),
        (["replay", str(log), "--speed", "inf"], "--speed"),
    ]
    for args, needle in cases:
        code = cli_main(args)
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert needle in err and len(err.strip().splitlines()) == 1, err
        assert "Traceback" not in err


async def test_module_cli_busy_port_is_one_line_error(tmp_path: Path, dash: Dashboard) -> None:
    log = tmp_path / "f.jsonl"
    _write_log(log, 0.1)
    port = dash.url.rsplit(":", 1)[1].strip("/")
    code, _out, err = await _run_cli("replay", str(log), "--dashboard", f"127.0.0.1:{port}")
    assert code == 1
    assert "address already in use" in err and len(err.strip().splitlines()) == 1, err


def test_the_replay_runner_labels_its_page_replay() -> None:
    assert json.loads(Dashboard("127.0.0.1", 0).snapshot_text())["meta"]["mode"] == "live"
    replay_dash = Dashboard("127.0.0.1", 0, mode="replay")
    assert json.loads(replay_dash.snapshot_text())["meta"]["mode"] == "replay"
    with pytest.raises(ValueError, match="mode"):
        Dashboard("127.0.0.1", 0, mode="recorded")
