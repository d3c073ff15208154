"""The ports, addresses and defaults the docs quote are the code's.

Facts come from the code (``shared.defaults``, ``relay.config.RelayConfig``); the text is
every ``docs/*.md``, the README, ``deploy/`` (units, udev rule, example TOML, scripts) and
the Dockerfile. What is checked:

* every ``HOST:PORT`` quoted is a port the project uses (the relay's, the dial-mode and
  reflector ports, the relay's HTTP, the dashboard, Betaflight SITL's), a port on a
  documentation address (RFC 5737: 192.0.2.x, 198.51.100.x, 203.0.113.x, a NAT's) or an
  ephemeral one (a log excerpt's source port);
* every ``/healthz`` URL is the relay's loopback address (it is unauthenticated);
* ``deploy/relay.example.toml`` holds the code's defaults, and leaves the per-controller
  failsafe_duration to the code;
* docs/RELAY.md's settings table gives the code's default for every setting;
* the Dockerfile's and deploy/image-foreign.sh's environment are the conventions;
* a sentence that gives a default for ``failsafe_duration``, ``failsafe_power``,
  ``link_timeout`` or ``max_age`` gives the code's.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from onboard.betaflight_sitl import MSP_PORT as SITL_MSP_PORT
from relay.config import RelayConfig
from shared import defaults

ROOT = Path(__file__).resolve().parents[1]
TEXTS = sorted(
    [
        *ROOT.glob("docs/*.md"),
        ROOT / "README.md",
        ROOT / "Dockerfile",
        *(p for p in ROOT.glob("deploy/*") if p.is_file()),
    ]
)
DASHBOARD_PORT = 8765
SITL_UDP_PORTS = {9001, 9002, 9003, 9004}
HTTP_HOST, HTTP_PORT = defaults.RELAY_HTTP.rsplit(":", 1)
PORTS = {
    0,  # a free port (tests, examples on loopback)
    defaults.RELAY_UDP_PORT,
    defaults.DIAL_UDP_PORT,
    int(HTTP_PORT),
    defaults.REFLECTOR_RELAY_PORT,
    defaults.REFLECTOR_GS_PORT,
    defaults.REFLECTOR_GS_PORT + 1,  # a second pair in the reflector's examples
    defaults.REFLECTOR_GS_PORT + 2,
    DASHBOARD_PORT,
    SITL_MSP_PORT,
    *SITL_UDP_PORTS,
}
HOST = (
    r"(?:\d{1,3}(?:\.\d{1,3}){3}|localhost|PI|<pi>|\[[0-9a-fA-F:]+\]"
    r"|[\w-]+(?:\.[\w-]+)*\.(?:org|com|net|example))"
)
HOSTPORT = re.compile(rf"(?<![\w.:/-])({HOST}):(\d{{1,5}})\b")
DOC_NETS = ("192.0.2.", "198.51.100.", "203.0.113.")
EPHEMERAL = range(32768, 61000)
"""Linux's ephemeral ports: a log excerpt's source port (never one to configure)."""


def _texts() -> list[tuple[Path, str]]:
    return [(p, p.read_text(encoding="utf-8")) for p in TEXTS]


def _where(path: Path, text: str, pos: int) -> str:
    return f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, pos) + 1}"


def test_every_quoted_port_is_one_the_project_uses() -> None:
    bad = []
    for path, text in _texts():
        for m in HOSTPORT.finditer(text):
            host, port = m[1], int(m[2])
            if host.startswith(DOC_NETS) or port in PORTS or port in EPHEMERAL:
                continue
            bad.append(f"{_where(path, text, m.start())}: {m[0]}")
    assert not bad, "ports the code does not use:\n" + "\n".join(bad)


def test_the_health_endpoint_is_quoted_on_loopback_only() -> None:
    bad = []
    for path, text in _texts():
        for m in re.finditer(r"([\w.<>\[\]:-]+)/healthz", text):
            where = m[1].removeprefix("http://")
            if ":" not in where or where.startswith(("$", "{")):
                continue  # the path alone, or a variable
            host, _, port = where.rpartition(":")
            if (host, port) != (HTTP_HOST, HTTP_PORT) and port != "0":
                bad.append(f"{_where(path, text, m.start())}: {m[0]}")
    assert not bad, f"/healthz is at {defaults.RELAY_HTTP} (loopback):\n" + "\n".join(bad)


def test_the_example_settings_are_the_codes_defaults() -> None:
    toml_text = (ROOT / "deploy" / "relay.example.toml").read_text()
    cfg = tomllib.loads(toml_text)
    fields = RelayConfig.model_fields
    assert cfg["listen"] == f"0.0.0.0:{defaults.RELAY_UDP_PORT}"
    assert cfg["http"] == defaults.RELAY_HTTP
    for name in ("link_timeout", "failsafe_power", "max_age", "baud"):
        assert cfg[name] == fields[name].default, name
    # the backstop is the code's: left out, and named right
    assert "failsafe_duration" not in cfg
    assert f"# failsafe_duration = {defaults.FAILSAFE_DURATION_S}" in toml_text
    assert f"--failsafe-duration`, {defaults.BETAFLIGHT_LANDING_TIME_S:g} s" in toml_text


def test_relay_md_settings_table_gives_the_codes_defaults() -> None:
    text = (ROOT / "docs" / "RELAY.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| `QUADLINK_RELAY_\w+` \| ([^|]+) \|", text, re.M)
    assert len(rows) >= 10, rows
    fields = RelayConfig.model_fields
    for name, shown in rows:
        assert name in fields, f"RELAY.md documents {name}, the relay has no such setting"
        default = fields[name].default
        if isinstance(default, bool):
            assert shown.strip() == str(default).lower(), (name, shown)
        elif isinstance(default, int | float):
            first = float(re.findall(r"\d+(?:\.\d+)?", shown)[0])
            assert first == default, (name, shown, default)
    documented = {n for n, _ in rows}
    assert documented == set(fields), set(fields) ^ documented
    line = next(ln for ln in text.splitlines() if ln.startswith("| `failsafe_duration`"))
    assert f"{defaults.FAILSAFE_DURATION_S:g} (`shared/defaults.py`, either `fc`)" in line


@pytest.mark.parametrize("name", ["Dockerfile", "deploy/image-foreign.sh"])
def test_the_images_environment_is_the_conventions(name: str) -> None:
    text = (ROOT / name).read_text()
    assert f"QUADLINK_RELAY_LISTEN=0.0.0.0:{defaults.RELAY_UDP_PORT}" in text
    assert f"QUADLINK_RELAY_HTTP={defaults.RELAY_HTTP}" in text
    assert f"{defaults.RELAY_UDP_PORT}/udp" in text


FACTS = {
    "failsafe_duration": {
        defaults.FAILSAFE_DURATION_S,
        defaults.BETAFLIGHT_LANDING_TIME_S,
    },
    "failsafe_power": {defaults.FAILSAFE_POWER},
    "link_timeout": {defaults.LINK_TIMEOUT_S},
    "max_age": {defaults.MAX_AGE_S},
}


@pytest.mark.parametrize("setting", sorted(FACTS))
def test_a_default_the_docs_give_is_the_codes(setting: str) -> None:
    """``failsafe_duration`` ... default 120 s / ``link_timeout`` (default 0.5 s) ..."""
    words = setting.replace("_", "[_ -]")
    pattern = re.compile(
        rf"{words}`?\)?[^.\n|`]{{0,40}}?\bdefaults?\b[^0-9\n|`]{{0,12}}(\d+(?:\.\d+)?)", re.I
    )
    bad = []
    for path, text in _texts():
        for m in pattern.finditer(text):
            if float(m[1]) not in FACTS[setting]:
                bad.append(f"{_where(path, text, m.start())}: {m[0]}")
    assert not bad, f"{setting}'s default is {sorted(FACTS[setting])}:\n" + "\n".join(bad)
