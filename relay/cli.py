"""Console script ``relay``: authenticated UDP <-> the flight controller's serial link.

Exit status: 0 after a clean shutdown (SIGTERM/SIGINT), 2 for a bad option,
setting or key file (one line on stderr), 1 when a socket cannot be bound.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import logging
import os
import signal
import sys
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any, NoReturn

from relay.config import (
    DEFAULT_BAUD,
    DEFAULT_FAILSAFE_DURATION_S,
    DEFAULT_FAILSAFE_POWER,
    DEFAULT_LINK_TIMEOUT_S,
    DEFAULT_MAX_AGE_S,
    ENV_PREFIX,
    STATE_DIR_DEPRECATED,
    ConfigError,
    RelayConfig,
    load_config,
)
from shared.defaults import (
    BETAFLIGHT_LANDING_TIME_S,
    REFLECTOR_RELAY_PORT,
    RELAY_HTTP,
    RELAY_UDP_PORT,
)
from shared.envelope import KeyFileError, read_key_file
from shared.helptext import FirstWordOnly, HelpTables, document, subcommand


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


_SERIAL = "/dev/quadlink-fc"
HELP = HelpTables(
    examples={
        "": [
            (
                f"relay --serial {_SERIAL} --listen 0.0.0.0:{RELAY_UDP_PORT} "
                "--key /etc/quadlink/relay.key"
            ),
            f"relay --config /etc/quadlink/relay.toml --http {RELAY_HTTP}",
            "relay --config /etc/quadlink/relay.toml --print-config   # the effective settings",
            (
                f"relay --serial {_SERIAL} --fc betaflight --listen 0.0.0.0:{RELAY_UDP_PORT} "
                "--key relay.key"
            ),
            (
                f"relay --serial /tmp/ttyQUAD --listen 127.0.0.1:{RELAY_UDP_PORT} --key relay.key"
                "  # to quad-sim"
            ),
        ],
        "doctor": [
            "relay doctor --config /etc/quadlink/relay.toml",
            (
                "relay doctor --fc betaflight --serial /dev/quadlink-fc "
                f"--listen 0.0.0.0:{RELAY_UDP_PORT} --key relay.key"
            ),
            (
                "relay doctor --config /etc/quadlink/relay.toml "
                f"--peer reflector.example.org:{REFLECTOR_RELAY_PORT}"
            ),
        ],
        "fc-setup": [
            "relay fc-setup --serial /dev/ttyACM0",
            "relay fc-setup --serial /dev/ttyACM0 --failsafe-power 0.35 --failsafe-duration 10",
            "relay fc-setup --serial socket://127.0.0.1:5761   # Betaflight SITL (quad-sim --fc)",
        ],
    }
)
"""Examples for ``relay --help`` and ``relay fc-setup --help`` (:mod:`shared.helptext`)."""


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("quadlink")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="relay",
        usage=(
            "relay --serial PATH --listen HOST:PORT --key KEYFILE [options]\n"
            "       relay fc-setup --serial PATH_OR_URL [options]\n"
            "       relay doctor [the relay's options]"
        ),
        description=(
            "Relay between the ground station (authenticated UDP) and the flight "
            "controller's serial link, with a link-loss watchdog. Settings come from "
            f"defaults < --config TOML < {ENV_PREFIX}* environment < these options."
        ),
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_package_version()}")
    _relay_arguments(p)
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective settings as JSON and exit",
    )
    sub = p.add_subparsers(title="commands", action=FirstWordOnly)  # main() dispatches it
    _setup_arguments(
        sub.add_parser(
            "fc-setup",
            prog="relay fc-setup",
            help="Betaflight only: configure the flight controller for quadlink, once",
            description=(
                "One-time configuration of a Betaflight flight controller for quadlink over "
                "MSP (receiver, ARM/ANGLE switches, linear rates, Betaflight's own failsafe), "
                "saved without a reboot. Prints each change. It takes only the options below "
                "and must be the first word: relay fc-setup --serial PATH_OR_URL."
            ),
        )
    )
    doctor = sub.add_parser(
        "doctor",
        prog="relay doctor",
        help="preflight on the Pi: serial device, controller, fc-setup, key, network",
        description=(
            "A preflight before a flight, with the relay's own settings (the same options, "
            "--config and environment as the relay): one line per check, exit 1 on a "
            "blocker. Stop the relay first (it holds the serial device and the listen port). "
            "It must be the first word: relay doctor --config FILE."
        ),
        argument_default=argparse.SUPPRESS,
    )
    _relay_arguments(doctor)
    document(p, HELP)
    return p


def _relay_arguments(p: argparse.ArgumentParser) -> None:
    """The relay's settings as options (the relay and ``relay doctor`` take the same)."""
    p.add_argument(
        "--serial",
        metavar="PATH",
        help="serial device (may be absent at start) or pyserial URL (socket://HOST:PORT)",
    )
    p.add_argument(
        "--fc",
        metavar="KIND",
        help="flight controller: quadlink (default, this project's protocol) or betaflight (MSP)",
    )
    p.add_argument("--baud", metavar="N", help=f"serial speed (default {DEFAULT_BAUD})")
    p.add_argument("--listen", metavar="HOST:PORT", help="UDP address for the ground station")
    p.add_argument("--key", metavar="KEYFILE", help="key file, mode 0600")
    p.add_argument("--peer", metavar="HOST:PORT", help="dial mode: send RELAY_STATUS here")
    p.add_argument(
        "--link-timeout",
        metavar="S",
        help=f"silence before FAILSAFE, seconds (default {DEFAULT_LINK_TIMEOUT_S})",
    )
    p.add_argument(
        "--failsafe-power",
        metavar="P",
        help=f"maximum power while FAILSAFE, 0..1 (default {DEFAULT_FAILSAFE_POWER})",
    )
    p.add_argument(
        "--failsafe-duration",
        metavar="S",
        help=(
            f"FAILSAFE time before disarm, seconds (default {DEFAULT_FAILSAFE_DURATION_S:g}: "
            "the backstop, the landing disarms on touchdown)"
        ),
    )
    p.add_argument(
        "--max-age",
        metavar="S",
        help=f"drop session datagrams held back longer than this, seconds "
        f"(default {DEFAULT_MAX_AGE_S:g})",
    )
    p.add_argument("--http", metavar="HOST:PORT", help="serve /healthz and /metrics")
    p.add_argument("--state-dir", metavar="DIR", help="deprecated, ignored (no state on disk)")
    p.add_argument("--config", metavar="FILE", help="TOML settings file")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="bench use only: bare frames, no authentication",
    )
    p.add_argument("--log-level", metavar="LEVEL", help="DEBUG, INFO (default), WARNING, ERROR")


def _install_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)


def build_setup_parser() -> argparse.ArgumentParser:
    """``relay fc-setup``'s parser: the subcommand in :func:`build_parser`'s tree."""
    return subcommand(build_parser(), "fc-setup")


def _setup_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--serial", metavar="PATH_OR_URL", required=True, help="device or socket:// URL")
    p.add_argument(
        "--baud",
        metavar="N",
        type=int,
        default=DEFAULT_BAUD,
        help="serial speed (default %(default)s)",
    )
    p.add_argument(
        "--failsafe-power",
        metavar="P",
        type=float,
        default=DEFAULT_FAILSAFE_POWER,
        help="Betaflight's landing throttle as power 0..1 (default %(default)s)",
    )
    p.add_argument(
        "--failsafe-duration",
        metavar="S",
        type=float,
        default=BETAFLIGHT_LANDING_TIME_S,
        help=(
            "Betaflight's own failsafe landing time (no RC at all: the relay dead) before "
            "it disarms, seconds (default %(default)g)"
        ),
    )


def setup_main(argv: list[str]) -> int:
    from relay.fc_setup import SetupError, SetupOptions, fc_setup

    a = build_setup_parser().parse_args(argv)
    if not 0.0 <= a.failsafe_power <= 1.0:
        print("relay fc-setup: --failsafe-power: must be in 0..1", file=sys.stderr)
        return 2
    if not 1.0 <= a.failsafe_duration <= 250.0:
        print("relay fc-setup: --failsafe-duration: must be in 1..250 s", file=sys.stderr)
        return 2
    opts = SetupOptions(a.failsafe_power, a.failsafe_duration)
    try:
        asyncio.run(fc_setup(a.serial, a.baud, opts, print))
    except SetupError as exc:
        print(f"relay fc-setup: {exc}", file=sys.stderr)
        return 1
    return 0


def doctor_main(argv: list[str]) -> int:
    from relay.doctor import doctor

    args = vars(subcommand(build_parser(), "doctor").parse_args(argv))
    cfg = _config(args, "relay doctor")
    if cfg is None:
        return 2
    logging.basicConfig(level=logging.ERROR, stream=sys.stderr)
    return asyncio.run(doctor(cfg, print))


def _config(args: dict[str, Any], prog: str) -> RelayConfig | None:
    config_file = args.pop("config", None)
    try:
        return load_config(args, os.environ, Path(config_file) if config_file else None)
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["fc-setup"]:
        return setup_main(argv[1:])
    if argv[:1] == ["doctor"]:
        return doctor_main(argv[1:])
    args = vars(build_parser().parse_args(argv))
    print_config = args.pop("print_config", False)
    cfg = _config(args, "relay")
    if cfg is None:
        return 2
    if print_config:
        print(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True))
        return 0
    key: bytes | None = None
    if not cfg.insecure:
        assert cfg.key is not None
        try:
            key = read_key_file(cfg.key)
        except KeyFileError as exc:
            print(f"relay: key: {exc}", file=sys.stderr)
            return 2
    logging.basicConfig(
        level=cfg.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if cfg.state_dir is not None:
        logging.getLogger("relay").warning("%s (%s)", STATE_DIR_DEPRECATED, cfg.state_dir)
    return _run(cfg, key)


def _event_loop_runner() -> Callable[[Coroutine[Any, Any, int]], int]:
    """uvloop's runner when uvloop is installed (optional, never required), else asyncio's."""
    try:
        uvloop = importlib.import_module("uvloop")
    except ImportError:
        return asyncio.run
    logging.getLogger("relay").info("event loop: uvloop %s", getattr(uvloop, "__version__", ""))
    run: Callable[[Coroutine[Any, Any, int]], int] = uvloop.run
    return run


def _run(cfg: RelayConfig, key: bytes | None) -> int:
    from relay.daemon import run_relay  # the event-loop part; keeps --help fast

    try:
        return _event_loop_runner()(run_relay(cfg, key, _install_signals))
    except OSError as exc:
        print(f"relay: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
