"""The deployment files in deploy/ are usable as shipped."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.relay.helpers import RELAY

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def test_example_toml_is_valid_and_safe() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("QUADLINK_RELAY_")}
    r = subprocess.run(
        [RELAY, "--config", str(DEPLOY / "relay.example.toml"), "--print-config"],
        capture_output=True,
        text=True,
        env=env,
        timeout=30,
    )
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)
    assert cfg["insecure"] is False
    assert cfg["link_timeout"] == 0.5 and cfg["failsafe_power"] == 0.3
    assert cfg["fc"] == "betaflight"  # the vehicle of docs/DEPLOY.md
    assert cfg["failsafe_duration"] == 120.0  # the backstop, either controller
    assert cfg["http"]["host"] == "127.0.0.1"  # unauthenticated: loopback by default


@pytest.mark.parametrize(
    ("name", "binary", "lines"),
    [
        (
            "quadlink-relay.service",
            "relay",
            ("Type=notify", "WatchdogSec=", "Restart=always", "User=quadlink", "Group=dialout"),
        ),
        (
            "quadlink-reflector.service",
            "quadlink-reflector",
            ("Restart=always", "DynamicUser=yes", "--pair pi1:14700:14701"),
        ),
    ],
)
def test_systemd_unit(tmp_path: Path, name: str, binary: str, lines: tuple[str, ...]) -> None:
    text = (DEPLOY / name).read_text()
    for line in lines:
        assert line in text, line
    exec_start = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    args = exec_start.removeprefix("ExecStart=").split()
    assert args[0] == f"/opt/quadlink/bin/{binary}"
    assert (
        subprocess.run(  # the options as shipped parse (--help stops after parsing them)
            [str(Path(RELAY).with_name(binary)), *args[1:], "--help"],
            capture_output=True,
            timeout=30,
            check=False,
        ).returncode
        == 0
    )
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not installed")
    unit = tmp_path / name
    unit.write_text(text.replace(f"/opt/quadlink/bin/{binary}", str(Path(RELAY).with_name(binary))))
    r = subprocess.run(
        [analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    # Unknown keys, bad values ("Failed to parse ...") are reported against the file.
    problems = [line for line in (r.stdout + r.stderr).splitlines() if str(unit) in line]
    assert not problems, problems


def test_udev_rule_names_the_device() -> None:
    rules = [
        line
        for line in (DEPLOY / "99-quadlink-fc.rules").read_text().splitlines()
        if line and not line.startswith("#")
    ]
    assert len(rules) == 1
    assert 'SUBSYSTEM=="tty"' in rules[0] and 'SYMLINK+="quadlink-fc"' in rules[0]
    assert 'GROUP="dialout"' in rules[0]
    # Betaflight's STM32 virtual COM port; the AT32 line is there, commented out
    assert 'ATTRS{idVendor}=="0483", ATTRS{idProduct}=="5740"' in rules[0]
    assert 'ENV{ID_MM_DEVICE_IGNORE}="1"' in rules[0]  # ModemManager leaves the port alone
    assert 'ATTRS{idVendor}=="2e3c"' in (DEPLOY / "99-quadlink-fc.rules").read_text()
