"""Stand-alone entry of the dashboard: ``python -m groundstation.dashboard replay LOG``.

The ground station's own ``groundstation replay`` does the same; this one exists so
the dashboard can be used and tested on its own.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
from pathlib import Path

from pydantic import ValidationError

from groundstation.dashboard.replay import replay_records
from groundstation.dashboard.server import DEFAULT_HOST, DEFAULT_PORT, Dashboard
from groundstation.logreader import LogInvalid, read_log
from shared.models import parse_hostport

EXIT_USAGE = 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m groundstation.dashboard")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replay", help="play a flight log through the live dashboard")
    r.add_argument("log", type=Path, help="flight log (JSON Lines)")
    r.add_argument(
        "--dashboard",
        default=f"{DEFAULT_HOST}:{DEFAULT_PORT}",
        metavar="HOST:PORT",
        help=f"where to serve the page (default {DEFAULT_HOST}:{DEFAULT_PORT})",
    )
    r.add_argument("--speed", type=float, default=1.0, help="time scale (default 1.0)")
    r.add_argument(
        "--linger",
        type=float,
        default=math.inf,
        metavar="S",
        help="keep serving this many seconds after the log ended (default: until Ctrl-C)",
    )
    return p


async def run_replay(log_path: Path, host: str, port: int, speed: float, linger: float) -> int:
    try:  # the whole log is validated before the page is served
        records = read_log(log_path)
    except LogInvalid as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    dash = Dashboard(host, port, mode="replay")
    try:
        await dash.start()
    except OSError as exc:
        print(f"error: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        print(f"dashboard: {dash.url}", flush=True)
        stats = await replay_records(records, dash, speed, log_path)
        print(f"replay finished: {stats.published} record(s)", flush=True)
        if math.isfinite(linger):
            await asyncio.sleep(max(0.0, linger))
        else:
            await asyncio.Event().wait()
        return 0
    finally:
        await dash.stop()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    try:
        hp = parse_hostport(args.dashboard)
    except (ValueError, ValidationError) as exc:
        print(f"error: --dashboard: {exc}".splitlines()[0], file=sys.stderr)
        return EXIT_USAGE
    if not (args.speed > 0 and math.isfinite(args.speed)):
        print("error: --speed: must be a positive number", file=sys.stderr)
        return EXIT_USAGE
    if not args.log.is_file():
        print(f"error: {args.log}: no such file", file=sys.stderr)
        return EXIT_USAGE
    try:
        return asyncio.run(run_replay(args.log, hp.host, hp.port, args.speed, args.linger))
    except KeyboardInterrupt:
        return 130
