"""Dial mode: the ground station listens (``--listen``) for a relay started with ``--peer``.

End to end with the real ``relay`` (``--peer``) and the real ``quad-sim`` behind it; the
pairing rules (only an authenticated RELAY_STATUS pairs, NAT rebinding is followed,
forged datagrams never move the address) on the client itself with real loopback sockets.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from groundstation.client import LinkClient
from groundstation.simstack import SimStack, free_udp_port
from shared.envelope import (
    Direction,
    Opener,
    Session,
    new_nonce,
    read_key_file,
    seal_handshake,
    write_key_file,
)
from shared.ids import Cmd, RelayState
from shared.messages import (
    Ack,
    Challenge,
    Hello,
    Join,
    JoinResponse,
    RelayStatus,
    Setpoint,
    decode,
    encode,
)
from shared.models import HostPort

from .helpers import run_gs, start_gs, write_table


@pytest.fixture
async def dialling() -> AsyncIterator[tuple[SimStack, int]]:
    """quad-sim + a real relay in dial mode, its peer a free loopback port (nobody there yet)."""
    port = free_udp_port()
    async with SimStack(extra_relay_args=["--peer", f"127.0.0.1:{port}"]) as stack:
        yield stack, port


async def test_listen_pairs_with_the_real_relay_admin_and_flight(
    dialling: tuple[SimStack, int], tmp_path: Path
) -> None:
    stack, port = dialling
    link = ["--listen", f"127.0.0.1:{port}", "--key", str(stack.key_path), "--listen-timeout", "10"]
    r = await run_gs("modules", *link, "--json")
    assert r.rc == 0, r.err
    assert any(m["name"].upper() == "CONNECTION" for m in json.loads(r.out))
    assert f"relay dialled in from {stack.relay}" in r.err

    r = await run_gs("param", "list", "CONNECTION", *link, "--json")
    assert r.rc == 0, r.err
    assert {"failsafe_power", "failsafe_duration"} <= {p["name"] for p in json.loads(r.out)}

    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    logs = tmp_path / "logs"
    assert stack.key_path is not None
    flood = asyncio.create_task(_forge(port, read_key_file(stack.key_path)))
    try:  # forged datagrams all through the flight
        r = await run_gs("fly", str(table), *link, "--log", str(logs), "--no-plot")
    finally:
        flood.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await flood
    assert r.rc == 0, r.err
    assert "relay address changed" not in r.err
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert recs[0]["relay"] == str(stack.relay)
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"
    assert len([r for r in recs if r["type"] == "setpoint"]) == 20 + 5
    assert "LINKED" in {r["state"] for r in recs if r["type"] == "relay_status"}
    assert {"attitude", "motors"} <= {r["type"] for r in recs}
    assert "relay_moved" not in {r.get("name") for r in recs}
    assert [r for r in recs if r["type"] == "link"][-1]["unauthenticated"] > 20  # all counted


async def _forge(port: int, key: bytes) -> None:
    """Garbage, another key's and reflected (UPLINK) RELAY_STATUS to ``port``, every 20 ms."""
    other = bytes(range(32))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        while True:
            for d in (b"\x57\xc9\xb7\xa5" * 20, _status(other), _status(key, Direction.UPLINK)):
                s.sendto(d, ("127.0.0.1", port))
            await asyncio.sleep(0.02)  # a paced stream, not a synchronisation


def _status(key: bytes, direction: Direction = Direction.DOWNLINK) -> bytes:
    """A pre-session RELAY_STATUS (dial mode's hint): sealed with K, counter 0."""
    return seal_handshake(key, direction, encode(RelayStatus(RelayState.WAITING, True), 1))


async def test_forged_datagrams_do_not_pair_and_it_times_out(tmp_path: Path) -> None:
    key = tmp_path / "key"
    write_key_file(key)
    other = tmp_path / "other"
    write_key_file(other)
    port = free_udp_port()
    proc = await start_gs(
        "modules", "--listen", f"127.0.0.1:{port}", "--key", str(key), "--listen-timeout", "2"
    )
    assert proc.stderr is not None
    async with asyncio.timeout(20):  # bound once this line is printed
        assert b"waiting on" in await proc.stderr.readline()
    good = _status(read_key_file(key))
    forged = [
        b"\x00" * 60,  # garbage
        good[:-1],  # truncated
        good[:-16] + bytes(16),  # bad tag
        _status(read_key_file(other)),  # another key
        _status(read_key_file(key), Direction.UPLINK),  # reflected: the wrong direction
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in forged:
            s.sendto(d, ("127.0.0.1", port))
        out, err = await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 3, err
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "no relay dialled in" in lines[0]
    assert "5 datagram(s) dropped (5 not authenticated)" in lines[0]
    assert out == b""


async def test_times_out_when_no_relay_dials(tmp_path: Path) -> None:
    key = tmp_path / "key"
    write_key_file(key)
    table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
    port = free_udp_port()
    r = await run_gs(
        "fly", str(table), "--listen", f"127.0.0.1:{port}", "--key", str(key),
        "--listen-timeout", "0.5", "--log", str(tmp_path / "logs"),
    )  # fmt: skip
    assert r.rc == 3, r.err
    assert "nothing arrived" in r.err and "not arming" in r.err
    assert not (tmp_path / "logs").exists()


@pytest.mark.parametrize(
    "args",
    [
        ["--listen", "127.0.0.1:1", "--relay", "127.0.0.1:2", "--key", "K"],
        ["--listen", "127.0.0.1:1", "--sim"],
        ["--listen", "127.0.0.1:1"],
    ],
)
async def test_listen_usage_errors(args: list[str]) -> None:
    r = await run_gs("modules", *args)
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1, r.err


# ------------------------------------------------------------------ the client's rules


class _Sock:
    """A plain loopback UDP socket standing in for one NAT binding of the relay."""

    def __init__(self) -> None:
        self.s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.s.bind(("127.0.0.1", 0))
        self.s.setblocking(False)
        self.addr = HostPort(host="127.0.0.1", port=self.s.getsockname()[1])

    def send(self, data: bytes, to: HostPort) -> None:
        self.s.sendto(data, to.pair)

    async def recv(self, timeout_s: float = 5.0) -> bytes:
        loop = asyncio.get_running_loop()
        data, _ = await asyncio.wait_for(loop.sock_recvfrom(self.s, 1024), timeout_s)
        return data

    def pending(self) -> bool:
        try:
            self.s.recv(1024, socket.MSG_PEEK)
        except BlockingIOError:
            return False
        return True


async def _answer_handshake(sock: _Sock, key: bytes, to: HostPort) -> Session:
    """Play the relay's side of one handshake on ``sock``: the session it starts."""
    k_up = Opener(key, Direction.UPLINK)
    hello = decode(k_up.open(await sock.recv())[0])
    assert isinstance(hello, Hello)
    nonce_r = new_nonce()
    sock.send(
        seal_handshake(key, Direction.DOWNLINK, encode(Challenge(hello.nonce_g, nonce_r))), to
    )
    join = decode(k_up.open(await sock.recv())[0])
    assert join == Join(hello.nonce_g, nonce_r)
    sock.send(
        seal_handshake(key, Direction.DOWNLINK, encode(JoinResponse(hello.nonce_g, nonce_r))), to
    )
    return Session(key, hello.nonce_g, nonce_r, Direction.UPLINK)


async def test_client_pairs_on_status_only_and_follows_rebinding() -> None:
    key = bytes(range(32))
    a, b, c = _Sock(), _Sock(), _Sock()
    moves: list[tuple[HostPort, HostPort]] = []
    async with LinkClient.listening(HostPort(host="127.0.0.1", port=0), key) as client:
        client.on_relay_moved = lambda old, new: moves.append((old, new))
        here = client.local
        assert here is not None and client.relay is None
        # authenticated with K, but not a RELAY_STATUS: does not pair
        c.send(seal_handshake(key, Direction.DOWNLINK, encode(Ack(Cmd.RESET), 3)), here)
        first = _status(key)
        a.send(first, here)  # loopback keeps the order: the Ack is handled first
        assert await client.wait_for_relay(5) == a.addr
        assert client.rejects["unexpected_handshake"] == 1
        assert client.status is None  # the hint is never live state
        joining = asyncio.create_task(client.join(5))
        session = await _answer_handshake(a, key, here)  # the handshake goes to A
        await joining
        assert client.session is not None and client.session.key == session.key
        # unauthenticated or replayed datagrams from elsewhere never move it
        c.send(b"junk" * 20, here)
        c.send(first, here)  # a captured hint, replayed from another address
        c.send(_status(bytes(32)), here)
        c.send(session.seal(encode(RelayStatus(RelayState.LANDED, True), 1))[:-1], here)
        a.send(session.seal(encode(RelayStatus(RelayState.WAITING, True), 2)), here)
        assert await client.wait_status(5) is not None  # handled after the four above
        assert client.rejects["envelope"] == 3 and client.rejects["hint"] == 1
        assert client.relay == a.addr and moves == []
        # the carrier's NAT rebinds: a fresh datagram of the session from B
        b.send(session.seal(encode(RelayStatus(RelayState.LINKED, True), 3)), here)
        assert await client.wait_status(5) is not None
        assert client.relay == b.addr
        assert moves == [(a.addr, b.addr)] and client.relay_moves == 1
        client.send_setpoint(Setpoint(0.0))
        assert session.receive(await b.recv()) is not None  # sent to B, sealed with S
        assert not a.pending() and not c.pending()
    for s in (a, b, c):
        s.s.close()
