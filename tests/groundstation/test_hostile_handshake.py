"""A hostile key-holder or a recording on the wire, against the real `groundstation`,
`relay` and `quad-sim` on loopback.

* One recorded, valid HELLO replayed at 2,000/s from 64 source ports does not stop new
  ground stations from joining (a replay costs nothing new: the same nonce_g gets the
  same challenge; budgets are per source address).
* A ground station whose HELLO is not answered says what it saw: a relay answering
  other HELLOs, or nothing at all.
"""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

from groundstation.simstack import SimStack
from shared.envelope import Direction, new_nonce, read_key_file, seal_handshake
from shared.messages import Challenge, Hello, encode
from tests.relay.helpers import make_key

from .helpers import run_gs

FLOOD_PORTS = 64
FLOOD_RATE_HZ = 2000.0


async def _flood(datagram: bytes, to: tuple[str, int], sent: list[int]) -> None:
    """``datagram`` at FLOOD_RATE_HZ, round robin over FLOOD_PORTS source ports, in
    batches every 10 ms on an absolute schedule (until cancelled)."""
    socks = []
    for _ in range(FLOOD_PORTS):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    loop = asyncio.get_running_loop()
    period, per_batch = 0.01, int(FLOOD_RATE_HZ * 0.01)
    start, k, i = loop.time(), 0, 0
    try:
        while True:
            for _ in range(per_batch):
                try:
                    socks[i % FLOOD_PORTS].sendto(datagram, to)
                    sent[0] += 1
                except BlockingIOError:
                    pass
                i += 1
            k += 1
            await asyncio.sleep(max(0.0, start + k * period - loop.time()))
    finally:
        for s in socks:
            s.close()


async def test_replayed_hello_flood_from_64_ports_does_not_stop_new_joins() -> None:
    async with SimStack() as stack:
        assert stack.key_path is not None and stack.relay is not None
        key = read_key_file(stack.key_path)
        # A HELLO a ground station sent once (recorded on the path): valid tag, K, counter 0.
        recorded = seal_handshake(key, Direction.UPLINK, encode(Hello(new_nonce()), 7))
        sent = [0]
        flood = asyncio.create_task(_flood(recorded, stack.relay.pair, sent))
        try:
            await asyncio.sleep(1.0)  # the flood is on before anybody joins
            link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
            results = []
            for _ in range(4):
                results.append(await run_gs("modules", *link))
        finally:
            flood.cancel()
            await asyncio.gather(flood, return_exceptions=True)
        assert sent[0] > 2000
        for r in results:
            assert r.rc == 0, r.err
            assert "IMU_HORIZON" in r.out


class _OtherHellosAnswerer(asyncio.DatagramProtocol):
    """A peer that answers every datagram with a recorded CHALLENGE for a nonce_g the
    asker never sent (what a ground station sees while the relay answers others)."""

    def __init__(self, reply: bytes) -> None:
        self.reply = reply
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        self.transport.sendto(self.reply, addr)


async def test_ground_station_says_what_it_saw_when_hello_is_not_answered(
    tmp_path: Path,
) -> None:
    key_path, key = make_key(tmp_path)
    loop = asyncio.get_running_loop()
    other = seal_handshake(key, Direction.DOWNLINK, encode(Challenge(new_nonce(), new_nonce())))
    answering, _ = await loop.create_datagram_endpoint(
        lambda: _OtherHellosAnswerer(other), local_addr=("127.0.0.1", 0)
    )
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        port = answering.get_extra_info("sockname")[1]
        r = await run_gs(
            "modules",
            "--relay",
            f"127.0.0.1:{port}",
            "--key",
            str(key_path),
            "--hello-timeout",
            "1",
        )
        assert r.rc == 3, r.err
        assert "did not answer HELLO within 1 s: it is answering other HELLOs" in r.err, r.err
        port = silent.getsockname()[1]
        r = await run_gs(
            "modules",
            "--relay",
            f"127.0.0.1:{port}",
            "--key",
            str(key_path),
            "--hello-timeout",
            "1",
        )
        assert r.rc == 3, r.err
        assert "did not answer HELLO within 1 s: nothing came back" in r.err, r.err
    finally:
        answering.close()
        silent.close()
