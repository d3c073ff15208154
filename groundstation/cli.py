"""Console script ``groundstation``: table and joystick flights, admin commands, logs.

Exit codes: 0 done, 1 flight aborted (Ctrl-C, relay failsafe, lost device),
2 bad input (usage, table, key file, value), 3 no usable link (relay silent,
serial down, simulator did not start), 4 other error (controller refused, ...).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from groundstation import admin, helptext, operator_cli
from groundstation.client import ControllerError, LinkClient, LinkError, RequestTimeout
from groundstation.config import CONFIG_ENV, FIELDS, ConfigError, load_config
from groundstation.flight import (
    EXIT_ABORTED,
    EXIT_ERROR,
    EXIT_LINK,
    EXIT_OK,
    EXIT_USAGE,
    FlightSession,
    Pilot,
)
from groundstation.flightlog import FlightLog, Publisher
from groundstation.logreader import LogInvalid, read_log
from groundstation.sim import SimError, SimStack
from groundstation.tables import Table, TableInvalid, load_table
from shared.envelope import KeyFileError, read_key_file, write_key_file
from shared.extras import MissingExtra
from shared.ids import Module
from shared.messages import ParamInfo
from shared.models import HostPort, parse_hostport

if TYPE_CHECKING:
    from groundstation.preflight import PreflightResult


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("quadlink")
    except Exception:
        return "unknown"


VERSION = _version()
PROG = "groundstation"


class UsageError(Exception):
    """Bad command-line input: one line, exit 2."""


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

    s = sub.add_parser("fly", parents=[link, fly], help="fly a setpoint table")
    s.add_argument("table", type=Path)

    s = sub.add_parser("joystick", parents=[link, fly], help="fly from a gamepad")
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

    s = sub.add_parser("plot", help="draw a flight log as a PNG")
    s.add_argument("logfile", type=Path)
    s.add_argument("--out", type=Path, help="PNG path (default: LOG with .png)")

    s = sub.add_parser("report", help="print the flight report of a flight log")
    s.add_argument("logfile", type=Path)
    s.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("sim", help="keep a simulator and a relay up until Ctrl-C")
    s.add_argument("--listen", type=_hostport, metavar="HOST:PORT", help="the relay's address")
    s.add_argument("--key", type=Path, metavar="KEYFILE", help="key to use (created if missing)")
    s.add_argument("--seed", type=int, default=1, help="simulator seed")

    s = sub.add_parser("replay", help="play a flight log back through the dashboard")
    s.add_argument("logfile", type=Path)
    s.add_argument("--dashboard", type=_hostport, required=True, metavar="HOST:PORT")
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


# ---------------------------------------------------------------------- link setup


@dataclass
class Link:
    client: LinkClient
    sim: SimStack | None
    relay: HostPort


def _link_modes(args: argparse.Namespace) -> list[str]:
    given = (("--relay", args.relay is not None), ("--listen", args.listen is not None))
    return [opt for opt, on in (*given, ("--sim", bool(args.sim))) if on]


def _check_link_args(args: argparse.Namespace) -> bytes | None:
    modes = _link_modes(args)
    if len(modes) > 1:
        raise UsageError(f"{' and '.join(modes)} exclude each other: give one of them")
    if getattr(args, "fc", None) is not None and not args.sim:
        raise UsageError("--fc chooses the simulated flight controller: it needs --sim")
    if getattr(args, "sitl", None) is not None and getattr(args, "fc", None) != "betaflight":
        raise UsageError("--sitl needs --sim --fc betaflight")
    if args.sim:
        if args.key is not None:
            raise UsageError("--sim starts its own relay and key: leave out --key")
        return None
    if not modes or args.key is None:
        raise UsageError(
            "give --relay HOST:PORT (or --listen HOST:PORT for a relay in dial mode) "
            "and --key KEYFILE, or --sim"
        )
    try:
        return read_key_file(args.key)
    except KeyFileError as exc:
        raise UsageError(str(exc)) from None


@contextlib.asynccontextmanager
async def open_link(args: argparse.Namespace, key: bytes | None) -> AsyncIterator[Link]:
    """Start the simulator if asked, open the client, and check the link (link first)."""
    async with contextlib.AsyncExitStack() as stack:
        sim: SimStack | None = None
        if args.sim:
            relay_args: list[str] = []
            if getattr(args, "failsafe_power", None) is not None:  # the same on both sides
                relay_args += ["--failsafe-power", str(args.failsafe_power)]
                relay_args += ["--failsafe-duration", str(args.failsafe_duration)]
            fc = getattr(args, "fc", None) or "quadlink"
            failsafe = None
            if getattr(args, "failsafe_power", None) is not None:
                failsafe = (args.failsafe_power, args.failsafe_duration)
            if fc == "betaflight":
                print(
                    "simulator: Betaflight SITL flying quad-sim's 5-inch preset"
                    " (hover at about 36 % power); starting, about 10 s",
                    file=sys.stderr,
                )
            sim = await stack.enter_async_context(
                SimStack(
                    seed=args.seed,
                    extra_relay_args=relay_args,
                    fc=fc,
                    sitl=getattr(args, "sitl", None),
                    failsafe=failsafe,
                )
            )
            assert sim.relay is not None and sim.key_path is not None
            relay, key = sim.relay, read_key_file(sim.key_path)
            client = LinkClient(relay, key)
        elif args.listen is not None:
            assert key is not None
            client = LinkClient.listening(args.listen, key)
        else:
            assert key is not None
            client = LinkClient(args.relay, key)
        await stack.enter_async_context(client)
        if client.listen is not None:
            print(
                f"waiting on {client.listen} for the relay to dial in "
                f"(up to {args.listen_timeout:g} s)",
                file=sys.stderr,
            )
        relay = await client.wait_for_relay(args.listen_timeout)
        if client.listen is not None:
            print(f"relay dialled in from {relay}", file=sys.stderr)
        await client.check_link(args.hello_timeout)
        client.keep_session()  # a relay restart mid-command: join again by itself
        yield Link(client, sim, relay)


def _err(msg: str) -> None:
    print(f"{PROG}: {msg}", file=sys.stderr)


# ---------------------------------------------------------------------- commands


def cmd_keygen(args: argparse.Namespace) -> int:
    try:
        write_key_file(args.keyfile, force=args.force)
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


def cmd_check(args: argparse.Namespace) -> int:
    table = _load(args.table, args.max_tilt)
    ex = table.extremes()
    n = len(table.rows)
    print(f"{args.table}: ok, {n} row{'s' if n != 1 else ''}, {table.duration:g} s (+1 s arming)")
    for w in table.warnings():
        print(w, file=sys.stderr)
    for col, (lo, hi) in ex.items():
        unit = {"power": " %", "duration": " s"}.get(col, " deg")
        print(f"  {col:9s} {lo:g} .. {hi:g}{unit}")
    if not getattr(args, "sim", False):
        return EXIT_OK
    from groundstation.preflight import preflight

    result = preflight(table, args.seed)
    print(f"  {result.summary()}")
    problem = result.problem()
    if problem is not None:
        _err(f"{args.table}: {problem}")
        return EXIT_ABORTED  # 1: the simulated flight does not end well
    return EXIT_OK


def _preflight(args: argparse.Namespace, table: Table) -> PreflightResult:
    """The preflight simulation before a table flight; one warning line when it fails."""
    from groundstation.preflight import preflight

    result = preflight(table, args.seed if args.sim else 1)
    problem = result.problem()
    if problem is not None:
        _err(f"warning: preflight: {args.table}: {problem}")
    return result


async def _dashboard(spec: HostPort | None, stack: contextlib.AsyncExitStack) -> Publisher | None:
    if spec is None:
        return None
    try:
        from groundstation.dashboard import Dashboard  # the dashboard engineer's package
    except ImportError as exc:
        raise UsageError(f"the dashboard is not available in this installation ({exc})") from None
    dash = Dashboard(host=spec.host, port=spec.port)
    await dash.start()
    stack.push_async_callback(dash.stop)
    print(f"dashboard: {dash.url}", file=sys.stderr)
    return dash


def _install_abort(session: FlightSession) -> Callable[[], None]:
    loop = asyncio.get_running_loop()

    def on_sigint() -> None:
        first = session.phase.value == "flying"
        armed = session.last_sp.armed
        session.interrupt("Ctrl-C")
        if not armed:
            msg = "\nCtrl-C: not armed, ending the session"
        elif first and session.phase.value == "abort":
            msg = "\nabort: levelling and descending; Ctrl-C again disarms at once"
        else:
            msg = "\nabort: disarming now"
        print(msg, file=sys.stderr)

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    loop.add_signal_handler(signal.SIGINT, on_sigint)
    loop.add_signal_handler(signal.SIGTERM, lambda: session.interrupt("SIGTERM"))

    def remove() -> None:
        # back to asyncio.run's own handler (it cancels the main task: clean-up still runs)
        for sig, handler in previous.items():
            loop.remove_signal_handler(sig)
            if handler is not None:
                signal.signal(sig, handler)

    return remove


async def _failsafe_settings(args: argparse.Namespace, link: Link) -> None:
    """The controller's own failsafe (CONNECTION) against our abort settings.

    ``--sim``: set to match (SET_CONFIG by name). A real controller: read once and warn
    (one line) when it differs; the operator sets it with ``param set CONNECTION``.
    """
    power, duration = args.failsafe_power, args.failsafe_duration
    if link.sim is not None:
        changed = await admin.match_failsafe(link.client, power, duration)
        if changed:
            done = ", ".join(f"{n.name} {o.value:g} -> {n.value:g}" for o, n in changed)
            print(f"simulator: CONNECTION {done} (as the abort settings)", file=sys.stderr)
        return
    hint = "keep them equal to --failsafe-power/--failsafe-duration"
    try:
        have = await admin.controller_failsafe(link.client)
    except (ControllerError, RequestTimeout, admin.AdminError) as exc:
        _err(f"warning: cannot read the controller's CONNECTION failsafe settings ({exc}); {hint}")
        return
    diffs = admin.failsafe_differences(have, power, duration)
    if diffs:
        what = ", ".join(
            f"{n} {'missing' if got is None else f'{got:g}'} (ground station: {want:g})"
            for n, got, want in diffs
        )
        fix = " && ".join(f"groundstation param set CONNECTION {n} {w:g}" for n, _, w in diffs)
        _err(f"warning: the controller's failsafe differs: {what}; to match: {fix}")


async def fly_session(
    args: argparse.Namespace,
    key: bytes | None,
    mode: str,
    make_pilot: Callable[[], Pilot],
    table_name: str | None,
    runner: Callable[[FlightSession], Awaitable[int]] | None = None,
    preflight: PreflightResult | None = None,
) -> int:
    """Everything a flight needs: link, log, dashboard, session, report."""
    from groundstation.progress import Progress

    async with contextlib.AsyncExitStack() as stack:
        link = await stack.enter_async_context(open_link(args, key))
        await _failsafe_settings(args, link)  # before anything is armed
        baseline = link.client.status
        dash = await _dashboard(args.dashboard, stack)
        label = Path(table_name).stem if table_name else mode  # 20261216-171534-square.jsonl
        try:
            flog = FlightLog(args.log, label, dash)
        except OSError as exc:
            _err(f"{args.log}: cannot create the flight log: {exc.strerror or exc}; not arming")
            return EXIT_ERROR
        flog.write(
            "start",
            mode=mode,
            table=table_name,
            relay=str(link.relay),
            sim=bool(args.sim),
            version=VERSION,
        )
        if flog.failure is not None:  # before arming: refuse rather than fly unrecorded
            flog.close()
            _err(f"{flog.path}: cannot write the flight log: {flog.failure}; not arming")
            return EXIT_ERROR
        link.client.on_relay_moved = lambda old, new: flog.event("relay_moved", f"{old} -> {new}")
        if preflight is not None:
            flog.event("preflight", ("ok: " if preflight.ok else "FAILED: ") + preflight.summary())
        progress = Progress()
        pilot = make_pilot()
        session = FlightSession(
            link.client,
            pilot,
            flog,
            failsafe_power=args.failsafe_power,
            failsafe_duration=args.failsafe_duration,
            baseline=baseline,
            on_update=progress.update,
        )
        remove = _install_abort(session)
        feed_task: asyncio.Task[None] | None = None
        if link.sim is not None and link.sim.truth_log is not None:
            from groundstation.schedule import Periodic
            from groundstation.truthfeed import TRUTH_POLL_S, TruthFeed

            feed = TruthFeed(link.sim.truth_log, flog)
            ticker = Periodic(TRUTH_POLL_S, lambda k: feed.poll())
            feed_task = asyncio.create_task(ticker.run(), name="truth feed")
        try:
            code = await (runner(session) if runner is not None else session.run())
        except BaseException as exc:
            flog.write("error", message=str(exc) or type(exc).__name__)
            session.result, session.exit_code = "error", EXIT_ERROR
            raise
        finally:
            if feed_task is not None:
                feed_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await feed_task
            remove()
            progress.finish()
            session.end_record()
            flog.close()
        truth = flog.path.with_name(flog.path.stem + "-truth.jsonl")
        if link.sim is not None:
            link.sim.keep_truth_log(truth)  # copied once quad-sim has stopped and flushed it
    print_flight_report(
        flog.path,
        truth if args.sim and truth.exists() else None,
        args.no_plot,
        # the log stopped early (a full disk): no `end` record, the session knows the result
        outcome=(session.result, code) if flog.failure is not None else None,
    )
    if preflight is not None:
        print(f"preflight {'ok' if preflight.ok else 'FAILED'}: {preflight.summary()}")
    if flog.failure_text is not None:
        _err(flog.failure_text)
    if session.error_message is not None:
        _err(f"{session.error_message}; nothing was flown, see {flog.path}")
    if code == EXIT_ABORTED:
        why = f" ({session.abort_reason})" if session.abort_reason else ""
        _err(f"flight aborted{why}; see {flog.path}")
    return code


def print_flight_report(
    log: Path, truth: Path | None, no_plot: bool, outcome: tuple[str, int] | None = None
) -> None:
    """Every flight's report, from its log; a damaged log never changes the flight's result.

    ``outcome`` (result, exit code) stands in for a log that stopped before its end record.
    """
    from groundstation.report import analyse

    try:
        rep = analyse(log, truth)
    except LogInvalid as exc:  # e.g. a disk that filled mid-line
        _err(f"no flight report: {exc}")
        return
    if outcome is not None:
        rep.result, rep.exit_code = outcome
    if not no_plot and rep.armed:  # a session that never armed: one line, no picture
        try:
            from groundstation.plot import plot_log

            rep.picture = plot_log(log)
        except MissingExtra as exc:
            _err(f"no picture: {exc}")
        except OSError as exc:  # e.g. the same full disk that stopped the log
            _err(f"no picture: cannot write it: {exc.strerror or exc}")
    print(rep.text())


def cmd_fly(args: argparse.Namespace) -> int:
    from groundstation.table_pilot import TablePilot

    table = _load(args.table, args.max_tilt)  # the whole table, before anything is sent
    key = _check_link_args(args)
    pre = _preflight(args, table)  # before anything is armed
    return asyncio.run(
        fly_session(args, key, "table", lambda: TablePilot(table), str(args.table), preflight=pre)
    )


def cmd_joystick(args: argparse.Namespace) -> int:
    from groundstation import joystick_flight

    if args.list_devices:
        return asyncio.run(joystick_flight.list_devices(args.list_duration))
    if args.keyboard:
        from groundstation.keyboard import fly_keyboard, stdin_problem

        if args.mapping is not None:
            raise UsageError("--keyboard has its own keys: leave out --mapping")
        if (why := stdin_problem()) is not None:
            raise UsageError(why)
        return asyncio.run(fly_keyboard(args, _check_link_args(args)))
    mapping = joystick_flight.load_mapping_arg(args.mapping, args.max_tilt)
    key = _check_link_args(args)
    return asyncio.run(joystick_flight.fly(args, key, mapping))


# ---------------------------------------------------------------------- admin


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    out = []
    for n, r in enumerate(cells):
        out.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if n == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def _fmt_value(v: float | int) -> str:
    return str(v) if isinstance(v, int) else f"{v:.6g}"


def _param_json(module: str, p: ParamInfo) -> dict[str, Any]:
    """One parameter for ``param list/get --json``."""
    return {
        "module": module,
        "id": p.param,
        "name": p.name,
        "type": p.type.name.lower(),
        "value": p.value,
    }


def _module_name(mid: int) -> str:
    return Module(mid).name if mid in Module._value2member_map_ else str(mid)


async def _admin(args: argparse.Namespace, key: bytes | None) -> int:
    async with open_link(args, key) as link:
        c = link.client
        cmd = args.command if args.command != "param" else f"param {args.param_cmd}"
        if cmd == "modules":
            rows = await admin.modules(c)
            if args.json:
                print(
                    json.dumps(
                        [{"module": r.module, "name": r.name, "active": r.active} for r in rows]
                    )
                )
            else:
                print(
                    _table(
                        ["id", "module", "active"],
                        [[r.module, r.name, "yes" if r.active else "no"] for r in rows],
                    )
                )
        elif cmd == "param list":
            mid, mname = await admin.resolve_module(c, args.module)
            params = await admin.list_params(c, mid)
            if args.json:
                print(json.dumps([_param_json(mname, p) for p in params]))
            else:
                print(f"{mname} ({mid}): {len(params)} parameters")
                print(
                    _table(
                        ["id", "name", "type", "value"],
                        [
                            [p.param, p.name, p.type.name.lower(), _fmt_value(p.value)]
                            for p in params
                        ],
                    )
                )
        elif cmd == "param get":
            mid, mname = await admin.resolve_module(c, args.module)
            p = await admin.get_param(c, mid, args.name)
            if args.json:
                print(json.dumps(_param_json(mname, p)))
            else:
                print(f"{mname}.{p.name} = {_fmt_value(p.value)} ({p.type.name.lower()})")
        elif cmd == "param set":
            mid, mname = await admin.resolve_module(c, args.module)
            old, new = await admin.set_param(c, mid, args.name, args.value)
            if args.json:
                print(
                    json.dumps(
                        {
                            "module": mname,
                            "name": new.name,
                            "type": new.type.name.lower(),
                            "old": old.value,
                            "new": new.value,
                        }
                    )
                )
            else:
                print(f"{mname}.{new.name}: {_fmt_value(old.value)} -> {_fmt_value(new.value)}")
        elif cmd == "errors":
            entries = await admin.errors(c)
            if args.json:
                print(
                    json.dumps(
                        [
                            {
                                "time_ms": e.time_ms,
                                "module": _module_name(e.module),
                                "code": e.code,
                                "event": admin.checker_event_name(e.code),
                            }
                            for e in entries
                        ]
                    )
                )
            elif not entries:
                print("no entries in the controller's checker log")
            else:
                print(
                    _table(
                        ["time (s)", "module", "code", "event"],
                        [
                            [
                                f"{e.time_ms / 1000:.3f}",
                                _module_name(e.module),
                                e.code,
                                admin.checker_event_name(e.code),
                            ]
                            for e in entries
                        ],
                    )
                )
        elif cmd == "reset":
            await admin.reset(c)
            print(json.dumps({"reset": "ok"}) if args.json else "controller reset: ok")
    return EXIT_OK


def cmd_admin(args: argparse.Namespace) -> int:
    key = _check_link_args(args)
    if args.sim:
        print(operator_cli.NOTHING_PERSISTS, file=sys.stderr)
    return asyncio.run(_admin(args, key))


def cmd_plot(args: argparse.Namespace) -> int:
    from groundstation.plot import plot_log

    out = plot_log(args.logfile, args.out)  # LogInvalid for anything not a flight log
    print(out)
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    read_log(args.logfile)  # LogInvalid before anything is served
    try:  # the dashboard package's own replay command: serve, play, linger, stop
        from groundstation.dashboard.cli import run_replay
    except ImportError as exc:
        raise UsageError(f"the dashboard is not available in this installation ({exc})") from None
    spec = args.dashboard
    try:
        return asyncio.run(run_replay(args.logfile, spec.host, spec.port, args.speed, args.linger))
    except KeyboardInterrupt:
        return EXIT_OK  # Ctrl-C is how a lingering replay ends


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "keygen": cmd_keygen,
    "check": cmd_check,
    "fly": cmd_fly,
    "joystick": cmd_joystick,
    "modules": cmd_admin,
    "param": cmd_admin,
    "errors": cmd_admin,
    "reset": cmd_admin,
    "plot": cmd_plot,
    "replay": cmd_replay,
    "report": operator_cli.cmd_report,
    "sim": operator_cli.cmd_sim,
}


def apply_config(args: argparse.Namespace) -> None:
    """Fill the options not given on the command line from the file / environment."""
    if args.command == "sim":
        return  # its --listen/--key are the relay's own, not the ground station's settings
    cfg = load_config(args.config)
    # A link given on the command line (--relay, --listen or --sim) replaces the file's.
    chosen = hasattr(args, "relay") and bool(_link_modes(args))
    for name in FIELDS:
        if not hasattr(args, name) or getattr(args, name) is not None:
            continue
        if chosen and name in ("relay", "listen"):
            continue
        if getattr(args, "sim", False) and name == "key":
            continue  # --sim brings its own relay and key
        setattr(args, name, getattr(cfg, name))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        apply_config(args)
    except ConfigError as exc:
        _err(str(exc))
        return EXIT_USAGE
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(name)s: %(levelname)s: %(message)s",
    )
    try:
        return COMMANDS[args.command](args)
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
        flying = args.command in ("fly", "joystick")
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
    except OSError as exc:
        _err(f"{exc}")
        return EXIT_ERROR
    except Exception as exc:  # a bug: still one line for the user, details with -v
        logging.getLogger(PROG).debug("internal error", exc_info=True)
        _err(f"internal error: {type(exc).__name__}: {exc} (run with -v for details)")
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
