"""End to end with the real programs: groundstation -> UDP -> relay -> pty -> quad-sim."""

from __future__ import annotations

import asyncio
import json
import os
import signal
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from groundstation.flightlog import FlightLog
from groundstation.simstack import SimStack

from .helpers import GS, run_gs, write_table


def sim_env(tmp_path: Path) -> dict[str, str]:
    return dict(os.environ, TMPDIR=str(tmp_path))


async def run_in(tmp_path: Path, *args: str, timeout_s: float = 60) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        GS,
        *args,
        env=sim_env(tmp_path),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


def leftovers(tmp_path: Path) -> list[Path]:
    return list(tmp_path.glob("quadlink-sim-*"))


async def start_sim_flight(
    tmp_path: Path, logs: Path, *extra: str, row: str = "40,0,0,0,30"
) -> tuple[asyncio.subprocess.Process, list[bytes]]:
    """``fly`` a one-row table with ``--sim``; return once the row is flying, with the
    stderr lines read until then (the progress lines say when the row is flying)."""
    table = write_table(tmp_path / "t.csv", row + "\n")
    proc = await asyncio.create_subprocess_exec(
        GS,
        "fly",
        str(table),
        "--sim",
        "--log",
        str(logs),
        "--no-plot",
        *extra,
        env=sim_env(tmp_path),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    assert proc.stderr is not None
    lines = []
    async with asyncio.timeout(30):
        while b"row 1/1" not in (line := await proc.stderr.readline()):
            lines.append(line)
    return proc, lines


async def test_table_played_by_the_relay_end_to_end(tmp_path: Path) -> None:
    """v3 (PROTOCOL.md 8): the table is uploaded and the real relay plays it; the flight
    log has the upload, the start and the relay's row reports; the relay's own disarm at
    the end is the table's end."""
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n40,0,5,0,1\n")
    logs = tmp_path / "logs"
    rc, out, err = await run_in(
        tmp_path, "fly", str(table), "--sim", "--log", str(logs), "--no-plot"
    )
    assert rc == 0, err
    assert "table uploaded to the relay (2 rows, 46 bytes)" in err
    assert "flight report: completed (exit 0)" in out
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert names.index("armed") < names.index("table_started")
    assert "table_uploaded" in names and "abort" not in names
    src = [r["source"] for r in recs if r["type"] == "setpoint"]
    assert "table" not in src and 18 <= src.count("onboard") <= 30
    rows = [r["row"] for r in recs if r["type"] == "relay_status" and r.get("player") == 3]
    assert set(rows) <= {0, 1} and rows == sorted(rows) and 1 in rows
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"
    assert leftovers(tmp_path) == []


async def test_table_flight_with_sim_end_to_end(tmp_path: Path) -> None:
    """--stream: the rows sent from here at 10 Hz (what a v2 relay gets)."""
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n40,0,5,0,1\n")
    logs = tmp_path / "logs"
    rc, out, err = await run_in(
        tmp_path, "fly", str(table), "--sim", "--log", str(logs), "--stream"
    )
    assert rc == 0, err
    # what happened first, in words: 30-40 % is below the simulated hover power
    # the preflight's line first (before the flight), then the report
    first, report = out.split("\n", 1)
    assert first.startswith("preflight ok: simulated: never leaves the ground"), out
    assert report.startswith("flight report: completed (exit 0): armed but never left the ground")
    assert "tracking: not shown (the vehicle did not fly)" in out
    # and the progress line said so while it played: never "flying" on the ground
    assert "  on the ground  " in err and "  flying  " not in err and "airborne" not in err
    for word in ("max tilt", "estimator error", "rtt p50"):
        assert word in out
    (log,) = logs.glob("*-t.jsonl")
    assert (logs / (log.stem + ".png")).read_bytes()[:4] == b"\x89PNG"
    assert (logs / (log.stem + "-truth.jsonl")).exists()
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert recs[0]["type"] == "start" and recs[0]["sim"] is True
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"
    kinds = {r["type"] for r in recs}
    assert {"attitude", "quat", "motors", "relay_status", "link"} <= kinds
    states = {r["state"] for r in recs if r["type"] == "relay_status"}
    assert "LINKED" in states and "FAILSAFE" not in states
    sps = [r for r in recs if r["type"] == "setpoint"]
    src = [r["source"] for r in sps]
    # 1 s of arming (longer if the simulator's 1 s gyro calibration was still running when
    # the stream started), 2 s of rows, 5 disarm setpoints
    assert 10 <= src.count("arm") <= 30 and src.count("table") == 20 and src.count("disarm") == 5
    ev = [(i, r["name"]) for i, r in enumerate(recs) if r["type"] == "event"]
    (armed,) = [i for i, n in ev if n == "armed"]  # the controller confirmed arming ...
    first_row = next(i for i, r in enumerate(recs) if r.get("source") == "table")
    assert armed < first_row  # ... before the first row
    assert leftovers(tmp_path) == [], "temporary folder removed"


async def test_ctrl_c_during_sim_flight_lands_and_cleans_up(tmp_path: Path) -> None:
    proc, lines = await start_sim_flight(tmp_path, tmp_path / "logs", "--failsafe-duration", "0.5")
    # the simulated controller's own failsafe was set to the abort settings before arming
    assert b"simulator: CONNECTION failsafe_duration 120 -> 0.5 (as the abort settings)\n" in lines
    proc.send_signal(signal.SIGINT)
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 1, err.decode()
    assert "flight report: aborted" in out.decode()
    assert leftovers(tmp_path) == []


@pytest.fixture
async def stack() -> AsyncIterator[SimStack]:
    async with SimStack() as s:
        yield s


async def test_admin_commands_against_quad_sim(stack: SimStack, tmp_path: Path) -> None:
    link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
    r = await run_gs("modules", *link, "--json")
    assert r.rc == 0, r.err
    mods = {m["name"].upper(): m for m in json.loads(r.out)}
    assert {"IMU_HORIZON", "ATTITUDE_CTRL", "PWM_OUT"} <= set(mods)
    r = await run_gs("modules", *link)
    assert r.rc == 0 and "ATTITUDE_CTRL" in r.out and "active" in r.out

    r = await run_gs("param", "list", "attitude_ctrl", *link, "--json")
    assert r.rc == 0, r.err
    params = json.loads(r.out)
    assert params and all({"id", "name", "type", "value"} <= set(p) for p in params)
    p = next(p for p in params if p["type"] == "f32")
    name, old = p["name"], p["value"]

    r = await run_gs("param", "get", "ATTITUDE_CTRL", name, *link)
    assert r.rc == 0 and name in r.out

    new = round(old * 0.5 + 0.01, 3) if old else 0.01
    r = await run_gs("param", "set", "ATTITUDE_CTRL", name, str(new), *link, "--json")
    assert r.rc == 0, r.err
    res = json.loads(r.out)
    assert res["old"] == pytest.approx(old) and res["new"] == pytest.approx(new, rel=1e-6)
    r = await run_gs("param", "set", "ATTITUDE_CTRL", name, str(old), *link)
    assert r.rc == 0 and "->" in r.out

    r = await run_gs("param", "set", "ATTITUDE_CTRL", name, "banana", *link)
    assert r.rc == 2 and "not a number" in r.err
    r = await run_gs("param", "set", "ATTITUDE_CTRL", name, "1e30", *link)
    assert r.rc != 0 and ("outside" in r.err or "OUT_OF_RANGE" in r.err)
    r = await run_gs("param", "get", "ATTITUDE_CTRL", "no_such_param", *link)
    assert r.rc == 2 and "unknown parameter" in r.err
    r = await run_gs("param", "list", "NO_SUCH_MODULE", *link)
    assert r.rc == 2 and "unknown module" in r.err

    r = await run_gs("errors", *link, "--json")
    assert r.rc == 0, r.err
    assert isinstance(json.loads(r.out), list)
    r = await run_gs("reset", *link)
    assert r.rc == 0 and "ok" in r.out
    r = await run_gs("errors", *link)
    assert r.rc == 0 and "RESET" in r.out and "event" in r.out  # the log restarts with it
    r = await run_gs("errors", *link, "--json")
    assert any(e["event"] == "RESET" and e["module"] == "CONNECTION" for e in json.loads(r.out))


async def test_fly_warns_when_the_controller_failsafe_differs(
    stack: SimStack, tmp_path: Path
) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,0.5\n")
    link = ["--relay", str(stack.relay), "--key", str(stack.key_path), "--no-plot"]
    r = await run_gs("fly", str(table), *link, "--log", str(tmp_path), "--failsafe-power", "0.25")
    assert r.rc == 0, r.err
    (warning,) = [line for line in r.err.splitlines() if "warning" in line]
    assert "failsafe_power 0.3 (ground station: 0.25)" in warning
    assert "failsafe_duration" not in warning
    assert "groundstation param set CONNECTION failsafe_power 0.25" in warning
    r = await run_gs("fly", str(table), *link, "--log", str(tmp_path))
    assert r.rc == 0 and "warning" not in r.err, r.err


async def test_admin_with_sim_flag(tmp_path: Path) -> None:
    rc, out, err = await run_in(tmp_path, "modules", "--sim", "--json")
    assert rc == 0, err
    assert any(m["name"].upper() == "PWM_OUT" for m in json.loads(out))
    assert leftovers(tmp_path) == []


async def test_plot_draws_a_recorded_log(tmp_path: Path) -> None:
    flog = FlightLog(tmp_path, "table")
    flog.write("start", mode="table", table="x.csv", relay="127.0.0.1:1", sim=True, version="t")
    for k in range(50):
        flog.write(
            "setpoint",
            seq=k,
            power=0.3,
            angle_x=5.0,
            angle_y=0.0,
            angle_z=0.0,
            flags=1,
            source="table",
            row=0,
        )
        flog.write(
            "attitude", angle_x=4.0, angle_y=0.1, angle_z=0.0, rate_x=0.0, rate_y=0.0, rate_z=0.0
        )
        flog.write("motors", m=[0.3, 0.3, 0.3, 0.3])
        if k % 10 == 0:
            flog.write(
                "link",
                rtt_p50_ms=2.0,
                rtt_p95_ms=4.0,
                loss_pct=0.0,
                requests=k,
                responses=k,
                timeouts=0,
            )
        if k == 20:
            flog.event("failsafe", "test")
        if k == 30:
            flog.event("control_back", "test")
        if k == 40:
            flog.event("abort", "test")
    flog.write("end", result="aborted", exit_code=1)
    flog.close()
    with flog.path.open("a") as f:
        f.write('{"torn line')  # a killed writer's last line is skipped
    r = await run_gs("plot", str(flog.path))
    assert r.rc == 0, r.err
    png = flog.path.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    r = await run_gs("plot", str(tmp_path / "missing.jsonl"))
    assert r.rc == 2 and "no such log file" in r.err


async def test_a_short_silence_is_a_link_hold_and_the_table_goes_on(tmp_path: Path) -> None:
    """v3 (PROTOCOL.md 8): freeze the ground station (SIGSTOP) for 1.5 s, shorter than
    link_timeout + hold_timeout (3.5 s): the real relay holds, hands control back at the
    first fresh setpoint, and the table completes; the operator is told of the hold."""
    logs = tmp_path / "logs"
    proc, _ = await start_sim_flight(tmp_path, logs, row="40,0,0,0,5")
    proc.send_signal(signal.SIGSTOP)
    await asyncio.sleep(1.5)  # the stimulus: 1.5 s of silence
    proc.send_signal(signal.SIGCONT)
    _, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 0, err.decode()
    assert "link hold 1." in err.decode() and ", resumed" in err.decode()
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert "hold_end" in names and "failsafe" not in names and "abort" not in names
    (hold,) = [r for r in recs if r["type"] == "hold"]
    assert hold["resumed"] and 0.8 <= hold["hold_s"] <= 1.4
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"


async def test_relay_failsafe_aborts_table_and_ground_station_lands(tmp_path: Path) -> None:
    """Freeze the ground station (SIGSTOP) until the real relay's watchdog reaches stage 2
    (v3: link_timeout 0.5 s + hold_timeout 3 s), shorter than the ground station's own
    silence limit (hold_timeout + 1.5 s): it sees FAILSAFE and lands."""
    logs = tmp_path / "logs"
    proc, _ = await start_sim_flight(tmp_path, logs, "--failsafe-duration", "1")
    proc.send_signal(signal.SIGSTOP)
    await asyncio.sleep(4.0)  # the stimulus: 4 s of silence
    proc.send_signal(signal.SIGCONT)
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 1, err.decode()
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    ev = [(r["t"], r["name"]) for r in recs if r["type"] == "event"]
    names = [n for _, n in ev]
    assert "failsafe" in names and "abort" in names
    t_fs = next(t for t, n in ev if n == "failsafe")
    late = [r for r in recs if r["type"] == "setpoint" and r["t"] > t_fs]
    assert late and all(r["source"] in ("abort", "disarm") for r in late), "never resumes"
    assert all(r["power"] <= 0.3 + 1e-6 for r in late)
    assert late[-1]["flags"] == 0
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "aborted"
    assert "flight report: aborted" in out.decode()
    assert leftovers(tmp_path) == []


async def test_sigkilled_ground_station_leaves_no_simulator_behind(tmp_path: Path) -> None:
    proc, _ = await start_sim_flight(tmp_path, tmp_path / "logs", row="30,0,0,0,30")
    (simdir,) = leftovers(tmp_path)
    pids = _pids_mentioning(str(simdir))
    assert len(pids) == 2  # quad-sim and relay
    proc.kill()
    await proc.wait()
    async with asyncio.timeout(15):
        for pid in pids:
            await _exited(pid)


async def _exited(pid: int) -> None:
    """Wait for a process that is not our child to exit: a pidfd turns readable."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    except (AttributeError, OSError) as exc:  # no pidfds here (old kernel, sandbox)
        pytest.skip(f"cannot watch process {pid} exit without pidfd_open: {exc}")
    loop = asyncio.get_running_loop()
    gone: asyncio.Future[None] = loop.create_future()

    def done() -> None:
        if not gone.done():
            gone.set_result(None)

    loop.add_reader(fd, done)
    try:
        await gone
    finally:
        loop.remove_reader(fd)
        os.close(fd)


def _pids_mentioning(text: str) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            out.append(int(p.name))
    return out


async def test_refuses_to_arm_when_the_real_relay_has_no_serial_link(tmp_path: Path) -> None:
    """A real relay whose flight controller is absent reports serial down: no arming."""
    import socket

    from groundstation.simstack import _NotifyProtocol, free_udp_port, script
    from shared.envelope import write_key_file

    key = tmp_path / "key"
    write_key_file(key)
    (tmp_path / "state").mkdir()
    notify = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_NotifyProtocol, sock=sock)
    port = free_udp_port()
    relay = await asyncio.create_subprocess_exec(
        script("relay"),
        "--serial",
        str(tmp_path / "no-such-tty"),
        "--listen",
        f"127.0.0.1:{port}",
        "--key",
        str(key),
        env=dict(os.environ, NOTIFY_SOCKET=str(notify)),
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        await asyncio.wait_for(proto.ready, 15)
        table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
        r = await run_gs(
            "fly",
            str(table),
            "--relay",
            f"127.0.0.1:{port}",
            "--key",
            str(key),
            "--log",
            str(tmp_path / "logs"),
        )
        assert r.rc == 3, r.err
        assert "serial link to the flight controller is down" in r.err and "not arming" in r.err
        assert not list((tmp_path / "logs").glob("*")) if (tmp_path / "logs").exists() else True
    finally:
        transport.close()
        relay.terminate()
        await relay.wait()


async def test_real_controller_refusing_to_arm_ends_the_flight_exit_4(tmp_path: Path) -> None:
    """quad-sim whose gyro calibration lasts 10 s refuses ARM: nothing is flown, exit 4."""
    cfg = tmp_path / "slowcal.toml"
    cfg.write_text("[controller.MPU6050]\ngyro_cal_s = 10.0\n", encoding="utf-8")
    truth = tmp_path / "truth.jsonl"
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    async with SimStack(extra_sim_args=["--config", str(cfg)]) as stack:
        stack.keep_truth_log(truth)
        assert stack.relay is not None and stack.key_path is not None
        link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
        r = await run_gs("fly", str(table), *link, "--log", str(tmp_path / "logs"), "--no-plot")
        assert r.rc == 4, r.err
        assert "controller refused to arm (ARM_REFUSED)" in r.err and "Traceback" not in r.err
        e = await run_gs("errors", *link)
        assert e.rc == 0 and "ARM_REFUSED" in e.out and "ARMED" not in e.out.replace("_ARM", "")
    (log,) = (tmp_path / "logs").glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert recs[-1]["type"] == "end" and recs[-1]["exit_code"] == 4
    assert not [r for r in recs if r["type"] == "setpoint" and r["power"] > 0]
    states = [json.loads(line) for line in truth.read_text().splitlines()]
    assert states and not any(x["armed"] for x in states)  # the simulator never armed


def truth_landing(truth: Path) -> tuple[float, float, float]:
    """(highest z, the vertical speed at the last touchdown, seconds from that touchdown
    to the disarm) from a quad-sim truth log (``pos``, ``vel``, ``armed``)."""
    recs = [json.loads(x) for x in truth.read_text().splitlines() if x]
    top = max(r["pos"][2] for r in recs)
    down = max(i for i in range(1, len(recs)) if recs[i]["pos"][2] == 0.0 < recs[i - 1]["pos"][2])
    speed = -min(r["vel"][2] for r in recs[max(0, down - 5) : down])
    disarm = next(r["t"] for r in recs[down:] if not r["armed"])
    return top, speed, disarm - recs[down]["t"]


async def test_ctrl_c_in_the_air_lands_and_waits_for_the_controller(tmp_path: Path) -> None:
    """The abort's FAILSAFE setpoints make the simulated controller land itself; the ground
    station stops only once LIST_CHECKER shows it disarmed on touchdown (not on a timer)."""
    table = write_table(tmp_path / "t.csv", "55,0,0,0,1\n50,0,0,0,60\n")
    logs = tmp_path / "logs"
    proc = await asyncio.create_subprocess_exec(
        GS, "fly", str(table), "--sim", "--log", str(logs), "--no-plot",
        env=sim_env(tmp_path), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    assert proc.stderr is not None
    seen = b""
    async with asyncio.timeout(30):
        while b"row 2/2" not in (line := await proc.stderr.readline()):
            seen += line
    await asyncio.sleep(1.0)  # a few metres up
    proc.send_signal(signal.SIGINT)
    _, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 1, err.decode()
    progress = (seen + line + err).decode()
    assert "  on the ground  " in progress and "  airborne  " in progress, progress
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert "abort" in names and "controller_disarmed" in names and "abort_timeout" not in names
    aborts = [r for r in recs if r["type"] == "setpoint" and r["source"] == "abort"]
    assert aborts and all(r["flags"] == 3 and r["angle_x"] == 0 for r in aborts)  # ARM|FAILSAFE
    assert any(r["type"] == "vertical" for r in recs)
    assert any(r["type"] == "truth" for r in recs)  # the simulator's truth, live (dashboard)
    top, speed, disarm_s = truth_landing(log.with_name(log.stem + "-truth.jsonl"))
    assert top > 1.5
    assert speed < 1.5, speed  # the bar; the target (1.0) is measured in bench/
    assert 0.0 < disarm_s < 2.0
    assert leftovers(tmp_path) == []
