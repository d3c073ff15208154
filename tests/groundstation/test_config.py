"""Settings: defaults < TOML file < QUADLINK_GS_* environment < command-line options."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from groundstation.cli import apply_config, build_parser
from groundstation.config import ConfigError, load_config

from .helpers import TABLES, run_gs


def test_priorities(tmp_path: Path) -> None:
    f = tmp_path / "gs.toml"
    f.write_text('relay = "10.0.0.2:14650"\nmax_tilt = 12\nlog = "~/fl"\nfailsafe_power = 0.25\n')
    cfg = load_config(f, {"QUADLINK_GS_MAX_TILT": "8"})
    assert str(cfg.relay) == "10.0.0.2:14650" and cfg.max_tilt == 8.0
    assert cfg.log == Path("~/fl").expanduser() and cfg.failsafe_duration == 120.0
    os.environ["QUADLINK_GS_CONFIG"] = str(f)
    try:
        args = build_parser().parse_args(["fly", "t.csv", "--max-tilt", "5"])
        apply_config(args)
        assert args.max_tilt == 5.0 and args.failsafe_power == 0.25
        assert str(args.relay) == "10.0.0.2:14650"
        args = build_parser().parse_args(["fly", "t.csv", "--sim"])
        apply_config(args)
        assert args.relay is None and args.key is None  # --sim brings its own
    finally:
        del os.environ["QUADLINK_GS_CONFIG"]


def test_bad_settings_are_one_line(tmp_path: Path) -> None:
    f = tmp_path / "gs.toml"
    f.write_text("max_tilt = 120\n")
    with pytest.raises(ConfigError, match=r"gs\.toml: max_tilt: "):
        load_config(f, {})
    f.write_text("speed = 1\n")
    with pytest.raises(ConfigError, match=r"gs\.toml: speed: "):
        load_config(f, {})
    with pytest.raises(ConfigError, match="QUADLINK_GS_FAILSAFE_POWER: 'x' is not a number"):
        load_config(None, {"QUADLINK_GS_FAILSAFE_POWER": "x"})
    with pytest.raises(ConfigError, match="QUADLINK_GS_RELAY: relay: "):
        load_config(None, {"QUADLINK_GS_RELAY": "nohost"})


async def test_cli_reads_config(tmp_path: Path) -> None:
    f = tmp_path / "gs.toml"
    f.write_text("max_tilt = 4\n")
    r = await run_gs("--config", str(f), "check", str(TABLES / "thesis-table1.csv"))
    assert r.rc == 2 and "beyond the maximum tilt ±4" in r.err
    f.write_text("max_tilt = [\n")
    r = await run_gs("--config", str(f), "check", str(TABLES / "thesis-table1.csv"))
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1


def test_listen_setting_and_link_choice(tmp_path: Path) -> None:
    f = tmp_path / "gs.toml"
    f.write_text('listen = "0.0.0.0:14651"\nlisten_timeout = 12\n')
    cfg = load_config(f, {})
    assert str(cfg.listen) == "0.0.0.0:14651" and cfg.listen_timeout == 12.0
    assert load_config(f, {"QUADLINK_GS_LISTEN_TIMEOUT": "5"}).listen_timeout == 5.0
    os.environ["QUADLINK_GS_CONFIG"] = str(f)
    try:
        args = build_parser().parse_args(["modules"])
        apply_config(args)
        assert str(args.listen) == "0.0.0.0:14651" and args.relay is None
        args = build_parser().parse_args(["modules", "--relay", "10.0.0.2:14650"])
        apply_config(args)  # a link on the command line replaces the file's
        assert str(args.relay) == "10.0.0.2:14650" and args.listen is None
        f.write_text('relay = "10.0.0.2:14650"\n')
        args = build_parser().parse_args(["modules", "--listen", "0.0.0.0:14651"])
        apply_config(args)
        assert str(args.listen) == "0.0.0.0:14651" and args.relay is None
    finally:
        del os.environ["QUADLINK_GS_CONFIG"]
    f.write_text('relay = "10.0.0.2:14650"\nlisten = "0.0.0.0:14651"\n')
    with pytest.raises(ConfigError, match="relay and listen exclude each other"):
        load_config(f, {})


def test_flags_are_the_top_layer_and_named_in_errors(tmp_path: Path) -> None:
    f = tmp_path / "gs.toml"
    f.write_text('listen = "0.0.0.0:14651"\nmax_tilt = 12\n')
    env = {"QUADLINK_GS_MAX_TILT": "8"}
    cfg = load_config(f, env, {"max_tilt": 5.0, "relay": "10.0.0.2:14650"}, ("relay", "listen"))
    assert cfg.max_tilt == 5.0 and str(cfg.relay) == "10.0.0.2:14650" and cfg.listen is None
    with pytest.raises(ConfigError, match=r"^--max-tilt: max_tilt: "):
        load_config(f, env, {"max_tilt": 120.0})
    with pytest.raises(ConfigError, match="relay and listen exclude each other"):
        load_config(f, env, {"relay": "10.0.0.2:14650"})  # without the link-choice rule
