"""Console script ``groundstation``: table and joystick flights, admin commands, logs.

Exit codes: 0 done, 1 flight aborted (Ctrl-C, relay failsafe, lost device),
2 bad input (usage, table, key file, value), 3 no usable link (relay silent,
serial down, simulator did not start), 4 other error (controller refused, ...).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from groundstation import admin, helptext, operator_cli
from groundstation.admin_commands import run_admin
from groundstation.client import ControllerError, LinkError, RequestTimeout
from groundstation.config import CONFIG_ENV, FIELDS, ConfigError, load_config
from groundstation.flight import (
    EXIT_ABORTED,
    EXIT_ERROR,
    EXIT_LINK,
    EXIT_OK,
    EXIT_USAGE,
    FlightSession,
)
from groundstation.logreader import LogInvalid, read_log
from groundstation.mavlink_udp import MavlinkUrl, MavlinkUrlError, parse_mavlink_url
from groundstation.options import PROG, VERSION, Options, UsageError, err
from groundstation.session import check_link, fly_session, print_flight_report, table_check
from groundstation.simstack import SimError
from groundstation.tables import Table, TableInvalid, load_table
from shared.envelope import KeyFileError, write_key_file
from shared.errors import QuadlinkError
from shared.extras import MissingExtra
from shared.ids import PROTOCOL_V3
from shared.models import HostPort, parse_hostport

if TYPE_CHECKING:
    from groundstation.airframe import FlightModel
    from groundstation.preflight import PreflightResult

__all__ = ["UsageError", "apply_config", "build_parser", "main", "print_flight_report"]

_err = err


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _hostport(text: str) -> HostPort:
    try:
        return parse_hostport(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _unit_float(text: str) -> float:
    v = _number(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} outside 0..1")
    return v


def _positive(text: str) -> float:
    v = _number(text)
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text} must be > 0")
    return v


def _non_negative(text: str) -> float:
    v = _number(text)
    if math.isnan(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text} must be >= 0")
    return v


def _tilt(text: str) -> float:
    v = _positive(text)
    if v > 90:
        raise argparse.ArgumentTypeError(f"{text} deg: maximum tilt is at most 90")
    return v


def _replay_args(g: argparse._ArgumentGroup) -> None:
    """``--link TRACE`` and ``--link-start S``: rehearse over a replayed link (docs/LINK.md)."""
    g.add_argument(
        "--link",
        type=Path,
        metavar="TRACE.csv",
        help="with --sim: replay this RTT trace (time,rtt_ms) between ground station and relay",
    )
    g.add_argument(
        "--link-start",
        type=_non_negative,
        default=0.0,
        metavar="S",
        help="with --link: start this many seconds into the trace (0)",
    )


def _mavlink_url(text: str) -> MavlinkUrl:
    try:
        return parse_mavlink_url(text)
    except MavlinkUrlError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _sysid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"{text}: a MAVLink system id is 1..255")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="quadlink ground station")
    p.add_argument("--version", action="version", version=f"%(prog)s {VERSION}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    p.add_argument(
        "--config", type=Path, metavar="FILE", help=f"settings file (TOML; or ${CONFIG_ENV})"
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    link = _Parser(add_help=False)
    g = link.add_argument_group("link")
    g.add_argument("--relay", type=_hostport, metavar="HOST:PORT", help="the relay's UDP address")
    g.add_argument(
        "--listen",
        type=_hostport,
        metavar="HOST:PORT",
        help="dial mode: wait on this UDP address for a relay started with --peer",
    )
    g.add_argument(
        "--listen-timeout",
        type=_positive,
        metavar="S",
        help="with --listen: seconds to wait for the relay to dial in (30)",
    )
    g.add_argument("--key", type=Path, metavar="KEYFILE", help="the shared key file (mode 0600)")
    g.add_argument(
        "--sim", action="store_true", help="start a local simulator and relay, and stop them after"
    )
    g.add_argument("--seed", type=int, default=1, help="simulator seed (with --sim)")
    g.add_argument(
        "--fc",
        choices=("quadlink", "betaflight"),
        help="with --sim: the project's controller (default) or Betaflight's own firmware (SITL)",
    )
    g.add_argument(
        "--sitl",
        type=Path,
        metavar="BINARY",
        help="with --sim --fc betaflight: the SITL binary (default: make betaflight-sitl's)",
    )
    g.add_argument(
        "--config", type=Path, metavar="FILE", default=argparse.SUPPRESS, help="settings (TOML)"
    )
    g.add_argument("--hello-timeout", type=_positive, help="seconds to wait for the relay (3)")
    _replay_args(g)

    fly = _Parser(add_help=False)
    g = fly.add_argument_group("flight")
    g.add_argument("--log", type=Path, metavar="DIR", help="flight logs (./flights)")
    g.add_argument("--dashboard", type=_hostport, metavar="HOST:PORT", help="serve the dashboard")
    g.add_argument("--max-tilt", type=_tilt, metavar="DEG", help="maximum tilt (30)")
    g.add_argument(
        "--failsafe-power",
        type=_unit_float,
        metavar="0..1",
        help="controller fixed failsafe power (0.3)",
    )
    g.add_argument("--failsafe-duration", type=_positive, metavar="S", help="abort backstop (120)")
    g.add_argument("--no-plot", action="store_true", help="do not draw the flight picture")

    mav = _Parser(add_help=False)
    g = mav.add_argument_group('MAVLink (docs/OPERATOR.md "With QGroundControl or MAVProxy")')
    g.add_argument(
        "--mavlink",
        type=_mavlink_url,
        metavar="URL",
        help="also a MAVLink 2 endpoint for a GCS (telemetry, parameters, DISARM): "
        "udpout:HOST:PORT or udpin:HOST:PORT",
    )
    g.add_argument("--sysid", type=_sysid, metavar="N", help="the vehicle's MAVLink system id (1)")

    js = _Parser(add_help=False)
    js.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("keygen", help="write a new key file")
    s.add_argument("keyfile", type=Path)
    s.add_argument("--force", action="store_true", help="replace an existing key file")

    s = sub.add_parser("check", help="validate a setpoint table")
    s.add_argument("table", type=Path)
    s.add_argument("--max-tilt", type=_tilt, metavar="DEG", help="maximum tilt (30)")
    s.add_argument(
        "--sim", action="store_true", help="also fly it in the simulator (lockstep, seconds)"
    )
    s.add_argument("--seed", type=int, default=1, help="simulator seed (with --sim)")
    s.add_argument(
        "--fc",
        choices=("quadlink", "betaflight"),
        help="with --sim: the vehicle of the flight: the project's controller on the X525"
        " (default) or Betaflight on the 5-inch quad-sim --fc betaflight flies",
    )
    s.add_argument(
        "--airframe",
        type=Path,
        metavar="FILE",
        help="with --sim: a Betaflight airframe (TOML: mass, hover throttle or thrust curve)",
    )

    s = sub.add_parser("fly", parents=[link, fly, mav], help="fly a setpoint table")
    s.add_argument("table", type=Path)
    s.add_argument(
        "--airframe",
        type=Path,
        metavar="FILE",
        help="the Betaflight airframe the preflight flies (TOML; default: the vehicle of --fc)",
    )
    s.add_argument(
        "--stream",
        action="store_true",
        help="send the rows from here at 10 Hz (default over a v3 relay: the relay plays it)",
    )

    s = sub.add_parser("joystick", parents=[link, fly, mav], help="fly from a gamepad")
    s.add_argument("--mapping", type=Path, metavar="FILE", help="device mapping (TOML)")
    s.add_argument(
        "--keyboard", action="store_true", help="fly from the terminal's keyboard, no gamepad"
    )
    s.add_argument(
        "--list-devices", action="store_true", help="show devices, axes and buttons live"
    )
    s.add_argument(
        "--list-duration", type=_positive, metavar="S", help="stop --list-devices after S seconds"
    )

    s = sub.add_parser(
        "mavlink", parents=[link, fly], help="a MAVLink GCS (QGroundControl, MAVProxy) flies"
    )
    s.add_argument("url", type=_mavlink_url)
    s.add_argument("--sysid", type=_sysid, metavar="N", help="the vehicle's MAVLink system id (1)")

    sub.add_parser("modules", parents=[link, js], help="list the controller's modules")
    s = sub.add_parser("param", help="list, read and set controller parameters")
    psub = s.add_subparsers(dest="param_cmd", required=True, parser_class=_Parser)
    q = psub.add_parser("list", parents=[link, js])
    q.add_argument("module")
    q = psub.add_parser("get", parents=[link, js])
    q.add_argument("module")
    q.add_argument("name")
    q = psub.add_parser("set", parents=[link, js])
    q.add_argument("module")
    q.add_argument("name")
    q.add_argument("value")
    sub.add_parser("errors", parents=[link, js], help="the controller's checker log")
    sub.add_parser("reset", parents=[link, js], help="reset the controller")

    s = sub.add_parser(
        "link-test", parents=[link], help="measure the link at 10 Hz: RTT, loss, holds verdict"
    )
    s.add_argument(
        "--seconds", type=_positive, default=60.0, metavar="S", help="how long to probe (60)"
    )
    s.add_argument(
        "--record", type=Path, metavar="TRACE.csv", help="write the probes as a time,rtt_ms trace"
    )

    s = sub.add_parser("plot", help="draw a flight log as a PNG")
    s.add_argument("logfile", type=Path)
    s.add_argument("--out", type=Path, help="PNG path (default: LOG with .png)")

    s = sub.add_parser("report", help="print the flight report of a flight log")
    s.add_argument("logfile", type=Path)
    s.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("sim", help="keep a simulator and a relay up until Ctrl-C")
    s.add_argument("--listen", type=_hostport, metavar="HOST:PORT", help="the relay's address")
    s.add_argument("--key", type=Path, metavar="KEYFILE", help="key to use (created if missing)")
    s.add_argument("--seed", type=int, default=1, help="simulator seed (and --link model's)")
    _replay_args(s.add_argument_group("replayed link"))

    s = sub.add_parser("replay", help="play a flight log back through the dashboard")
    s.add_argument("logfile", type=Path)
    s.add_argument(
        "--dashboard",
        type=_hostport,
        required=True,
        metavar="HOST:PORT",
        help="serve the dashboard here (127.0.0.1:8765)",
    )
    s.add_argument("--speed", type=_positive, default=1.0, help="time scale (1.0)")
    s.add_argument(
        "--linger",
        type=_non_negative,
        default=math.inf,
        metavar="S",
        help="keep serving S seconds after the log ended (default: until Ctrl-C)",
    )
    helptext.document(p)  # help lines, positional help and examples for every subcommand
    return p


# ---------------------------------------------------------------------- commands


def cmd_keygen(args: Options) -> int:
    try:
        write_key_file(args.need_path(args.keyfile), force=args.force)
    except KeyFileError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{args.keyfile}: {exc.strerror}") from None
    print(f"wrote a new key to {args.keyfile} (mode 0600); copy it to the relay over a safe way")
    return EXIT_OK


def _load(path: Path, max_tilt: float) -> Table:
    try:
        return load_table(path, max_tilt)
    except TableInvalid as exc:
        for e in exc.errors:
            print(e, file=sys.stderr)
        n = len(exc.errors)
        _err(f"{path}: {n} error{'s' if n != 1 else ''}; nothing was sent")
        raise SystemExit(EXIT_USAGE) from None


def cmd_check(args: Options) -> int:
    path = args.need_path(args.table)
    table = _load(path, args.max_tilt_deg)
    ex = table.extremes()
    n = len(table.rows)
    print(f"{path}: ok, {n} row{'s' if n != 1 else ''}, {table.duration:g} s (+1 s arming)")
    for w in table.warnings():
        print(w, file=sys.stderr)
    for col, (lo, hi) in ex.items():
        unit = {"power": " %", "duration": " s"}.get(col, " deg")
        print(f"  {col:9s} {lo:g} .. {hi:g}{unit}")
    if not args.sim:
        if args.fc is not None or args.airframe is not None:
            raise UsageError("--fc and --airframe need --sim (they choose the simulated vehicle)")
        return EXIT_OK
    from groundstation.preflight import preflight

    result = preflight(table, args.seed, _flight_model(args.fc, args.airframe))
    print(f"  {result.model}: {result.summary()}")
    if table.vertical:  # per row: where the vertical rows took it (true height)
        for r in result.rows:
            down = ", landed" if r.landed and r.what == "land" else ""
            print(
                f"  line {r.line:<4d} {r.what:12s} height {r.start_m:.1f} -> {r.end_m:.1f} m "
                f"(top {r.top_m:.1f}){down}"
            )
    problem = result.problem()
    if problem is not None:
        _err(f"{path}: {problem}")
        return EXIT_ABORTED  # 1: the simulated flight does not end well
    return EXIT_OK


def _flight_model(fc: str | None, airframe: Path | None) -> FlightModel:
    """The preflight's flight model: the airframe file's, else the vehicle of ``fc``."""
    from groundstation.airframe import AirframeError, load_airframe, model_for

    try:
        frame = load_airframe(airframe) if airframe is not None else None
    except AirframeError as exc:
        raise UsageError(str(exc)) from None  # one line naming the file and key, exit 2
    return model_for("betaflight" if fc == "betaflight" else "quadlink", frame)


def _preflight(args: Options, table: Table) -> PreflightResult:
    """The preflight simulation before a table flight; one warning line when it fails."""
    from groundstation.preflight import preflight

    link = args.need_link()
    model = _flight_model(link.fc, args.airframe)
    result = preflight(table, link.seed if link.sim else 1, model)
    problem = result.problem()
    if problem is not None and not (result.climbs_away and _model_is_the_vehicle(args)):
        _err(f"warning: preflight: {args.table}: {problem}")
    return result


def _model_is_the_vehicle(args: Options) -> bool:
    """The preflight flew the vehicle that flies: ``--sim`` (the simulated one) or an
    ``--airframe`` file. Otherwise (a real relay, the default X525 model) it only warns:
    a real vehicle's hover differs from the X525's."""
    return args.need_link().sim or args.airframe is not None


def cmd_fly(args: Options) -> int:
    from groundstation.table_pilot import TablePilot

    path = args.need_path(args.table)
    table = _load(path, args.need_flight().max_tilt_deg)  # the whole table, before anything is sent
    key = check_link(args.need_link())
    pre = _preflight(args, table)  # before anything is armed
    if pre.climbs_away and _model_is_the_vehicle(args):
        _err(f"{path}: preflight: {pre.problem()}; not flying")
        return EXIT_ABORTED

    async def runner(session: FlightSession) -> int:
        client = session.client
        # The relay plays power rows; a table with climb, height or land rows is streamed
        # (its land row is this station's landing, a FAILSAFE setpoint no table may hold).
        if not args.stream and not table.vertical and (client.version or 0) >= PROTOCOL_V3:
            from groundstation.onboard_pilot import OnboardTablePilot, table_bytes, upload_table

            data = table_bytes(table)
            await upload_table(client, data)  # before anything is armed
            session.pilot = OnboardTablePilot(table, client, data)
            msg = f"table uploaded to the relay ({len(table.rows)} rows, {len(data)} bytes)"
            session.flog.event("table_uploaded", msg)
            print(f"{msg}; the relay plays it, this station supervises", file=sys.stderr)
        return await session.run()

    return asyncio.run(
        fly_session(
            args,
            key,
            "table",
            lambda: TablePilot(table),
            str(path),
            runner,
            preflight=pre,
            vertical=table_check(table) if table.vertical else None,
        )
    )


def cmd_joystick(args: Options) -> int:
    from groundstation import joystick_flight

    if args.list_devices:
        return asyncio.run(joystick_flight.list_devices(args.list_duration_s))
    if args.keyboard:
        from groundstation.keyboard import fly_keyboard, stdin_problem

        if args.mapping is not None:
            raise UsageError("--keyboard has its own keys: leave out --mapping")
        if (why := stdin_problem()) is not None:
            raise UsageError(why)
        return asyncio.run(fly_keyboard(args, check_link(args.need_link())))
    mapping = joystick_flight.load_mapping_arg(args.mapping, args.need_flight().max_tilt_deg)
    key = check_link(args.need_link())
    return asyncio.run(joystick_flight.fly(args, key, mapping))


def cmd_mavlink(args: Options) -> int:
    from groundstation.mavlink_pilot import MavlinkPilot, mavlink_mapping
    from groundstation.mavlink_translate import mavlink_module

    mavlink_module()  # the [mavlink] extra, before anything starts
    mapping = mavlink_mapping(args.need_flight().max_tilt_deg)
    key = check_link(args.need_link())
    return asyncio.run(fly_session(args, key, "mavlink", lambda: MavlinkPilot(mapping), None))


def cmd_admin(args: Options) -> int:
    key = check_link(args.need_link())
    if args.need_link().sim:
        print(operator_cli.NOTHING_PERSISTS, file=sys.stderr)
    return asyncio.run(run_admin(args, key))


def cmd_link_test(args: Options) -> int:
    return asyncio.run(operator_cli.run_link_test(args, check_link(args.need_link())))


def cmd_plot(args: Options) -> int:
    from groundstation.plot import plot_log

    # LogInvalid for anything not a flight log
    out = plot_log(args.need_path(args.logfile), args.out)
    print(out)
    return EXIT_OK


def cmd_replay(args: Options) -> int:
    log = args.need_path(args.logfile)
    read_log(log)  # LogInvalid before anything is served
    try:  # the dashboard package's own replay command: serve, play, linger, stop
        from groundstation.dashboard.cli import run_replay
    except ImportError as exc:
        raise UsageError(f"the dashboard is not available in this installation ({exc})") from None
    spec = args.dashboard
    assert spec is not None  # required by the parser
    try:
        return asyncio.run(run_replay(log, spec.host, spec.port, args.speed, args.linger_s))
    except KeyboardInterrupt:
        return EXIT_OK  # Ctrl-C is how a lingering replay ends


COMMANDS: dict[str, Callable[[Options], int]] = {
    "keygen": cmd_keygen,
    "check": cmd_check,
    "fly": cmd_fly,
    "joystick": cmd_joystick,
    "mavlink": cmd_mavlink,
    "modules": cmd_admin,
    "param": cmd_admin,
    "errors": cmd_admin,
    "reset": cmd_admin,
    "link-test": cmd_link_test,
    "plot": cmd_plot,
    "replay": cmd_replay,
    "report": operator_cli.cmd_report,
    "sim": operator_cli.cmd_sim,
}


def _link_modes(args: argparse.Namespace) -> list[str]:
    given = (("--relay", args.relay is not None), ("--listen", args.listen is not None))
    return [opt for opt, on in (*given, ("--sim", bool(args.sim))) if on]


def apply_config(args: argparse.Namespace) -> None:
    """Every setting from defaults < file < environment < the options given (one model:
    ``groundstation.config.load_config``); the result is written back into ``args``."""
    if args.command == "sim":
        return  # its --listen/--key are the relay's own, not the ground station's settings
    names = [n for n in FIELDS if hasattr(args, n)]
    given = {n: getattr(args, n) for n in names if getattr(args, n) is not None}
    # A link given on the command line (--relay, --listen or --sim) replaces the file's;
    # --sim brings its own relay and key.
    replace: list[str] = []
    if hasattr(args, "relay") and _link_modes(args):
        replace += ["relay", "listen"]
    if getattr(args, "sim", False):
        replace.append("key")
    cfg = load_config(args.config, flags=given, replace=replace)
    for name in names:
        setattr(args, name, getattr(cfg, name))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        apply_config(args)
    except ConfigError as exc:
        _err(str(exc))
        return EXIT_USAGE
    opts = Options.from_namespace(args)
    logging.basicConfig(
        level=logging.DEBUG if opts.verbose else logging.WARNING,
        format="%(name)s: %(levelname)s: %(message)s",
    )
    try:
        return COMMANDS[opts.command](opts)
    except UsageError as exc:
        _err(str(exc))
        return EXIT_USAGE
    except MissingExtra as exc:
        _err(str(exc))
        return EXIT_USAGE
    except LogInvalid as exc:
        print(exc, file=sys.stderr)  # LOG:LINE: message, like a table's errors
        return EXIT_USAGE
    except (LinkError, SimError) as exc:
        flying = opts.command in ("fly", "joystick", "mavlink")
        _err(f"{exc}{'; not arming' if flying else ''}")
        return EXIT_LINK
    except admin.AdminError as exc:
        _err(str(exc))
        return EXIT_USAGE
    except ControllerError as exc:
        _err(f"the controller refused: {exc}")
        return EXIT_ERROR
    except RequestTimeout as exc:
        _err(str(exc))
        return EXIT_LINK
    except KeyboardInterrupt:
        _err("interrupted")
        return 130
    except QuadlinkError as exc:  # any other error of the project: its one line
        _err(str(exc))
        return EXIT_ERROR
    except OSError as exc:
        _err(f"{exc}")
        return EXIT_ERROR
    except Exception as exc:  # a bug: still one line for the user, details with -v
        logging.getLogger(PROG).debug("internal error", exc_info=True)
        _err(f"internal error: {type(exc).__name__}: {exc} (run with -v for details)")
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
