"""Protocol v2 sessions end to end: the real `groundstation`, `relay` and `quad-sim`
processes on loopback.

* A recording of an earlier session, replayed to new ground-station commands while the
  relay is stopped, verifies nothing: `errors`, `param get` and `reset` exit non-zero
  without the old output (with --relay and in dial mode).
* While one ground station flies, a second one is answered BUSY and says so in one
  line; nothing of it reaches serial, a datagram with a counter an hour ahead locks
  nobody out, and the second takes over as soon as the first is done.
* After a relay restart (it keeps no session on disk) the ground station joins again
  by itself.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import signal
import socket
from pathlib import Path
from typing import Any

import pytest

from groundstation.client import REJOIN_AFTER_S, LinkClient
from groundstation.simstack import SimStack, free_udp_port
from shared.envelope import Direction, new_nonce, read_key_file, seal, seal_handshake, session_key
from shared.messages import Hello, Setpoint, encode
from shared.models import HostPort
from tests.relay.helpers import Pty, RelayProc, make_key

from .helpers import run_gs, start_gs, write_table

Addr = tuple[Any, ...]

COMMANDS = [
    (["errors"], None),
    (["param", "get", "CONNECTION", "failsafe_power"], "0.3"),
    (["reset"], "controller reset: ok"),
]


class Recorder(asyncio.DatagramProtocol):
    """A UDP man in the middle: forwards both ways and records what the relay sends.

    With the relay stopped it turns into the replaying attacker: every datagram a
    ground station sends it is answered with the whole recording, and in dial mode it
    also plays the recording to the ground station's port twice a second, as the relay
    dialled in."""

    def __init__(self, relay: Addr, gs: Addr | None = None) -> None:
        self.relay = relay
        self.gs = gs
        self.down: list[bytes] = []
        self.replaying = False
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def play(self, to: Addr) -> None:
        assert self.transport is not None
        for d in self.down:
            self.transport.sendto(d, to)

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        assert self.transport is not None
        if self.replaying:
            self.play(addr)
        elif addr == self.relay:
            self.down.append(data)
            if self.gs is not None:
                self.transport.sendto(data, self.gs)
        else:
            self.gs = addr
            self.transport.sendto(data, self.relay)


async def _recorder(relay: Addr, gs: Addr | None = None) -> Recorder:
    loop = asyncio.get_running_loop()
    _, rec = await loop.create_datagram_endpoint(
        lambda: Recorder(relay, gs), local_addr=("127.0.0.1", 0)
    )
    return rec


@pytest.mark.parametrize("mode", ["relay", "dial"])
async def test_recorded_session_replayed_answers_nothing(mode: str, tmp_path: Path) -> None:
    gs_port = free_udp_port()
    relay_port = free_udp_port()
    relay_addr = ("127.0.0.1", relay_port)
    rec = await _recorder(relay_addr, ("127.0.0.1", gs_port) if mode == "dial" else None)
    extra = ["--peer", f"127.0.0.1:{rec.port}"] if mode == "dial" else []
    if mode == "relay":
        link = ["--relay", f"127.0.0.1:{rec.port}"]
    else:
        link = ["--listen", f"127.0.0.1:{gs_port}", "--listen-timeout", "5"]
    key_copy = tmp_path / "key"
    old: dict[str, str] = {}
    try:
        async with SimStack(extra_relay_args=extra) as stack:
            assert stack.key_path is not None and stack.relay is not None
            rec.relay = stack.relay.pair  # the relay's own socket is where it sends from
            key_copy.write_bytes(stack.key_path.read_bytes())
            key_copy.chmod(0o600)
            for args, want in COMMANDS:
                r = await run_gs(*args, *link, "--key", str(key_copy))
                assert r.rc == 0, r.err
                if want is not None:
                    assert want in r.out, r.out
                old[args[0]] = r.out
        assert len(rec.down) > 10
        # The relay and the simulator are gone; the attacker replays what it recorded.
        rec.replaying = True
        dialler: asyncio.Task[None] | None = None
        if mode == "dial":

            async def dial() -> None:
                while True:
                    rec.play(("127.0.0.1", gs_port))
                    await asyncio.sleep(0.5)  # paced like the relay's status

            dialler = asyncio.create_task(dial())
        try:
            for args, _ in COMMANDS:
                r = await run_gs(*args, *link, "--key", str(key_copy), "--hello-timeout", "1.5")
                assert r.rc != 0, (args, r.out, r.err)
                assert r.out == "" or r.out != old[args[0]]
                assert "controller reset: ok" not in r.out
                assert "did not answer HELLO" in r.err, r.err
                assert "Traceback" not in r.err
        finally:
            if dialler is not None:
                dialler.cancel()
    finally:
        assert rec.transport is not None
        rec.transport.close()


def _records(path: Path) -> list[dict[str, Any]]:
    """JSON lines of a file that may still be being written (a partial last line skipped)."""
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


async def test_second_ground_station_busy_while_first_flies_then_takes_over(
    tmp_path: Path,
) -> None:
    table_a = write_table(tmp_path / "a.csv", "30,0,0,0,3\n")
    table_b = write_table(tmp_path / "b.csv", "30,0,0,90,1\n")
    logs_a, logs_b = tmp_path / "logs-a", tmp_path / "logs-b"
    async with SimStack() as stack:
        assert stack.key_path is not None and stack.relay is not None
        assert stack.truth_log is not None
        link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
        a = await start_gs("fly", str(table_a), *link, "--log", str(logs_a), "--no-plot")
        try:
            async with asyncio.timeout(30):  # until A flies its table (another process's
                # file: there is no event to wait on, so it is polled)
                while not any(  # noqa: ASYNC110
                    r.get("type") == "setpoint" and r.get("power", 0) > 0.2
                    for p in logs_a.glob("*.jsonl")
                    for r in _records(p)
                ):
                    await asyncio.sleep(0.1)
            # A second ground station, same key: BUSY, one plain line, nothing flown.
            b = await run_gs("fly", str(table_b), *link, "--log", str(logs_b), "--no-plot")
            assert b.rc == 3, b.err
            lines = [ln for ln in b.err.strip().splitlines() if "another ground station" in ln]
            assert len(lines) == 1, b.err
            assert "controls the relay" in lines[0] and "Traceback" not in b.err
            assert not logs_b.exists() or not list(logs_b.glob("*.jsonl"))
            # Another session's datagrams with a counter an hour ahead: nobody locked out.
            key = read_key_file(stack.key_path)
            frame = encode(Setpoint(0.9, 0.0, 0.0, 90.0, 1), 1)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                to = stack.relay.pair
                s.sendto(seal_handshake(key, Direction.UPLINK, encode(Hello(new_nonce()))), to)
                for k in (key, session_key(key, new_nonce(), new_nonce())):
                    s.sendto(seal(k, Direction.UPLINK, frame, 3_600_000_000 + 10**12), to)
            _, err = await asyncio.wait_for(a.communicate(), 60)
        finally:
            if a.returncode is None:
                a.kill()
                await a.wait()
        assert a.returncode == 0, err.decode()
        (log_a,) = logs_a.glob("*-a.jsonl")
        recs = _records(log_a)
        assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed"
        statuses = [r for r in recs if r["type"] == "relay_status"]
        times = [r["t"] for r in statuses]
        assert max(y - x for x, y in itertools.pairwise(times)) < 1.2  # kept its status
        assert all(r["failsafe_count"] == 0 for r in statuses)
        assert {"attitude", "motors"} <= {r["type"] for r in recs}  # kept its replies
        # Nothing of B (heading 90) ever reached the controller: no interleaving.
        truth = _records(stack.truth_log)
        assert truth and all(abs(r["setpoint"][3]) < 1e-6 for r in truth)
        # A is done: B takes over at once (its BUSY retries cover A's link_timeout).
        r = await run_gs("errors", *link)
        assert r.rc == 0, r.err


async def test_client_joins_again_after_a_relay_restart(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The relay forgets its session when it restarts (no state on disk); the ground
    station notices the silence and joins again by itself, so a pilot gets the link back."""
    key_path, key = make_key(tmp_path)
    pty = Pty(tmp_path / "fc")
    port = free_udp_port()
    args = ["--serial", str(tmp_path / "fc"), "--listen", f"127.0.0.1:{port}"]
    args += ["--key", str(key_path)]
    relay = await RelayProc.start(tmp_path, *args)
    try:
        await relay.notify.wait_status("serial=up")
        async with LinkClient(HostPort(host="127.0.0.1", port=port), key) as client:
            await client.check_link(5.0)
            client.keep_session()  # as every command does (groundstation.session.open_link)
            client.send_setpoint(Setpoint(0.0))
            await pty.wait_frames(1)
            await relay.stop(signal.SIGKILL)
            relay = await RelayProc.start(tmp_path, *args, log_name="relay2.log")
            await relay.notify.wait_status("serial=up")
            client.send_setpoint(Setpoint(0.0))  # no session on the relay: dropped
            async with asyncio.timeout(10):
                while client.rejoins == 0:
                    await client.wait_status(1.0)
            assert client.sessions == 2 and client.session is not None
            (line,) = [r.getMessage() for r in caplog.records if "joined the relay" in r.msg]
            quiet = float(line.split(" for ")[1].split(" s:")[0])  # the real silence
            assert REJOIN_AFTER_S <= quiet < REJOIN_AFTER_S + 3.0, line
            client.send_setpoint(Setpoint(0.0, 0.0, 0.0, 45.0))
            await pty.wait_frames(2)
            assert Setpoint.decode_args(pty.frames[-1][1].args).angle_z == 45.0
            assert "no_session" in relay.log()
    finally:
        await relay.stop()
        pty.close()
