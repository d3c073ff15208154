"""Console script ``quad-sim``: the simulated flight controller on a serial link.

    quad-sim (--pty-link PATH | --serial PATH) [--baud N] [--seed N]
             [--truth-log FILE] [--config FILE] [-v]
    quad-sim --fc betaflight --sitl BINARY [--seed N] [--truth-log FILE] [--config FILE] [-v]
    quad-sim estimate IMU.csv [...]     (the estimator alone over recorded data)

Prints exactly one line ``ready <PATH>`` on stdout once the link is up; logs go
to stderr. ``--fc betaflight`` flies the plant with Betaflight's SITL instead of the
project's controller (:mod:`onboard.betaflight_sitl`) and prints
``ready socket://127.0.0.1:5761``; exit status 1 there when the SITL fails or dies.
SIGINT/SIGTERM stop it within a second (the pty symlink is removed).
Exit status: 0 after a signal, 1 when the serial device went away, 2 for bad
usage or configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from pathlib import Path
from typing import IO, TYPE_CHECKING

from onboard.errors import OnboardError
from shared.errors import QuadlinkError

if TYPE_CHECKING:
    from onboard.config import SimConfig


def _package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("quadlink")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="quad-sim",
        usage=(
            "quad-sim (--pty-link PATH | --serial PATH) [options]\n"
            "       quad-sim --fc betaflight --sitl BINARY [options]\n"
            "       quad-sim estimate IMU.csv [options]"
        ),
        description="Simulated quadlink flight controller (the seed's firmware + a physical "
        "plant) serving the Connection protocol on a serial link in real time. "
        "'quad-sim estimate IMU.csv' runs the estimator alone over recorded data.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_package_version()}")
    p.add_argument(
        "--fc",
        choices=("quadlink", "betaflight"),
        default="quadlink",
        help="flight controller: the project's own (default) or Betaflight's SITL",
    )
    p.add_argument("--sitl", metavar="BINARY", help="Betaflight SITL (make betaflight-sitl)")
    link = p.add_mutually_exclusive_group()
    link.add_argument("--pty-link", metavar="PATH", help="create a pty; symlink PATH to it")
    link.add_argument("--serial", metavar="PATH", help="open an existing serial device")
    p.add_argument("--baud", type=int, default=115200, help="baud rate for --serial")
    p.add_argument("--seed", type=int, default=0, help="random seed (deterministic run)")
    p.add_argument("--truth-log", metavar="FILE", help="write JSON lines of truth at 50 Hz")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML replacing the default config (with --fc betaflight: the 5-inch preset)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    from onboard import estimate
    from onboard.helptext import ESTIMATE_HELP, TABLES
    from shared.helptext import FirstWordOnly, document

    sub = p.add_subparsers(title="commands", action=FirstWordOnly)  # main() dispatches it
    es = sub.add_parser(
        "estimate",
        prog=estimate.PROG,
        help=ESTIMATE_HELP,
        description=estimate.DESCRIPTION,
        epilog=estimate.epilog(),
    )
    estimate.add_arguments(es)
    document(p, TABLES)
    return p


def _link_problem(args: argparse.Namespace) -> str | None:
    """The link options, checked once for both controllers: the project's own flies on a
    serial link (--pty-link or --serial), Betaflight's SITL serves MSP on TCP 5761 and
    needs its binary (--sitl)."""
    betaflight = args.fc == "betaflight"
    serial = bool(args.pty_link or args.serial)
    if betaflight and serial:
        return "--fc betaflight serves MSP on TCP 5761: no --pty-link/--serial"
    if betaflight and not args.sitl:
        return "--fc betaflight needs --sitl BINARY (make betaflight-sitl)"
    if not betaflight and args.sitl:
        return "--sitl needs --fc betaflight"
    if not betaflight and not serial:
        return "one of the arguments --pty-link --serial is required"
    return None


def _open_truth_log(path: str | None) -> IO[str] | None:
    """The truth log (``--truth-log``), or None; OSError names the file."""
    if not path:
        return None
    try:
        return open(path, "w", encoding="utf-8")
    except OSError as exc:
        raise OSError(f"{path}: {exc.strerror}") from None


def _ready(name: str) -> None:
    print(f"ready {name}", flush=True)


EXIT_USAGE = 2
"""A bad option, configuration, link path or file (nothing was simulated)."""
EXIT_FAILED = 1
"""The simulation could not go on (Betaflight SITL failed)."""


def _exit_code(exc: BaseException) -> int:
    """The exit status for an error that ends quad-sim (the one table of them)."""
    from onboard.betaflight_sitl import SitlError

    return EXIT_FAILED if isinstance(exc, SitlError) else EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    """quad-sim's entry point: every error it ends on becomes one line here."""
    try:
        return _main(argv)
    except (QuadlinkError, OSError) as exc:
        print(f"quad-sim: {exc}", file=sys.stderr)
        return _exit_code(exc)
    except KeyboardInterrupt:
        return 0


def _main(argv: list[str] | None) -> int:
    args_list = sys.argv[1:] if argv is None else argv
    if args_list and args_list[0] == "estimate":
        from onboard.estimate import estimate_main

        return estimate_main(args_list[1:])
    parser = _parser()
    args = parser.parse_args(args_list)
    if (why := _link_problem(args)) is not None:
        parser.error(why)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="quad-sim %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    from onboard.config import load_config
    from onboard.configparam import ParamError

    config_path = args.config
    if args.fc == "betaflight" and config_path is None:
        from onboard.betaflight_sitl import PRESET_5INCH

        config_path = str(PRESET_5INCH)
    config = load_config(config_path)
    if args.fc == "betaflight":
        return _betaflight(args, config)
    from onboard.realtime import serve
    from onboard.sim import Simulation

    try:
        sim = Simulation(config, seed=args.seed)
    except ParamError as exc:
        raise OnboardError(f"{args.config or 'config'}: controller: {exc}") from None
    truth = _open_truth_log(args.truth_log)
    rc = 0
    try:
        rc = asyncio.run(
            serve(
                sim,
                pty_path=Path(args.pty_link) if args.pty_link else None,
                serial_path=args.serial,
                baud=args.baud,
                truth_log=truth,
                on_ready=_ready,
            )
        )
    finally:
        if truth is not None:
            truth.close()
    return rc


def _betaflight(args: argparse.Namespace, config: SimConfig) -> int:
    from onboard.betaflight_sitl import serve_betaflight

    binary = Path(args.sitl)
    if not binary.is_file() or not os.access(binary, os.X_OK):
        raise OnboardError(f"{binary}: not an executable file (make betaflight-sitl)")
    truth = _open_truth_log(args.truth_log)
    try:
        return asyncio.run(
            serve_betaflight(
                config, binary.resolve(), seed=args.seed, truth_log=truth, on_ready=_ready
            )
        )
    finally:
        if truth is not None:
            truth.close()


if __name__ == "__main__":
    raise SystemExit(main())
