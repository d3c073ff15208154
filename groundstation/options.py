"""The ground station's typed options: what :mod:`groundstation.cli` makes of the arguments.

The CLI parses the command line, fills what was not given from the settings
(:mod:`groundstation.config`: defaults < TOML < environment < options), and turns the result
into ONE frozen :class:`Options`; everything below the CLI (the session, the admin
commands, the operator commands) takes that object, never an ``argparse.Namespace``.

* ``link`` is set for the commands that talk to a relay (``fly``, ``joystick``, admin),
* ``flight`` for the commands that fly (``fly``, ``joystick``),
* the other fields are the command's own (``check TABLE``, ``report LOG``, ``sim``, ...).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation.client import LISTEN_TIMEOUT_S
from groundstation.config import DEFAULT_HELLO_TIMEOUT_S
from groundstation.errors import GroundStationError
from groundstation.flight import DEFAULT_FAILSAFE_DURATION_S, DEFAULT_FAILSAFE_POWER
from groundstation.mavlink_udp import MavlinkUrl
from shared.models import DEFAULT_MAX_TILT_DEG, HostPort


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("quadlink")
    except Exception:
        return "unknown"


VERSION = _version()
PROG = "groundstation"


class UsageError(GroundStationError):
    """Bad command-line input: one line, exit 2."""


def err(msg: str) -> None:
    """One user-facing error line on stderr, ``groundstation: msg``."""
    print(f"{PROG}: {msg}", file=sys.stderr)


@dataclass(frozen=True)
class LinkOptions:
    """How to reach the controller: ``--relay``, ``--listen`` or ``--sim``, and the key."""

    relay: HostPort | None = None
    listen: HostPort | None = None
    listen_timeout_s: float = LISTEN_TIMEOUT_S
    key: Path | None = None
    sim: bool = False
    seed: int = 1
    hello_timeout_s: float = DEFAULT_HELLO_TIMEOUT_S
    fc: str | None = None
    """With ``--sim``: the simulated flight controller (None: the project's own)."""
    sitl: Path | None = None
    """With ``--sim --fc betaflight``: the SITL binary (None: ``make betaflight-sitl``'s)."""
    link_trace: Path | None = None
    """With ``--sim``: an RTT trace replayed between ground station and relay (docs/LINK.md)."""
    link_start_s: float = 0.0
    """With ``--link``: where in the trace the replay starts (s)."""

    def modes(self) -> list[str]:
        """The link options given (more than one is a usage error)."""
        given = (
            ("--relay", self.relay is not None),
            ("--listen", self.listen is not None),
            ("--sim", self.sim),
        )
        return [opt for opt, on in given if on]


@dataclass(frozen=True)
class FlightOptions:
    """What a flight (``fly``, ``joystick``) adds: log, dashboard, limits, abort settings."""

    log: Path = Path("flights")
    dashboard: HostPort | None = None
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG
    failsafe_power: float = DEFAULT_FAILSAFE_POWER
    failsafe_duration_s: float = DEFAULT_FAILSAFE_DURATION_S
    no_plot: bool = False
    mavlink: MavlinkUrl | None = None
    """``--mavlink URL`` (``groundstation mavlink URL``): the MAVLink endpoint of the flight."""
    sysid: int = 1
    """The vehicle's MAVLink system id (``--sysid``)."""


@dataclass(frozen=True)
class Options:
    """One command line, typed; ``command`` (and ``param_cmd``) choose what runs."""

    command: str
    param_cmd: str | None = None
    verbose: bool = False
    link: LinkOptions | None = None
    flight: FlightOptions | None = None
    # the commands' own arguments
    table: Path | None = None  # check, fly
    stream: bool = False  # fly: stream the rows (not played by a v3 relay)
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG  # check
    sim: bool = False  # check --sim; the link's own is link.sim
    seed: int = 1  # check --sim, sim
    fc: str | None = None  # check --sim (fly's is link.fc)
    airframe: Path | None = None  # check --sim, fly: the airframe file of the preflight
    listen: HostPort | None = None  # sim (the relay's address)
    key: Path | None = None  # sim (created if missing)
    keyfile: Path | None = None  # keygen
    force: bool = False  # keygen
    json: bool = False  # admin, report
    mapping: Path | None = None  # joystick
    keyboard: bool = False  # joystick
    list_devices: bool = False  # joystick
    list_duration_s: float | None = None  # joystick
    module: str = ""  # param
    name: str = ""  # param get/set
    value: str = ""  # param set
    logfile: Path | None = None  # plot, report, replay
    out: Path | None = None  # plot
    dashboard: HostPort | None = None  # replay
    speed: float = 1.0  # replay
    linger_s: float = math.inf  # replay
    seconds: float = 60.0  # link-test
    record: Path | None = None  # link-test
    link_trace: Path | None = None  # sim --link
    link_start_s: float = 0.0  # sim --link-start

    @property
    def admin_command(self) -> str:
        """``modules``, ``param list``, ... (the admin table's key)."""
        return self.command if self.param_cmd is None else f"{self.command} {self.param_cmd}"

    def need_link(self) -> LinkOptions:
        assert self.link is not None, f"{self.command} takes no link options"
        return self.link

    def need_flight(self) -> FlightOptions:
        assert self.flight is not None, f"{self.command} does not fly"
        return self.flight

    def need_path(self, value: Path | None) -> Path:
        assert value is not None, f"{self.command}: a path argument is missing"
        return value

    @classmethod
    def from_namespace(cls, ns: Any) -> Options:
        """The parsed (and settings-filled) arguments as one frozen object."""

        def get(name: str, default: Any = None) -> Any:
            v = getattr(ns, name, None)
            return default if v is None else v

        link = flight = None
        if hasattr(ns, "relay"):  # the link parent parser
            link = LinkOptions(
                relay=ns.relay,
                listen=ns.listen,
                listen_timeout_s=get("listen_timeout", LISTEN_TIMEOUT_S),
                key=ns.key,
                sim=bool(ns.sim),
                seed=ns.seed,
                hello_timeout_s=get("hello_timeout", DEFAULT_HELLO_TIMEOUT_S),
                fc=getattr(ns, "fc", None),
                sitl=getattr(ns, "sitl", None),
                link_trace=getattr(ns, "link", None),
                link_start_s=get("link_start", 0.0),
            )
        if hasattr(ns, "failsafe_power"):  # the flight parent parser
            flight = FlightOptions(
                log=get("log", Path("flights")),
                dashboard=ns.dashboard,
                max_tilt_deg=get("max_tilt", DEFAULT_MAX_TILT_DEG),
                failsafe_power=get("failsafe_power", DEFAULT_FAILSAFE_POWER),
                failsafe_duration_s=get("failsafe_duration", DEFAULT_FAILSAFE_DURATION_S),
                no_plot=bool(ns.no_plot),
                mavlink=get("mavlink", get("url")),
                sysid=get("sysid", 1),
            )
        return cls(
            command=ns.command,
            param_cmd=getattr(ns, "param_cmd", None),
            verbose=bool(ns.verbose),
            link=link,
            flight=flight,
            table=get("table"),
            stream=bool(getattr(ns, "stream", False)),
            max_tilt_deg=get("max_tilt", DEFAULT_MAX_TILT_DEG),
            sim=bool(get("sim", False)),
            seed=get("seed", 1),
            fc=get("fc"),
            airframe=get("airframe"),
            listen=get("listen"),
            key=get("key"),
            keyfile=get("keyfile"),
            force=bool(get("force", False)),
            json=bool(get("json", False)),
            mapping=get("mapping"),
            keyboard=bool(get("keyboard", False)),
            list_devices=bool(get("list_devices", False)),
            list_duration_s=get("list_duration"),
            module=get("module", ""),
            name=get("name", ""),
            value=get("value", ""),
            logfile=get("logfile"),
            out=get("out"),
            dashboard=get("dashboard"),
            speed=get("speed", 1.0),
            linger_s=get("linger", math.inf),
            seconds=get("seconds", 60.0),
            record=get("record"),
            link_trace=get("link"),
            link_start_s=get("link_start", 0.0),
        )
