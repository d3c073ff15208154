"""Console script ``relay``: authenticated UDP <-> the flight controller's serial link.

Exit status: 0 after a clean shutdown (SIGTERM/SIGINT), 2 for a bad option,
setting, key file or state directory (one line on stderr), 1 when a socket
cannot be bound.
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
    DEFAULT_STATE_DIR,
    ENV_PREFIX,
    ConfigError,
    RelayConfig,
    load_config,
)
from shared.envelope import KeyFileError, read_key_file


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"relay: {message} (see relay --help)", file=sys.stderr)
        raise SystemExit(2)


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("quadlink")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="relay",
        description=(
            "Relay between the ground station (authenticated UDP) and the flight "
            "controller's serial link, with a link-loss watchdog. Settings come from "
            f"defaults < --config TOML < {ENV_PREFIX}* environment < these options."
        ),
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_package_version()}")
    p.add_argument("--serial", metavar="PATH", help="serial device (may be absent at start)")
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
        help=f"FAILSAFE time before disarm, seconds (default {DEFAULT_FAILSAFE_DURATION_S:g})",
    )
    p.add_argument("--http", metavar="HOST:PORT", help="serve /healthz and /metrics")
    p.add_argument(
        "--state-dir", metavar="DIR", help=f"replay mark directory (default {DEFAULT_STATE_DIR})"
    )
    p.add_argument("--config", metavar="FILE", help="TOML settings file")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="bench use only: bare frames, no authentication",
    )
    p.add_argument("--log-level", metavar="LEVEL", help="DEBUG, INFO (default), WARNING, ERROR")
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the effective settings as JSON and exit",
    )
    return p


def _install_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)


def main(argv: list[str] | None = None) -> int:
    args = vars(build_parser().parse_args(argv))
    config_file = args.pop("config", None)
    print_config = args.pop("print_config", False)
    try:
        cfg = load_config(args, os.environ, Path(config_file) if config_file else None)
    except ConfigError as exc:
        print(f"relay: {exc}", file=sys.stderr)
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
    try:
        cfg.state_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not os.access(cfg.state_dir, os.W_OK | os.X_OK):
            raise PermissionError("not writable")
    except OSError as exc:
        why = exc.strerror or str(exc)
        print(f"relay: state_dir: cannot use {cfg.state_dir}: {why}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=cfg.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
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
    except ValueError as exc:  # an unreadable replay mark file
        print(f"relay: state_dir: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"relay: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
