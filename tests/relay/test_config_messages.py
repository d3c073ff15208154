"""The relay's settings errors: one line each (a non-UTF-8 --config, a missing setting)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

RELAY = str(Path(sys.executable).parent / "relay")


def _relay(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("QUADLINK_RELAY_")}
    return subprocess.run(
        [RELAY, *args], capture_output=True, text=True, env=env, timeout=30, check=False
    )


def test_a_non_utf8_config_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "relay.toml"
    bad.write_bytes(b'serial = "/dev/ttyACM0"\nlisten = "\xff\xfe"\n')
    r = _relay("--config", str(bad))
    assert r.returncode == 2
    assert r.stderr == f"relay: {bad}: not UTF-8 text (byte 34)\n", r.stderr


def test_a_missing_setting_says_how_to_give_it() -> None:
    r = _relay("--serial", "/dev/null", "--insecure")
    assert r.returncode == 2
    assert r.stderr == (
        "relay: listen: required (give --listen, QUADLINK_RELAY_LISTEN or listen in --config)\n"
    ), r.stderr
