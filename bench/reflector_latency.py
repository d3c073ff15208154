"""What the reflector adds to a round trip, on loopback: one command.

    .venv/bin/python bench/reflector_latency.py [--count 2000] [--rate 100]

Starts the real ``quadlink-reflector`` (one pair) as a subprocess, and in this process a
"relay" socket that echoes every datagram back and a "ground station" socket that sends
``--count`` datagrams of a sealed SETPOINT's size (53 bytes, frame magic first) at
``--rate`` per second on an absolute schedule. Prints the round-trip distribution through
the reflector (ground station -> reflector -> relay -> reflector -> ground station: two
passes) and, for comparison, straight to the echoing socket; and the datagrams lost (over
the rate limit when ``--rate`` is above it). Each datagram carries its send time.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import struct
import sys
import time
from pathlib import Path
from typing import cast

from shared.frame import MAGIC_BYTES

REFLECTOR = str(Path(sys.executable).with_name("quadlink-reflector"))
SIZE = 53  # a SETPOINT frame (29) + counter (8) + tag (16)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Echo(asyncio.DatagramProtocol):
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.t = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        self.t.sendto(data, addr)


class Probe(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.rtts: list[float] = []

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        (sent,) = struct.unpack_from("<d", data, len(MAGIC_BYTES))
        self.rtts.append(time.perf_counter() - sent)


async def measure(target: tuple[str, int], count: int, rate: float) -> tuple[list[float], int]:
    loop = asyncio.get_running_loop()
    probe = Probe()
    tr, _ = await loop.create_datagram_endpoint(lambda: probe, remote_addr=target)
    start = loop.time()
    for k in range(count):
        await asyncio.sleep(max(0.0, start + k / rate - loop.time()))
        body = MAGIC_BYTES + struct.pack("<d", time.perf_counter())
        tr.sendto(body + bytes(SIZE - len(body)))
    await asyncio.sleep(0.5)
    tr.close()
    return probe.rtts, count - len(probe.rtts)


def describe(label: str, rtts: list[float], lost: int) -> str:
    us = sorted(r * 1e6 for r in rtts)
    if not us:
        return f"{label}: nothing came back ({lost} lost)"
    q = statistics.quantiles(us, n=100)
    return (
        f"{label}: p50 {q[49]:.0f} us, p99 {q[98]:.0f} us, max {us[-1]:.0f} us "
        f"({len(us)} answered, {lost} lost)"
    )


async def main_async(count: int, rate: float) -> None:
    loop = asyncio.get_running_loop()
    relay_port, gs_port = free_port(), free_port()
    refl = await asyncio.create_subprocess_exec(
        REFLECTOR,
        "--bind",
        "127.0.0.1",
        "--pair",
        f"bench:{relay_port}:{gs_port}",
        "--stats",
        "0",
        "--log-level",
        "WARNING",
    )
    try:
        await asyncio.sleep(1.0)  # the reflector binds its ports
        echo, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
        # the relay side dials in first (as the relay's status does), then the ground station
        echo.sendto(MAGIC_BYTES + bytes(SIZE - len(MAGIC_BYTES)), ("127.0.0.1", relay_port))
        await asyncio.sleep(0.2)
        direct = echo.get_extra_info("sockname")
        rtts, lost = await measure(direct, count, rate)
        print(describe("direct (no reflector)", rtts, lost))
        rtts, lost = await measure(("127.0.0.1", gs_port), count, rate)
        print(describe("through the reflector", rtts, lost))
        echo.close()
    finally:
        refl.terminate()
        await refl.wait()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--rate", type=float, default=100.0, help="datagrams per second")
    a = p.parse_args()
    asyncio.run(main_async(a.count, a.rate))


if __name__ == "__main__":
    main()
