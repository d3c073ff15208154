"""A flight's session: the link (``--relay``/``--listen``/``--sim``), the signals, the run.

:func:`open_link` starts the simulator if asked, opens the client and checks the link;
:func:`fly_session` is everything a flight needs around a :class:`FlightSession` (failsafe
settings, dashboard, flight log, Ctrl-C/SIGTERM handling, truth feed, the report after).
Both take the typed :class:`~groundstation.options.Options`; the CLI only builds it.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from groundstation import admin
from groundstation.client import ControllerError, LinkClient, RequestTimeout
from groundstation.flight import EXIT_ABORTED, EXIT_ERROR, EXIT_USAGE, FlightSession, Pilot
from groundstation.flightlog import FlightLog, Publisher
from groundstation.linkreplay import LinkProxy, TraceInvalid, describe, replay_model
from groundstation.logreader import LogInvalid
from groundstation.options import (
    VERSION,
    FlightOptions,
    LinkOptions,
    Options,
    UsageError,
    err,
)
from groundstation.simstack import SimStack
from shared.envelope import KeyFileError, read_key_file
from shared.extras import MissingExtra
from shared.models import HostPort

if TYPE_CHECKING:
    from groundstation.mavlink import MavlinkEndpoint
    from groundstation.preflight import PreflightResult
    from groundstation.tables import Table, VerticalAbility

_err = err


@dataclass
class Link:
    client: LinkClient
    sim: SimStack | None
    relay: HostPort
    proxy: LinkProxy | None = None
    """``--link TRACE``: the replayed link between the client and the simulator's relay."""


def check_link(args: LinkOptions) -> bytes | None:
    """One link mode, and its key read (None for ``--sim``); :class:`UsageError` otherwise."""
    modes = args.modes()
    if len(modes) > 1:
        raise UsageError(f"{' and '.join(modes)} exclude each other: give one of them")
    if args.fc is not None and not args.sim:
        raise UsageError("--fc chooses the simulated flight controller: it needs --sim")
    if args.sitl is not None and args.fc != "betaflight":
        raise UsageError("--sitl needs --sim --fc betaflight")
    if args.link_trace is not None:
        if not args.sim:
            raise UsageError("--link replays a trace in front of the simulator: it needs --sim")
        try:
            replay_model(args.link_trace, args.seed, args.link_start_s)
        except TraceInvalid as exc:
            raise UsageError(str(exc)) from None
    elif args.link_start_s:
        raise UsageError("--link-start needs --link TRACE")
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
async def open_link(
    args: LinkOptions, key: bytes | None, flight: FlightOptions | None = None
) -> AsyncIterator[Link]:
    """Start the simulator if asked, open the client, and check the link (link first).

    ``flight``: a flight's abort settings, given to the simulator's relay as well.
    """
    async with contextlib.AsyncExitStack() as stack:
        sim: SimStack | None = None
        proxy: LinkProxy | None = None
        if args.sim:
            relay_args: list[str] = []
            if flight is not None:  # the same on both sides
                relay_args += ["--failsafe-power", str(flight.failsafe_power)]
                relay_args += ["--failsafe-duration", str(flight.failsafe_duration_s)]
            fc = args.fc or "quadlink"
            failsafe = None
            if flight is not None:  # also Betaflight's own failsafe layer (relay fc-setup)
                failsafe = (flight.failsafe_power, flight.failsafe_duration_s)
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
                    sitl=args.sitl,
                    failsafe=failsafe,
                )
            )
            assert sim.relay is not None and sim.key_path is not None
            relay, key = sim.relay, read_key_file(sim.key_path)
            if args.link_trace is not None:
                model = replay_model(args.link_trace, args.seed, args.link_start_s)
                proxy = await stack.enter_async_context(LinkProxy(model, relay))
                print(describe(model), file=sys.stderr)
                relay = proxy.address
            client = LinkClient(relay, key)
        elif args.listen is not None:
            assert key is not None
            client = LinkClient.listening(args.listen, key)
        else:
            assert key is not None and args.relay is not None
            client = LinkClient(args.relay, key)
        await stack.enter_async_context(client)
        if client.listen is not None:
            print(
                f"waiting on {client.listen} for the relay to dial in "
                f"(up to {args.listen_timeout_s:g} s)",
                file=sys.stderr,
            )
        relay = await client.wait_for_relay(args.listen_timeout_s)
        if client.listen is not None:
            print(f"relay dialled in from {relay}", file=sys.stderr)
        await client.check_link(args.hello_timeout_s)
        client.keep_session()  # a relay restart mid-command: join again by itself
        yield Link(client, sim, relay, proxy)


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


def _notice(msg: str) -> None:
    """One line for the operator, also between redraws of the progress line."""
    print(("\r\x1b[K" if sys.stderr.isatty() else "") + msg, file=sys.stderr)


async def _mavlink(args: FlightOptions, stack: contextlib.AsyncExitStack) -> MavlinkEndpoint | None:
    """``--mavlink URL``: the flight's MAVLink endpoint (groundstation/mavlink.py), open."""
    if args.mavlink is None:
        return None
    from groundstation.mavlink import MavlinkEndpoint
    from groundstation.mavlink_udp import MavlinkSocketError

    try:
        return await stack.enter_async_context(MavlinkEndpoint(args.mavlink, args.sysid))
    except MavlinkSocketError as exc:
        raise UsageError(str(exc)) from None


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


async def _failsafe_settings(args: FlightOptions, link: Link) -> None:
    """The controller's own failsafe (CONNECTION) against our abort settings.

    ``--sim``: set to match (SET_CONFIG by name). A real controller: read once and warn
    (one line) when it differs; the operator sets it with ``param set CONNECTION``.
    """
    power, duration = args.failsafe_power, args.failsafe_duration_s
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


VerticalCheck = Callable[["VerticalAbility"], list[str]]
"""What a flight needs of the controller's vertical modes: the error lines (empty = ok)."""


async def _vertical_refusals(link: Link, check: VerticalCheck) -> list[str]:
    """The lines refusing a flight the controller cannot fly (climb/height/land)."""
    try:
        ability = await admin.controller_vertical(link.client)
    except (ControllerError, RequestTimeout, admin.AdminError) as exc:
        return [f"cannot read the controller's ATTITUDE_CTRL parameters ({exc})"]
    return check(ability)


def table_check(table: Table) -> VerticalCheck:
    """A table's vertical rows against the controller (:meth:`Table.refusals`)."""
    return lambda ability: [str(e) for e in table.refusals(ability)]


async def fly_session(
    opts: Options,
    key: bytes | None,
    mode: str,
    make_pilot: Callable[[], Pilot],
    table_name: str | None,
    runner: Callable[[FlightSession], Awaitable[int]] | None = None,
    preflight: PreflightResult | None = None,
    vertical: VerticalCheck | None = None,
) -> int:
    """Everything a flight needs: link, log, dashboard, session, report.

    ``vertical`` (a table with climb, height or land rows, a joystick in climb mode) is
    checked against what the controller can fly (its ATTITUDE_CTRL parameters) before
    anything is armed: anything it cannot fly refuses the flight (one line each, exit 2).
    """
    from groundstation.progress import Progress, set_current

    link_opts, args = opts.need_link(), opts.need_flight()

    async with contextlib.AsyncExitStack() as stack:
        mav = await _mavlink(args, stack)  # its socket before anything starts
        link = await stack.enter_async_context(open_link(link_opts, key, args))
        await _failsafe_settings(args, link)  # before anything is armed
        if vertical is not None:
            refused = await _vertical_refusals(link, vertical)
            if refused:
                for line in refused:
                    print(line, file=sys.stderr)
                what = table_name or mode
                _err(f"{what}: the controller cannot fly this; nothing was sent")
                return EXIT_USAGE
        baseline = link.client.status
        dash = await _dashboard(args.dashboard, stack)
        label = Path(table_name).stem if table_name else mode  # 20261216-171534-square.jsonl
        if mav is not None:
            mav.also, dash = dash, mav  # the GCS gets every record, then the dashboard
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
            sim=link_opts.sim,
            version=VERSION,
        )
        if flog.failure is not None:  # before arming: refuse rather than fly unrecorded
            flog.close()
            _err(f"{flog.path}: cannot write the flight log: {flog.failure}; not arming")
            return EXIT_ERROR
        if link.proxy is not None:
            m = link.proxy.model
            flog.write(
                "link_replay", trace=str(link_opts.link_trace), start_s=m.start_s, seed=m.seed
            )
        link.client.on_relay_moved = lambda old, new: flog.event("relay_moved", f"{old} -> {new}")
        if preflight is not None:
            flog.event("preflight", ("ok: " if preflight.ok else "FAILED: ") + preflight.summary())
            # before the flight, where the pilot reads it (not under the report after it)
            print(f"preflight {'ok' if preflight.ok else 'FAILED'}: {preflight.summary()}")
        progress = Progress()
        set_current(progress)
        pilot = make_pilot()
        session = FlightSession(
            link.client,
            pilot,
            flog,
            failsafe_power=args.failsafe_power,
            failsafe_duration=args.failsafe_duration_s,
            baseline=baseline,
            on_update=progress.update,
        )
        session.on_notice = _notice
        if mav is not None:
            mav.attach(session)
            print(f"mavlink: {mav.url} (system {mav.sysid}): {mav.control_line()}", file=sys.stderr)
            if (warning := mav.exposure_warning()) is not None:
                _err(warning)
        remove = _install_abort(session)
        feed_task: asyncio.Task[None] | None = None
        if link.sim is not None and link.sim.truth_log is not None:
            from groundstation.truthfeed import TRUTH_POLL_S, TruthFeed
            from shared.schedule import Periodic

            feed = TruthFeed(link.sim.truth_log, flog)
            progress.truth = lambda: feed.latest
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
            set_current(None)
            session.end_record()
            flog.close()
        truth = flog.path.with_name(flog.path.stem + "-truth.jsonl")
        if link.sim is not None:
            link.sim.keep_truth_log(truth)  # copied once quad-sim has stopped and flushed it
    print_flight_report(
        flog.path,
        truth if link_opts.sim and truth.exists() else None,
        args.no_plot,
        # the log stopped early (a full disk): no `end` record, the session knows the result
        outcome=(session.result, code) if flog.failure is not None else None,
    )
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
