"""Real parts for the relay tests: the `relay` console script as a subprocess, a pty
for the serial side, a UDP ground station, and a NOTIFY_SOCKET the test owns."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import sys
import time
import tty
import uuid
from pathlib import Path

from shared.envelope import (
    HANDSHAKE_COUNTER,
    Direction,
    Session,
    datagram_counter,
    open_datagram,
    seal,
    seal_handshake,
    write_key_file,
)
from shared.frame import Frame, decode_frame
from shared.handshake import ClientHandshake, Joined, Reply, Step
from shared.ids import PROTOCOL_V2
from shared.messages import (
    Challenge,
    JoinResponse,
    Message,
    RelayStatus,
    encode,
    from_frame,
)
from shared.stream import StreamDecoder

BIN = Path(sys.executable).parent
RELAY = str(BIN / "relay")
QUAD_SIM = str(BIN / "quad-sim")
TIMEOUT_S = 10.0


def make_key(tmp: Path) -> tuple[Path, bytes]:
    path = tmp / "relay.key"
    return path, write_key_file(path)


class Notify:
    """A NOTIFY_SOCKET in the abstract namespace; collects sd_notify messages."""

    def __init__(self) -> None:
        self.name = f"@quadlink-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.setblocking(False)
        self.messages: list[dict[str, str]] = []
        self._cond = asyncio.Condition()
        self._task = asyncio.create_task(self._read())

    async def _read(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(self.sock, 4096)
            msg = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
            async with self._cond:
                self.messages.append(msg)
                self._cond.notify_all()

    async def wait_for(self, key: str, within: float = TIMEOUT_S) -> dict[str, str]:
        async with asyncio.timeout(within), self._cond:
            while True:
                for m in self.messages:
                    if key in m:
                        return m
                await self._cond.wait()

    async def wait_status(self, text: str, since: int = 0, within: float = TIMEOUT_S) -> None:
        """Wait for a STATUS=... line containing ``text`` among messages[since:]."""
        async with asyncio.timeout(within), self._cond:
            while not any(text in m.get("STATUS", "") for m in self.messages[since:]):
                await self._cond.wait()

    def count(self, key: str) -> int:
        return sum(1 for m in self.messages if key in m)

    async def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self.sock.close()


class RelayProc:
    """The real `relay` console script, started with a NOTIFY_SOCKET we own."""

    def __init__(self, proc: asyncio.subprocess.Process, notify: Notify, log: Path) -> None:
        self.proc = proc
        self.notify = notify
        self.log_path = log
        self.listen: tuple[str, int] = ("", 0)
        self.http = ""

    @classmethod
    async def start(
        cls,
        tmp: Path,
        *args: str,
        env: dict[str, str] | None = None,
        wait_ready: bool = True,
        log_name: str = "relay.log",
    ) -> RelayProc:
        notify = Notify()
        full_env = {k: v for k, v in os.environ.items() if not k.startswith("QUADLINK_RELAY_")}
        full_env.update(env or {})
        full_env["NOTIFY_SOCKET"] = notify.name
        log = tmp / log_name
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            proc = await asyncio.create_subprocess_exec(
                RELAY, *args, stdout=fd, stderr=fd, env=full_env
            )
        finally:
            os.close(fd)
        self = cls(proc, notify, log)
        if wait_ready:
            await self.ready()
        return self

    async def ready(self) -> dict[str, str]:
        wait = asyncio.create_task(self.notify.wait_for("READY"))
        died = asyncio.create_task(self.proc.wait())
        done, _ = await asyncio.wait({wait, died}, timeout=TIMEOUT_S, return_when="FIRST_COMPLETED")
        if wait not in done:
            wait.cancel()
            raise AssertionError(f"relay not ready: {self.log()}")
        died.cancel()
        msg = wait.result()
        host, _, port = msg["QUADLINK_LISTEN"].rpartition(":")
        self.listen = (host, int(port))
        self.http = msg.get("QUADLINK_HTTP", "")
        return msg

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    async def stop(self, sig: int = signal.SIGTERM, within: float = 5.0) -> int:
        if self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                await asyncio.wait_for(self.proc.wait(), within)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()
        await self.notify.close()
        assert self.proc.returncode is not None
        return self.proc.returncode


class Pty:
    """A pseudo-terminal whose slave path a symlink points at; the test holds the master."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.raw = bytearray()
        self.frames: list[tuple[float, Frame]] = []
        self._decoder = StreamDecoder()
        self._event = asyncio.Event()
        self.master = -1
        self.slave = -1
        self.open()

    def open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        tmp.replace(self.link)
        asyncio.get_running_loop().add_reader(self.master, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except OSError:
            data = b""
        if not data:
            asyncio.get_running_loop().remove_reader(self.master)
            return
        now = time.monotonic()
        self.raw += data
        for f in self._decoder.feed(data):
            self.frames.append((now, f))
        self._event.set()

    def close(self) -> None:
        if self.master >= 0:
            asyncio.get_running_loop().remove_reader(self.master)
            os.close(self.master)
            os.close(self.slave)
            self.master = self.slave = -1
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    async def wait_frames(self, n: int, within: float = TIMEOUT_S) -> list[tuple[float, Frame]]:
        async with asyncio.timeout(within):
            while len(self.frames) < n:
                self._event.clear()
                await self._event.wait()
        return self.frames

    async def wait_bytes(self, n: int, within: float = TIMEOUT_S) -> bytes:
        async with asyncio.timeout(within):
            while len(self.raw) < n:
                self._event.clear()
                await self._event.wait()
        return bytes(self.raw)

    def messages(self) -> list[Message]:
        return [from_frame(f) for _, f in self.frames]


class _GroundProto(asyncio.DatagramProtocol):
    def __init__(self, ground: Ground) -> None:
        self.ground = ground

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.ground._on(data)


class Ground:
    """A UDP ground station on loopback that seals uplink and opens downlink datagrams.

    :meth:`join` runs the handshake (``version`` 2 by default: these rigs are the proof
    that a v2 ground station sees v2; ``version=3`` for v3 sessions); after it every
    datagram is sealed with the session key both ways. Downlink datagrams with counter 0
    are opened with K.
    """

    def __init__(self, key: bytes | None, version: int = PROTOCOL_V2) -> None:
        self.key = key
        self.version = version
        """The protocol version this ground station asks for (2: no version byte)."""
        self.hs = ClientHandshake(key or bytes(32), version=version)
        self._join_datagram: bytes | None = None
        self.session: Session | None = None
        self.joins: list[JoinResponse] = []
        self._last_counter = 0
        self.received: list[tuple[float, bytes]] = []
        self.down_counters: list[int] = []
        self.down: list[tuple[float, Frame]] = []
        self.bad = 0
        self._event = asyncio.Event()
        self.transport: asyncio.DatagramTransport | None = None
        self.addr: tuple[str, int] = ("", 0)
        self.relay: tuple[str, int] | None = None

    @classmethod
    async def open(
        cls,
        key: bytes | None,
        relay: tuple[str, int] | None = None,
        port: int = 0,
        version: int = PROTOCOL_V2,
    ) -> Ground:
        self = cls(key, version)
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _GroundProto(self), local_addr=("127.0.0.1", port)
        )
        self.transport = transport
        self.addr = transport.get_extra_info("sockname")
        self.relay = relay
        return self

    def _on(self, data: bytes) -> None:
        now = time.monotonic()
        self.received.append((now, data))
        try:
            frame = self.open_down(data)
        except ValueError:
            self.bad += 1
        else:
            self.down.append((now, frame))
            self.down_counters.append(self._last_counter)
        self._event.set()

    def sealed(self, frame: bytes, counter: int | None = None) -> bytes:
        """Sealed with the session key (the session's next counter unless given)."""
        assert self.session is not None, "join() first"
        if counter is None:
            return self.session.seal(frame)
        return seal(self.session.key, Direction.UPLINK, frame, counter)

    def handshake(self, msg: Message, seq: int = 0) -> bytes:
        """Send ``msg`` sealed with K and counter 0; returns the datagram."""
        assert self.key is not None
        data = seal_handshake(self.key, Direction.UPLINK, encode(msg, seq))
        self.send_raw(data)
        return data

    async def challenge(self, within: float = TIMEOUT_S) -> Challenge:
        """HELLO with a fresh nonce_g (and our version byte unless v2); the relay's
        CHALLENGE for it. The handshake's rules are the client's own
        (:class:`shared.handshake.ClientHandshake`)."""
        hs = self.hs
        n = len(self.frames())
        self.send_raw(hs.hello(time.monotonic()))
        ch: list[Challenge] = []

        def seen() -> bool:
            for _, f in self.frames()[n:]:
                msg = from_frame(f)
                if ch or not isinstance(msg, Challenge):
                    continue
                step = hs.answer(msg, time.monotonic())
                if isinstance(step, Reply):
                    ch.append(msg)
                    self._join_datagram = step.datagram
            return bool(ch)

        await self.wait(seen, within)
        return ch[0]

    async def join(self, within: float = TIMEOUT_S, status: bool = True) -> bool:
        """The whole handshake; True when the relay answered OK (the session starts),
        False for BUSY. With ``status``, also waits for the session's first status."""
        ch = await self.challenge(within)
        n = len(self.frames())
        assert self._join_datagram is not None
        self.send_raw(self._join_datagram)
        step: list[Step] = []

        def answer() -> bool:
            for _, f in self.frames()[n:]:
                msg = from_frame(f)
                if isinstance(msg, JoinResponse) and msg.nonce_g == ch.nonce_g and not step:
                    got = self.hs.answer(msg, time.monotonic())
                    if got is not None:
                        self.joins.append(msg)
                        step.append(got)
            return bool(step)

        await self.wait(answer, within)
        if not isinstance(step[0], Joined):
            return False
        self.session = step[0].session
        if status:
            n = len(self.session_statuses())
            await self.wait(lambda: len(self.session_statuses()) > n, within)
        return True

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None and self.relay is not None
        self.transport.sendto(data, self.relay)

    def send(self, msg: Message | bytes, seq: int = 0) -> bytes:
        """Seal (in the session) and send; returns the frame bytes."""
        frame = msg if isinstance(msg, bytes) else encode(msg, seq)
        self.send_raw(frame if self.key is None else self.sealed(frame))
        return frame

    def open_down(self, data: bytes) -> Frame:
        """Counter 0: sealed with K (handshake, dial-mode hint); else with the session key."""
        if self.key is None:
            return decode_frame(data)
        if datagram_counter(data) == HANDSHAKE_COUNTER:
            frame, counter = open_datagram(self.key, Direction.DOWNLINK, data)
        elif self.session is not None:
            frame = self.session.receive(data) or b""
            counter = self.session.freshness.high
            if not frame:
                raise ValueError("not of this session")
        else:
            raise ValueError("no session")
        f = decode_frame(frame)
        self._last_counter = counter
        return f

    def frames(self) -> list[tuple[float, Frame]]:
        return list(self.down)

    def statuses(self) -> list[tuple[float, RelayStatus]]:
        out = []
        for t, f in self.frames():
            m = from_frame(f)
            if isinstance(m, RelayStatus):
                out.append((t, m))
        return out

    def session_statuses(self) -> list[RelayStatus]:
        """RELAY_STATUS sealed with the session key (not the dial-mode hints)."""
        out = []
        for c, (_, f) in zip(self.down_counters, self.down, strict=True):
            m = from_frame(f)
            if c != HANDSHAKE_COUNTER and isinstance(m, RelayStatus):
                out.append(m)
        return out

    async def wait(self, pred: object, within: float = TIMEOUT_S) -> None:
        """Wait until ``pred()`` is true, re-checking on every datagram."""
        assert callable(pred)
        async with asyncio.timeout(within):
            while not pred():
                self._event.clear()
                await self._event.wait()

    async def next_status(self, within: float = TIMEOUT_S) -> RelayStatus:
        n = len(self.statuses())
        await self.wait(lambda: len(self.statuses()) > n, within)
        return self.statuses()[-1][1]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


async def http_get(hostport: str, path: str) -> tuple[int, str]:
    """A tiny HTTP/1.0 GET over a real socket (no client library needed)."""
    host, _, port = hostport.rpartition(":")
    async with asyncio.timeout(5):
        reader, writer = await asyncio.open_connection(host, int(port))
        writer.write(f"GET {path} HTTP/1.0\r\nHost: {host}\r\n\r\n".encode())
        await writer.drain()
        data = await reader.read()
        writer.close()
    head, _, body = data.decode().partition("\r\n\r\n")
    return int(head.split()[1]), body
