"""``groundstation report`` and ``groundstation sim``: the operator's own commands.

Kept apart from :mod:`groundstation.cli` (which parses and dispatches) so that the
two stay small; neither imports the other's internals.

* ``report LOG`` prints the flight report of any flight log (the one ``fly`` prints
  after every flight), with the simulator's truth log when it lies beside the log.
* ``sim`` keeps quad-sim and a real relay running on loopback until Ctrl-C, and
  prints the ``--relay HOST:PORT --key KEYFILE`` to give every other command, so
  that ``param set`` and the checker log persist between commands (a one-shot
  ``--sim`` starts a fresh simulator for one command and throws it away).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from pathlib import Path

from groundstation.linkreplay import LinkModel, LinkProxy, TraceInvalid, describe, replay_model
from groundstation.options import Options, UsageError
from groundstation.report import analyse
from groundstation.simstack import SimError, SimStack
from shared.defaults import HOLD_TIMEOUT_S, LINK_TIMEOUT_S
from shared.envelope import KeyFileError, read_key_file, write_key_file

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_LINK = 3
NOTHING_PERSISTS = (
    "groundstation: --sim: this simulator lives for this one command, nothing persists "
    "(for one that stays up between commands: groundstation sim)"
)


def truth_beside(log: Path) -> Path | None:
    """``<name>-truth.jsonl`` next to ``<name>.jsonl`` (what ``fly --sim`` keeps), if any."""
    cand = log.with_name(log.stem + "-truth.jsonl")
    return cand if cand.is_file() and not log.stem.endswith("-truth") else None


def cmd_report(args: Options) -> int:
    """The flight report of a log; LogInvalid (exit 2) for anything that is not one."""
    log = args.need_path(args.logfile)
    rep = analyse(log, truth_beside(log))
    png = log.with_suffix(".png")
    if png.is_file():
        rep.picture = png
    print(json.dumps(rep.as_dict()) if args.json else rep.text())
    return EXIT_OK


def _sim_key(path: Path | None) -> Path | None:
    """``--key``: an existing key file is used; a missing one is created (mode 0600)."""
    if path is None:
        return None
    try:
        if path.exists():
            read_key_file(path)  # refuse a bad one now, not in the relay's stderr
        else:
            write_key_file(path)
            print(f"wrote a new key to {path} (mode 0600)", file=sys.stderr)
    except KeyFileError as exc:
        raise SimError(str(exc)) from None
    except OSError as exc:
        raise SimError(f"{path}: {exc.strerror or exc}") from None
    return path


async def run_sim(args: Options) -> int:
    key = _sim_key(args.key)
    model: LinkModel | None = None
    if args.link_trace is not None:
        try:
            model = replay_model(args.link_trace, args.seed, args.link_start_s)
        except TraceInvalid as exc:
            print(f"groundstation sim: {exc}", file=sys.stderr)
            return EXIT_USAGE
    elif args.link_start_s:
        print("groundstation sim: --link-start needs --link TRACE", file=sys.stderr)
        return EXIT_USAGE
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        async with contextlib.AsyncExitStack() as exits:
            # with --link the relay gets a free port and --listen is the replayed link's
            relay_at = args.listen if model is None else None
            stack = await exits.enter_async_context(
                SimStack(seed=args.seed, listen=relay_at, key_file=key, truth_log=False)
            )
            where = stack.relay
            if model is not None:
                assert stack.relay is not None
                host, port = ("127.0.0.1", 0) if args.listen is None else args.listen.pair
                proxy = LinkProxy(model, stack.relay, host, port)
                where = (await exits.enter_async_context(proxy)).address
                print(describe(model), file=sys.stderr)
            link = f"--relay {where} --key {stack.key_path}"
            print(
                "groundstation sim: quad-sim and a relay are running on "
                f"{where}; Ctrl-C stops them\n"
                f"give every other command:  {link}\n"
                f"  e.g. groundstation param set CONNECTION failsafe_power 0.35 {link}\n"
                f"       groundstation fly tables/square.csv {link}",
                flush=True,
            )
            stopper = asyncio.ensure_future(stop.wait())
            died = asyncio.ensure_future(stack.wait_exit())
            try:
                done, _ = await asyncio.wait({stopper, died}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopper.cancel()
                died.cancel()
            if died in done:
                print(f"groundstation sim: {died.result()}; stopping", file=sys.stderr)
                return EXIT_LINK
            print("groundstation sim: stopping quad-sim and the relay", file=sys.stderr)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    return EXIT_OK


def cmd_sim(args: Options) -> int:
    return asyncio.run(run_sim(args))


async def run_link_test(args: Options, key: bytes | None) -> int:
    """``groundstation link-test``: open the link (``--relay``/``--listen``/``--sim``), probe."""
    from groundstation.linktest import measure, summarise, verdict, write_record
    from groundstation.session import open_link

    seconds, record = args.seconds, args.record
    if record is not None and not record.parent.is_dir():
        raise UsageError(f"--record {record}: no such folder {record.parent}")
    async with open_link(args.need_link(), key) as link:
        print(f"link-test: probing {link.relay} for {seconds:g} s ...", file=sys.stderr)
        probes = await measure(link.client, seconds)
    for line in summarise(probes):
        print(line)
    print(verdict(probes, seconds).text(LINK_TIMEOUT_S, HOLD_TIMEOUT_S))
    if record is not None:
        write_record(record, probes)
        print(f"recorded {len(probes)} probes to {record} (replay it: --sim --link {record})")
    return EXIT_OK
