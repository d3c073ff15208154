"""The real ``groundstation`` process against a loopback peer that records the UDP stream.

The peer speaks the real envelope over real UDP; it lets these tests see exactly what
the ground station sends (cadence, refusal to arm, the abort procedure) and make the
"relay" misbehave on purpose. End-to-end flights with the real relay are in test_sim.py.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import socket
import statistics
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from shared.envelope import Direction, Opener, write_key_file
from shared.frame import decode_frame
from shared.ids import PROTOCOL_V3, Cmd, RelayState, SetpointFlag
from shared.messages import Setpoint

from .fakepeer import FakePeer, start_peer
from .helpers import run_gs, start_gs, write_table

ARM = int(SetpointFlag.ARM)
FS = int(SetpointFlag.FAILSAFE)


@pytest.fixture
def keyfile(tmp_path: Path) -> Path:
    write_key_file(tmp_path / "key")
    return tmp_path / "key"


@pytest.fixture
async def peer(keyfile: Path) -> AsyncIterator[FakePeer]:
    from shared.envelope import read_key_file

    p, beat = await start_peer(read_key_file(keyfile))
    yield p
    beat.cancel()
    assert p.transport is not None
    p.transport.close()


def link_args(peer: FakePeer, keyfile: Path, tmp_path: Path) -> list[str]:
    return [
        "--relay",
        f"127.0.0.1:{peer.port}",
        "--key",
        str(keyfile),
        "--log",
        str(tmp_path / "logs"),
        "--no-plot",
    ]


def records(tmp_path: Path) -> list[dict[str, Any]]:
    (log,) = (tmp_path / "logs").glob("*.jsonl")
    return [json.loads(line) for line in log.read_text().splitlines()]


async def test_cadence_and_drift_of_the_10hz_stream(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,3\n40,2,0,0,2\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 0, res.err
    sps = peer.setpoints
    # 1 s arming + 5 s of rows = 60 ticks, then 5 disarm setpoints; a tick more than a
    # period late is skipped (never sent twice), so under heavy load a few may be missing
    armed = [sp for _, sp in sps if sp.flags == ARM]
    assert 55 <= len(armed) <= 60
    assert sps[0][1].power == 0 and sps[0][1].flags == ARM
    assert all(sp.flags == 0 and sp.power == 0 for _, sp in sps[len(armed) :])
    assert len(sps) - len(armed) == 5
    assert 27 <= sum(1 for sp in armed if abs(sp.power - 0.3) < 1e-6) <= 30  # repeated
    ts = [t for t, _ in sps]
    mean = (ts[-1] - ts[0]) / (len(ts) - 1)
    assert abs(mean - 0.1) < 0.01, f"drift: mean period {mean:.5f} s"
    assert all(c - a > 0.08 for a, c in zip(ts, ts[2:], strict=False)), "never a burst"
    iv = [b - a for a, b in itertools.pairwise(ts)]
    assert max(iv) < 0.35
    assert statistics.median(iv) == pytest.approx(0.1, abs=0.01)
    recs = records(tmp_path)
    assert recs[0]["type"] == "start" and recs[-1] == {**recs[-1], "type": "end", "exit_code": 0}
    kinds = {r["type"] for r in recs}
    assert {"setpoint", "attitude", "quat", "motors", "relay_status", "link", "progress"} <= kinds
    # telemetry was polled at ~10 Hz, pipelined
    assert peer.requests.count(Cmd.REQUEST_MEASUREMENT) >= 2 * 50
    assert peer.requests.count(Cmd.CURR_OUTPUT) >= 50


async def test_refuses_to_arm_without_a_relay(keyfile: Path, tmp_path: Path) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    silent.setblocking(False)
    port = silent.getsockname()[1]
    try:
        res = await run_gs(
            "fly",
            str(table),
            "--relay",
            f"127.0.0.1:{port}",
            "--key",
            str(keyfile),
            "--log",
            str(tmp_path / "logs"),
            "--hello-timeout",
            "1",
        )
        got = []
        while True:
            try:
                got.append(silent.recv(2048))
            except BlockingIOError:
                break
    finally:
        silent.close()
    assert res.rc == 3
    assert "did not answer HELLO" in res.err and "not arming" in res.err
    assert len(res.err.strip().splitlines()) == 1 and "Traceback" not in res.err
    from shared.envelope import read_key_file

    opener = Opener(read_key_file(keyfile), Direction.UPLINK)
    cmds = {decode_frame(opener.open(d)[0]).cmd for d in got}
    assert cmds == {Cmd.HELLO}, "nothing but HELLO was sent"
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())


async def test_refuses_when_serial_is_down(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    peer.serial_up = False
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 3
    assert "serial link to the flight controller is down" in res.err
    assert peer.setpoints == []


async def test_bad_table_sends_nothing(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n30,99,0,0,1\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 2
    assert f"{table}:3: angle_x:" in res.err
    assert peer.requests == [] and peer.setpoints == []


async def fly_table(
    peer: FakePeer, keyfile: Path, tmp_path: Path, row: str, *extra: str, flying: int = 15
) -> asyncio.subprocess.Process:
    """``fly`` a one-row table against ``peer``; return once ``flying`` setpoints arrived."""
    table = write_table(tmp_path / "t.csv", row + "\n")
    proc = await start_gs("fly", str(table), *link_args(peer, keyfile, tmp_path), *extra)
    await _wait_setpoints(peer, flying)
    return proc


async def _wait_setpoints(peer: FakePeer, n: int, timeout_s: float = 20.0) -> None:
    async with asyncio.timeout(timeout_s):
        while len(peer.setpoints) < n:
            peer.got_setpoint.clear()
            await peer.got_setpoint.wait()


async def test_ctrl_c_levels_descends_then_disarms(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    proc = await fly_table(  # flying row 0
        peer, keyfile, tmp_path, "60,5,-5,20,30", "--failsafe-power", "0.3",
        "--failsafe-duration", "1", flying=20,
    )  # fmt: skip
    proc.send_signal(signal.SIGINT)
    _, err = await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 1, err
    sps = [sp for _, sp in peer.setpoints]
    # 60 %: above the controller's reported hover (0.5), so the abort keeps this power
    flying = [sp for sp in sps if round(sp.power, 3) == 0.6 and not sp.failsafe]
    assert flying and all(sp.flags == ARM and sp.angle_x == 5 for sp in flying)
    abort = [sp for sp in sps if sp.flags == ARM | FS]
    # the backstop, 1 s at 10 Hz (a tick may be skipped under load): this fake controller
    # never reports itself disarmed
    assert 6 <= len(abort) <= 12
    assert all(
        sp.angle_x == 0 and sp.angle_y == 0 and sp.angle_z == 20 and round(sp.power, 3) == 0.6
        for sp in abort
    )  # level, the heading kept, the last commanded power (PROTOCOL.md 7)
    assert sps[-1] == Setpoint(0.0, 0.0, 0.0, 0.0, 0)
    assert sps.index(abort[-1]) < len(sps) - 1
    names = [r.get("name") for r in records(tmp_path) if r["type"] == "event"]
    assert "abort" in names and names[-1] == "disarmed"
    assert records(tmp_path)[-1]["result"] == "aborted"


async def test_second_ctrl_c_disarms_at_once(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    proc = await fly_table(peer, keyfile, tmp_path, "50,0,0,0,30")
    proc.send_signal(signal.SIGINT)
    n = len(peer.setpoints)
    await _wait_setpoints(peer, n + 2)
    proc.send_signal(signal.SIGINT)
    await asyncio.wait_for(proc.wait(), 10)
    assert proc.returncode == 1
    sps = [sp for _, sp in peer.setpoints]
    abort = [sp for sp in sps if sp.flags == ARM | FS]
    assert 1 <= len(abort) <= 5  # far less than the failsafe duration
    assert sps[-5:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    names = [r.get("name") for r in records(tmp_path) if r["type"] == "event"]
    assert names.count("abort") == 1 and "abort_disarm" in names


async def test_relay_failsafe_aborts_the_table_for_good(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    # 60 %: above the controller's reported hover (0.5), so the abort keeps this power
    proc = await fly_table(peer, keyfile, tmp_path, "60,0,0,0,30", "--failsafe-duration", "1")
    peer.report(RelayState.FAILSAFE, failsafe_count=1)
    n = len(peer.setpoints)
    await _wait_setpoints(peer, n + 3)
    peer.state = RelayState.LINKED  # the relay hands control back: the table must not resume
    await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 1
    after = [sp for _, sp in peer.setpoints[n:]]
    assert all(sp.power <= 0.6 + 1e-6 and sp.angle_x == 0 for sp in after)
    assert after[-1].flags == 0
    names = [r.get("name") for r in records(tmp_path) if r["type"] == "event"]
    assert "failsafe" in names and "abort" in names and "control_back" in names


async def test_log_survives_sigkill(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    proc = await fly_table(peer, keyfile, tmp_path, "30,0,0,0,60", flying=30)
    last_seq_sent = len(peer.setpoints)
    os.kill(proc.pid, signal.SIGKILL)
    await proc.wait()
    (log,) = (tmp_path / "logs").glob("*.jsonl")
    lines = log.read_text().splitlines()
    recs = [json.loads(line) for line in lines]  # every line is valid JSON
    sps = [r for r in recs if r["type"] == "setpoint"]
    assert recs[0]["type"] == "start"
    assert len(sps) >= last_seq_sent - 10, "at most ~1 s of records lost"


async def test_dashboard_is_fed_and_replay_works(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    res = await run_gs(
        "fly", str(table), *link_args(peer, keyfile, tmp_path), "--dashboard", "127.0.0.1:0"
    )
    assert res.rc == 0, res.err
    assert "dashboard: http://127.0.0.1:" in res.err
    (log,) = (tmp_path / "logs").glob("*.jsonl")
    res = await run_gs(
        "replay", str(log), "--dashboard", "127.0.0.1:0", "--speed", "20", "--linger", "0"
    )
    assert res.rc == 0, res.err
    assert "replay finished" in res.out

    # by default it keeps serving after the end (a page reload still works) until Ctrl-C
    proc = await start_gs("replay", str(log), "--dashboard", "127.0.0.1:0", "--speed", "20")
    assert proc.stdout is not None
    url = None
    async with asyncio.timeout(30):
        while True:
            line = (await proc.stdout.readline()).decode()
            assert line, "replay exited early"
            if line.startswith("dashboard: "):
                url = line.split(" ", 1)[1].strip()
            if line.startswith("replay finished"):
                break
    assert url is not None
    async with aiohttp.ClientSession() as http:
        for _ in range(2):  # a reload after the end
            async with http.get(url, timeout=aiohttp.ClientTimeout(total=10)) as resp:
                assert resp.status == 200
    assert proc.returncode is None
    proc.send_signal(signal.SIGINT)
    await asyncio.wait_for(proc.wait(), 10)
    assert proc.returncode == 0


async def test_relay_landed_disarms_at_once(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    proc = await fly_table(peer, keyfile, tmp_path, "50,0,0,0,30")
    peer.report(RelayState.LANDED, failsafe_count=1)
    n = len(peer.setpoints)
    await asyncio.wait_for(proc.communicate(), 10)
    assert proc.returncode == 1
    after = [sp for _, sp in peer.setpoints[n:]]
    assert 5 <= len(after) <= 7 and after[-5:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5
    names = [r.get("name") for r in records(tmp_path) if r["type"] == "event"]
    assert "landed" in names and "abort" in names


async def test_a_relay_hold_is_ridden_through_and_told(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    """v3: HOLD from the relay is not a failure; the table goes on, the operator reads
    one line when it is over, the log has the hold record; only stage 2 aborts."""
    peer.version = PROTOCOL_V3
    proc = await fly_table(peer, keyfile, tmp_path, "50,0,0,0,3", "--stream")
    peer.hold_count, peer.hold_ms = 1, 400
    peer.report(RelayState.HOLD)
    peer.hold_ms = 700
    peer.report(RelayState.LINKED)
    peer.hold_count, peer.hold_ms = 2, 200  # a hold between two statuses: only the count
    peer.report(RelayState.LINKED)
    _, err = await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 0, err
    text = err.decode()
    assert "link hold 0.7 s, resumed" in text and "link hold 0.2 s, resumed" in text
    recs = records(tmp_path)
    holds = [(r["count"], r["hold_s"], r["resumed"]) for r in recs if r["type"] == "hold"]
    assert holds == [(1, 0.7, True), (2, 0.2, True)]
    assert "abort" not in [r.get("name") for r in recs if r["type"] == "event"]


async def test_silent_link_aborts_the_table(peer: FakePeer, keyfile: Path, tmp_path: Path) -> None:
    proc = await fly_table(peer, keyfile, tmp_path, "50,0,0,0,30", "--failsafe-duration", "1")
    peer.mute = True  # the downlink goes silent (no status, no answers); the uplink still works
    _, err = await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 1, err
    recs = records(tmp_path)
    ev = [(r["t"], r["name"]) for r in recs if r["type"] == "event"]
    assert [n for _, n in ev if n in ("link_lost", "abort")] == ["link_lost", "abort"]
    t_abort = next(t for t, n in ev if n == "abort")
    late = [r for r in recs if r["type"] == "setpoint" and r["t"] > t_abort]
    assert late and all(r["source"] in ("abort", "disarm") for r in late)


# ---------------------------------------------------------------------- arming is verified


def _events(recs: list[dict[str, Any]]) -> list[str]:
    return [r["name"] for r in recs if r["type"] == "event"]


async def test_controller_refuses_to_arm_exit_4_nothing_flown(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    peer.refuse_arm = True  # ARM_REFUSED, never ARMED (a module disabled, calibrating, ...)
    table = write_table(tmp_path / "t.csv", "30,0,0,0,2\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 4, res.err
    assert "controller refused to arm (ARM_REFUSED)" in res.err
    assert "groundstation errors" in res.err and "Traceback" not in res.err
    sps = [sp for _, sp in peer.setpoints]
    assert not [sp for sp in sps if sp.flags & ARM and sp.power > 0], "no row was played"
    armed = [sp for sp in sps if sp.flags == ARM]
    assert 25 <= len(armed) <= 30  # the arming phase, extended to 3 s, at power 0
    assert sps[-5:] == [Setpoint(0.0, 0.0, 0.0, 0.0, 0)] * 5  # then disarmed
    assert peer.requests.count(Cmd.LIST_CHECKER) >= 10  # polled with the telemetry
    recs = records(tmp_path)
    errors = [r["message"] for r in recs if r["type"] == "error"]
    assert len(errors) == 1 and "ARM_REFUSED" in errors[0]
    assert recs[-1]["type"] == "end" and recs[-1]["exit_code"] == 4
    assert recs[-1]["result"] == "error"
    ev = _events(recs)
    assert "arm_requested" in ev and "arm_failed" in ev and "armed" not in ev


async def test_no_checker_answer_is_not_taken_for_armed(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    peer.answer = False  # nothing is answered (the failsafe read only warns)
    table = write_table(tmp_path / "t.csv", "30,0,0,0,2\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 4, res.err
    assert "did not confirm arming: no answer to LIST_CHECKER" in res.err
    assert not [sp for _, sp in peer.setpoints if sp.flags & ARM and sp.power > 0]


async def test_slow_arming_extends_the_arming_phase(
    peer: FakePeer, keyfile: Path, tmp_path: Path
) -> None:
    peer.arm_delay_s = 1.5  # ARM_REFUSED for 1.5 s (a gyro calibration), then ARMED
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    res = await run_gs("fly", str(table), *link_args(peer, keyfile, tmp_path))
    assert res.rc == 0, res.err
    t0 = peer.setpoints[0][0]
    at_zero = [t - t0 for t, sp in peer.setpoints if sp.flags == ARM and sp.power == 0]
    rows = [t - t0 for t, sp in peer.setpoints if sp.flags == ARM and sp.power > 0]
    assert at_zero[-1] >= 1.4 and 15 <= len(at_zero) <= 26  # longer than the usual 1 s
    assert rows and rows[0] > at_zero[-1] >= 1.4  # rows only after the controller armed
    assert 8 <= len(rows) <= 10  # and the whole table was played
    ev = _events(records(tmp_path))
    assert ev.index("arm_requested") < ev.index("armed") < ev.index("disarmed")
    assert "arm_failed" not in ev
