"""Console script ``quadlink-reflector``: a UDP reflector for two ends behind carrier NAT.

Runs on a small server with a public address (docs/DEPLOY.md "Both ends behind a carrier
NAT"). The rules are :mod:`reflector.core`; this is the asyncio wiring: one UDP socket
per side of each pair, one event loop, counters logged every ``--stats`` seconds and at
exit. Exit status: 0 after SIGTERM/SIGINT, 2 for a bad option, 1 when a port cannot be
bound.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import signal
import sys
from typing import NoReturn, cast

from reflector.core import Addr, PairSpec, Reflector, Side
from reflector.errors import ReflectorError
from shared.defaults import REFLECTOR_GS_PORT, REFLECTOR_RELAY_PORT
from shared.helptext import HelpTables, document
from shared.schedule import Periodic

log = logging.getLogger("reflector")

DEFAULT_STATS_S = 60.0

_PAIR = f"pi1:{REFLECTOR_RELAY_PORT}:{REFLECTOR_GS_PORT}"
HELP = HelpTables(
    examples={
        "": [
            f"quadlink-reflector --pair {_PAIR}",
            (
                f"quadlink-reflector --bind 0.0.0.0 --pair {_PAIR} "
                f"--pair pi2:{REFLECTOR_GS_PORT + 1}:{REFLECTOR_GS_PORT + 2}"
            ),
            f"quadlink-reflector --bind 127.0.0.1 --pair {_PAIR} --stats 5",
            f"quadlink-reflector --pair {_PAIR} --stats 0   # counters only at exit",
            f"quadlink-reflector --pair {_PAIR} --log-level WARNING   # moves only",
        ]
    }
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def parse_pair(text: str) -> PairSpec:
    """``ID:RELAY_PORT:GS_PORT`` -> :class:`PairSpec`; :class:`ReflectorError` (one line)."""
    parts = text.split(":")
    if len(parts) != 3 or not parts[0]:
        raise ReflectorError(f"--pair {text!r}: want ID:RELAY_PORT:GS_PORT, e.g. pi1:14700:14701")
    try:
        relay_port, gs_port = int(parts[1]), int(parts[2])
    except ValueError:
        raise ReflectorError(f"--pair {text!r}: the ports must be numbers") from None
    for port in (relay_port, gs_port):
        if not 1 <= port <= 65535:
            raise ReflectorError(f"--pair {text!r}: port {port} is not in 1..65535")
    return PairSpec(parts[0], relay_port, gs_port)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="quadlink-reflector",
        description=(
            "Forward a relay's and a ground station's sealed datagrams to each other when "
            "both are behind carrier NAT: both dial out to this program's public address. "
            "It pairs them by relay id, holds no key (it cannot read or forge what it "
            "forwards), rate-limits each side and keeps a fixed amount of state per pair."
        ),
    )
    p.add_argument(
        "--pair",
        metavar="ID:RELAY_PORT:GS_PORT",
        action="append",
        required=True,
        help="a relay id and its two UDP ports: the relay's --peer is RELAY_PORT, the "
        "ground station's --relay is GS_PORT (repeat for more relays)",
    )
    p.add_argument(
        "--bind", metavar="HOST", default="0.0.0.0", help="address to listen on (%(default)s)"
    )
    p.add_argument(
        "--stats",
        metavar="S",
        type=float,
        default=DEFAULT_STATS_S,
        help="log each pair's counters every S seconds (default %(default)g; 0: only at exit)",
    )
    p.add_argument("--log-level", metavar="LEVEL", default="INFO", help="DEBUG, INFO, WARNING")
    document(p, HELP)
    return p


class _Port(asyncio.DatagramProtocol):
    def __init__(self, app: App, pair_id: str, side: Side) -> None:
        self.app = app
        self.pair_id = pair_id
        self.side = side
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self.app.received(self, data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        log.debug("%s %s port: %s", self.pair_id, self.side.value, exc)


def _same(proto: _Port) -> _Port:
    return proto


class App:
    def __init__(self, pairs: list[PairSpec]) -> None:
        self.core = Reflector(pairs)
        self.ports: dict[tuple[str, Side], _Port] = {}
        self.loop = asyncio.get_running_loop()

    async def bind(self, host: str) -> None:
        for pair in self.core.pairs.values():
            for side in Side:
                port = pair.spec.port(side)
                proto = _Port(self, pair.spec.pair_id, side)
                try:
                    await self.loop.create_datagram_endpoint(
                        functools.partial(_same, proto), local_addr=(host, port)
                    )
                except OSError as exc:
                    raise OSError(f"cannot bind UDP {host}:{port}: {exc.strerror}") from None
                self.ports[(pair.spec.pair_id, side)] = proto
                log.info("pair %s: %s port %s:%d", pair.spec.pair_id, side.value, host, port)

    def received(self, port: _Port, data: bytes, src: Addr) -> None:
        v = self.core.datagram(port.pair_id, port.side, src, data, self.loop.time())
        if v.moved is not None:
            old, new = v.moved
            if old is None:
                log.info("pair %s: %s at %s:%d", port.pair_id, port.side.value, *new)
            else:
                log.warning(
                    "pair %s: %s moved %s:%d -> %s:%d", port.pair_id, port.side.value, *old, *new
                )
        if v.to is None:
            return
        out = self.ports[(port.pair_id, port.side.other)].transport
        if out is not None:
            out.sendto(data, v.to)

    def stats(self) -> None:
        for pair in self.core.pairs.values():
            fwd = ", ".join(f"{s.value} {pair.forwarded[s]}" for s in Side)
            drops = ", ".join(f"{k} {n}" for k, n in sorted(pair.dropped.items())) or "none"
            log.info("pair %s: forwarded %s; dropped %s", pair.spec.pair_id, fwd, drops)

    def close(self) -> None:
        for p in self.ports.values():
            if p.transport is not None:
                p.transport.close()


async def serve(pairs: list[PairSpec], host: str, stats_s: float) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    app = App(pairs)
    try:
        await app.bind(host)
        log.info("reflector ready: %d pair(s)", len(pairs))
        async with asyncio.TaskGroup() as tg:
            if stats_s > 0:

                def tick(k: int) -> bool:
                    if k:  # not at start: nothing to say yet
                        app.stats()
                    return True

                stats = tg.create_task(Periodic(stats_s, tick).run(), name="stats")
            await stop.wait()
            if stats_s > 0:
                stats.cancel()
    finally:
        app.stats()
        app.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        pairs = [parse_pair(t) for t in a.pair]
        Reflector(pairs)  # the ids and ports must differ
    except ReflectorError as exc:
        print(f"quadlink-reflector: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"quadlink-reflector: --pair: {exc}", file=sys.stderr)
        return 2
    if a.log_level.upper() not in ("DEBUG", "INFO", "WARNING", "ERROR"):
        print("quadlink-reflector: --log-level: DEBUG, INFO, WARNING or ERROR", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=a.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return asyncio.run(serve(pairs, a.bind, a.stats))
    except OSError as exc:
        print(f"quadlink-reflector: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
