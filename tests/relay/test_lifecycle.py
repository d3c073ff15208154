"""Start, stop, restart, replug and configuration of the real `relay` process."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from shared.envelope import write_key_file
from shared.ids import Module
from shared.messages import RequestMeasurement, Setpoint, encode
from tests.relay.conftest import Rig, base_args, running_rig
from tests.relay.helpers import RELAY, Ground, Pty, RelayProc, http_get, make_key


async def test_replug_reopens_within_a_second(rig: Rig) -> None:
    n = len(rig.relay.notify.messages)
    await rig.relay.notify.wait_status("serial=up")
    g, pty = rig.ground, rig.pty
    first = g.send(RequestMeasurement(Module.MPU6050), seq=1)
    assert await pty.wait_bytes(len(first)) == first
    # Unplug: the pty master goes away, the device path with it.
    n = len(rig.relay.notify.messages)
    pty.close()
    await rig.relay.notify.wait_status("serial=down", since=n, within=3)
    code, _ = await http_get(rig.relay.http, "/healthz")
    assert code == 503
    await g.wait(lambda: g.session_statuses()[-1].serial_up is False, within=3)
    await asyncio.sleep(0.5)  # stays away for a while; the relay keeps running
    assert rig.relay.proc.returncode is None
    n = len(rig.relay.notify.messages)
    t_back = time.monotonic()
    pty.raw.clear()
    pty.frames.clear()
    pty.open()
    await rig.relay.notify.wait_status("serial=up", since=n, within=3)
    assert time.monotonic() - t_back < 1.0
    again = g.send(RequestMeasurement(Module.MPU6050), seq=2)
    assert await pty.wait_bytes(len(again)) == again
    assert "serial" in rig.relay.log() and "lost" in rig.relay.log()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
async def test_restart_never_accepts_a_replay(tmp_path: Path, sig: int) -> None:
    """No state on disk, and still nothing recorded before a restart is ever accepted:
    the restarted relay has no session, and the next session has a new key."""
    async with running_rig(tmp_path) as rig:
        await rig.relay.notify.wait_status("serial=up")
        g = rig.ground
        captured = [g.sealed(encode(RequestMeasurement(Module.MPU6050), seq)) for seq in range(3)]
        for d in captured:
            g.send_raw(d)
        await rig.pty.wait_frames(3)
        rc = await rig.relay.stop(sig)
        assert rc == (0 if sig == signal.SIGTERM else -signal.SIGKILL)
        rig.relay = await RelayProc.start(tmp_path, *rig.args(), log_name="relay2.log")
        g.relay = rig.relay.listen
        await rig.relay.notify.wait_status("serial=up")
        for d in captured:  # an attacker replays what it captured before the restart
            g.send_raw(d)
        assert await g.join()  # the ground station at once gets a new session
        for d in captured:  # ... and into the new session
            g.send_raw(d)
        fresh = g.send(RequestMeasurement(Module.PWM_OUT), seq=9)
        await rig.pty.wait_frames(4)
        assert rig.pty.raw.endswith(fresh)
        assert [f.seq for _, f in rig.pty.frames] == [0, 1, 2, 9]
        _, text = await http_get(rig.relay.http, "/metrics")
        assert 'quadlink_relay_datagrams_rejected_total{reason="no_session"} 3' in text
        assert 'quadlink_relay_datagrams_rejected_total{reason="bad_tag"} 3' in text


async def test_state_dir_is_deprecated_but_works(tmp_path: Path) -> None:
    """An old command line or unit file with --state-dir keeps starting the relay."""
    state = tmp_path / "state"
    async with running_rig(tmp_path, "--state-dir", str(state)) as rig:
        await rig.relay.notify.wait_status("serial=up")
        sent = rig.ground.send(Setpoint(0.0), seq=3)
        assert await rig.pty.wait_bytes(len(sent)) == sent
        log = rig.relay.log()
        assert log.count("state_dir is deprecated and ignored") == 1, log
        assert "WARNING" in log and not state.exists()
    r = run_relay(
        "--serial", "/dev/null", "--listen", "127.0.0.1:0", "--key", str(rig.key_path),
        "--state-dir", str(state), "--print-config",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
async def test_signal_shuts_down_cleanly_within_a_second(rig: Rig, sig: int) -> None:
    await rig.relay.notify.wait_status("serial=up")
    rig.ground.send(Setpoint(0.3, flags=1))  # armed and linked: tasks are busy
    await rig.pty.wait_frames(1)
    t0 = time.monotonic()
    rc = await rig.relay.stop(sig)
    assert time.monotonic() - t0 < 1.0
    assert rc == 0
    assert rig.relay.notify.count("STOPPING") == 1
    assert "Traceback" not in rig.relay.log()
    assert "stopped" in rig.relay.log()


async def test_sd_notify_watchdog_pings(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    relay = await RelayProc.start(
        tmp_path, *base_args(tmp_path, key_path, http=False), env={"WATCHDOG_USEC": "400000"}
    )
    try:
        await asyncio.sleep(1.0)
        assert 3 <= relay.notify.count("WATCHDOG") <= 8
    finally:
        await relay.stop()


# ---------------------------------------------------------------- configuration


def run_relay(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    full = {k: v for k, v in os.environ.items() if not k.startswith("QUADLINK_RELAY_")}
    full.update(env or {})
    return subprocess.run([RELAY, *args], capture_output=True, text=True, env=full, timeout=30)


def test_config_precedence(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    toml = tmp_path / "relay.toml"
    toml.write_text(
        'serial = "/dev/ttyFILE"\nlisten = "0.0.0.0:5000"\n'
        f'key = "{key_path}"\nlink_timeout = 0.7\nfailsafe_power = 0.25\nbaud = 57600\n'
    )
    env = {"QUADLINK_RELAY_LINK_TIMEOUT": "0.8", "QUADLINK_RELAY_FAILSAFE_POWER": "0.2"}
    r = run_relay("--config", str(toml), "--link-timeout", "0.9", "--print-config", env=env)
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)
    assert cfg["link_timeout"] == 0.9  # flag beats env beats file
    assert cfg["failsafe_power"] == 0.2  # env beats file
    assert cfg["baud"] == 57600  # file beats default
    assert cfg["failsafe_duration"] == 120.0  # default (the project's controller lands itself)
    assert cfg["serial"] == "/dev/ttyFILE"
    assert cfg["listen"] == {"host": "0.0.0.0", "port": 5000}


@pytest.mark.parametrize(
    ("args", "env", "expect"),
    [
        (
            [],
            {"QUADLINK_RELAY_LINK_TIMEOUT": "-1"},
            "relay: link_timeout: must be > 0, got -1 (from QUADLINK_RELAY_LINK_TIMEOUT)",
        ),
        (["--failsafe-power", "1.5"], {}, "relay: failsafe_power: must be <= 1"),
        (["--baud", "fast"], {}, "relay: baud: "),
        (["--listen", "nowhere"], {}, "relay: listen: "),
        (["--link-timeout", "nan"], {}, "relay: link_timeout: "),
        (["--log-level", "LOUD"], {}, "relay: log_level: must be one of"),
        (["--max-age", "0"], {}, "relay: max_age: must be > 0"),
        (["--bogus"], {}, "relay: unrecognized arguments: --bogus"),
    ],
)
def test_bad_setting_is_one_line_and_exit_2(
    tmp_path: Path, args: list[str], env: dict[str, str], expect: str
) -> None:
    key_path, _ = make_key(tmp_path)
    base = ["--serial", "/dev/null", "--listen", "127.0.0.1:0", "--key", str(key_path)]
    r = run_relay(*base, *args, env=env)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith(expect), r.stderr
    assert "Traceback" not in r.stderr


def test_bad_files_are_one_line_and_exit_2(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    base = ["--serial", "/dev/null", "--listen", "127.0.0.1:0"]
    cases: list[tuple[list[str], str]] = []
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("link_timeout = = 3\n")
    cases.append((["--config", str(bad_toml), "--key", str(key_path)], "line 1"))
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("link_timout = 3\n")
    cases.append((["--config", str(unknown), "--key", str(key_path)], "link_timout: unknown"))
    wide = tmp_path / "wide.key"
    write_key_file(wide)
    wide.chmod(0o644)
    cases.append((["--key", str(wide)], "readable by group or others"))
    cases.append((["--key", str(tmp_path / "missing.key")], "key file not found"))
    cases.append(([], "key: required"))
    for extra, expect in cases:
        r = run_relay(*base, *extra)
        assert r.returncode == 2, (extra, r.stderr)
        assert r.stderr.count("\n") == 1, r.stderr
        assert r.stderr.startswith("relay: ") and expect in r.stderr, r.stderr


def test_port_in_use_is_one_line(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind(("127.0.0.1", 0))
        r = run_relay(
            "--serial",
            str(tmp_path / "fc"),
            "--listen",
            f"127.0.0.1:{other.getsockname()[1]}",
            "--key",
            str(key_path),
        )
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("relay: listen: cannot bind UDP") and "Traceback" not in r.stderr


async def test_missing_device_at_start_keeps_running(tmp_path: Path) -> None:
    key_path, key = make_key(tmp_path)
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    try:
        g = await Ground.open(key, relay.listen)
        assert await g.join()
        assert g.session_statuses()[0].serial_up is False
        assert relay.log().count("not available") == 1  # reported once, not every retry
        pty = Pty(tmp_path / "fc")
        await relay.notify.wait_status("serial=up", within=3)
        pty.close()
        g.close()
    finally:
        await relay.stop()


async def test_flapping_device_does_not_flood_the_log(rig: Rig) -> None:
    notify, pty = rig.relay.notify, rig.pty
    await notify.wait_status("serial=up")
    for _ in range(5):
        n = len(notify.messages)
        pty.close()
        await notify.wait_status("serial=down", since=n, within=3)
        n = len(notify.messages)
        pty.open()
        await notify.wait_status("serial=up", since=n, within=3)
    log = rig.relay.log()
    assert log.count("lost; reopening") == 1, log  # the first; the rest within 10 s are DEBUG
    assert rig.relay.proc.returncode is None
