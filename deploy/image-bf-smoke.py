"""Betaflight smoke test that runs INSIDE the relay image (deploy/image-test.sh).

Standard library plus the image's own ``shared`` package, as the image's non-root user,
against Betaflight 4.6 SITL running on the host (``buildah run`` shares the host's
loopback; image-test.sh starts ``quad-sim --fc betaflight``, which flies the SITL's plant):

1. ``relay fc-setup`` configures the SITL (exit 0, Betaflight named);
2. ``relay doctor --fc betaflight`` passes (exit 0: fc-setup's settings are in place);
3. ``relay --fc betaflight``: a v2 session, an ARM at zero power until Betaflight reports
   ARMED, a few setpoints whose throttle reaches Betaflight as MSP_SET_RAW_RC (seen on a
   tap between the relay and the SITL, acknowledged by Betaflight), a disarm that
   Betaflight reports (DISARMED), then SIGTERM (clean exit 0).

Usage: python3 image-bf-smoke.py [HOST:PORT of the SITL's MSP port, default 127.0.0.1:5761]
"""

# ruff: noqa: T201
from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import struct
import sys
import tempfile
import urllib.request
from pathlib import Path
from typing import NoReturn

from shared.envelope import (
    Direction,
    Session,
    new_nonce,
    open_datagram,
    seal_handshake,
    write_key_file,
)
from shared.ids import CheckerEvent, SetpointFlag
from shared.messages import (
    Challenge,
    Hello,
    Join,
    JoinResponse,
    ListChecker,
    ListCheckerResponse,
    Setpoint,
    decode,
    encode,
)
from shared.msp import MspDecoder, MspDirection

TIMEOUT_S = 20.0
"""Generous: Betaflight's boot grace (5 s) and a loaded CI machine."""
MSP_SET_RAW_RC = 200
THROTTLE_CHANNEL = 2
"""AETR: roll, pitch, throttle, yaw, AUX1 = ARM, ..."""
POWERS = (0.04, 0.08, 0.12)
"""Armed setpoints below the SITL airframe's hover: the vehicle stays on the ground."""
SETPOINT_PERIOD_S = 0.05


def fail(msg: str) -> NoReturn:
    print(f"image Betaflight smoke test: FAILED: {msg}", file=sys.stderr)
    raise SystemExit(1)


def say(msg: str) -> None:
    print(f"image Betaflight smoke test: {msg}", flush=True)


class Tap:
    """TCP between the relay and the SITL; records the MSP_SET_RAW_RC the relay sends
    (throttle values) and how many of them Betaflight acknowledged."""

    def __init__(self, host: str, port: int) -> None:
        self.target = (host, port)
        self.throttles: list[int] = []
        self.acks = 0
        self.server: asyncio.Server | None = None
        self.tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> str:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return f"socket://127.0.0.1:{self.server.sockets[0].getsockname()[1]}"

    async def _client(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.wait_for(asyncio.open_connection(*self.target), 5)
        except (OSError, TimeoutError):
            w.close()
            return
        for a, b, up in ((r, uw, True), (ur, w, False)):
            t = asyncio.create_task(self._pipe(a, b, up))
            self.tasks.add(t)
            t.add_done_callback(self.tasks.discard)

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, up: bool) -> None:
        decoder = MspDecoder()
        with contextlib.suppress(OSError, asyncio.CancelledError):
            while data := await r.read(4096):
                w.write(data)
                for f in decoder.feed(data):
                    if f.cmd != MSP_SET_RAW_RC:
                        continue
                    if up and len(f.payload) >= 2 * (THROTTLE_CHANNEL + 1):
                        self.throttles.append(
                            struct.unpack_from("<H", f.payload, 2 * THROTTLE_CHANNEL)[0]
                        )
                    elif not up and f.direction == MspDirection.FROM_FC:
                        self.acks += 1
                await w.drain()
        w.close()

    async def close(self) -> None:
        for t in list(self.tasks):
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        if self.server is not None:
            self.server.close()


async def run(*args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), TIMEOUT_S * 2)
    except TimeoutError:
        proc.kill()
        out, _ = await proc.communicate()
    text = out.decode(errors="replace")
    for line in text.splitlines():
        print(f"  {args[1]}| {line}", file=sys.stderr)
    assert proc.returncode is not None
    return proc.returncode, text


class Relay:
    def __init__(self, proc: asyncio.subprocess.Process) -> None:
        self.proc = proc
        self.lines: list[str] = []

    async def wait(self, needle: str) -> str:
        assert self.proc.stderr is not None
        async with asyncio.timeout(TIMEOUT_S):
            while True:
                raw = await self.proc.stderr.readline()
                if not raw:
                    fail(f"the relay exited before {needle!r}")
                line = raw.decode(errors="replace").rstrip()
                print(f"  relay| {line}", file=sys.stderr)
                if needle in line:
                    return line

    async def drain(self) -> None:
        assert self.proc.stderr is not None
        with contextlib.suppress(asyncio.CancelledError):
            while raw := await self.proc.stderr.readline():
                print(f"  relay| {raw.decode(errors='replace').rstrip()}", file=sys.stderr)


def health(http: str) -> dict[str, object]:
    with urllib.request.urlopen(f"http://{http}/healthz", timeout=2) as r:
        body: dict[str, object] = json.loads(r.read())
        return body


async def wait_health(http: str, key: str, want: object, what: str) -> dict[str, object]:
    h: dict[str, object] = {}
    async with asyncio.timeout(TIMEOUT_S):
        while True:
            with contextlib.suppress(OSError, ValueError):
                h = await asyncio.to_thread(health, http)
                if h.get(key) == want:
                    return h
            await asyncio.sleep(0.2)
    fail(f"{what}: {h}")


class Ground:
    """The ground station's side of a v2 session, on a UDP socket (non-blocking, asyncio)."""

    def __init__(self, key: bytes, relay: tuple[str, int]) -> None:
        self.key = key
        self.relay = relay
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.connect(relay)
        self.session: Session | None = None
        self.seq = 0

    async def recv(self) -> bytes:
        loop = asyncio.get_running_loop()
        return await asyncio.wait_for(loop.sock_recv(self.sock, 2048), TIMEOUT_S)

    async def join(self) -> None:
        nonce_g = new_nonce()
        self.sock.send(seal_handshake(self.key, Direction.UPLINK, encode(Hello(nonce_g))))
        challenge = decode(open_datagram(self.key, Direction.DOWNLINK, await self.recv())[0])
        if not isinstance(challenge, Challenge) or challenge.nonce_g != nonce_g:
            fail(f"unexpected answer to HELLO: {challenge}")
        join = Join(nonce_g, challenge.nonce_r)
        self.sock.send(seal_handshake(self.key, Direction.UPLINK, encode(join)))
        answer = decode(open_datagram(self.key, Direction.DOWNLINK, await self.recv())[0])
        if not isinstance(answer, JoinResponse) or answer.busy:
            fail(f"unexpected answer to JOIN: {answer}")
        self.session = Session(self.key, nonce_g, challenge.nonce_r, Direction.DOWNLINK)

    def send(self, msg: Setpoint | ListChecker) -> int:
        assert self.session is not None
        self.seq = (self.seq + 1) & 0xFFFF
        self.sock.send(self.session.seal(encode(msg, self.seq)))
        return self.seq

    async def checker_codes(self) -> set[int]:
        """LIST_CHECKER's codes (RELAY_STATUS and late answers in between are skipped)."""
        assert self.session is not None
        for _ in range(3):
            self.send(ListChecker())
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(2.0):
                    while True:
                        opened = self.session.receive(await self.recv())
                        if opened is None:
                            continue
                        with contextlib.suppress(ValueError):
                            msg = decode(opened)
                            if isinstance(msg, ListCheckerResponse):
                                return {e.code for e in msg.entries}
        fail("no answer to LIST_CHECKER")


async def stream(ground: Ground, current: list[Setpoint]) -> None:
    """The ground station's setpoint stream: the latest of ``current``, 20 times a second."""
    while True:
        ground.send(current[0])
        await asyncio.sleep(SETPOINT_PERIOD_S)


async def main_async(sitl: str) -> None:
    host, _, port = sitl.rpartition(":")
    work = Path(tempfile.mkdtemp(prefix="quadlink-bf-smoke-"))
    key = write_key_file(work / "relay.key")
    tap = Tap(host, int(port))
    url = await tap.start()
    rc, out = await run("relay", "fc-setup", "--serial", url)
    if rc != 0 or "controller: Betaflight 4.6" not in out:
        fail(f"relay fc-setup exit {rc}")
    say("relay fc-setup configured Betaflight")
    doctor = (
        "relay",
        "doctor",
        "--fc",
        "betaflight",
        "--serial",
        url,
        "--key",
        str(work / "relay.key"),
        "--listen",
        "127.0.0.1:0",
    )
    rc, out = await run(*doctor)
    if rc != 0:
        fail(f"relay doctor exit {rc} after fc-setup")
    say("relay doctor passed")
    proc = await asyncio.create_subprocess_exec(
        "relay",
        "--fc",
        "betaflight",
        "--serial",
        url,
        "--listen",
        "127.0.0.1:0",
        "--key",
        str(work / "relay.key"),
        "--http",
        "127.0.0.1:0",
        stderr=asyncio.subprocess.PIPE,
    )
    relay = Relay(proc)
    try:
        http = (await relay.wait("http on ")).split("http on ")[1].split()[0]
        port_ = int((await relay.wait("listening on")).rsplit(":", 1)[1])
        drain = asyncio.create_task(relay.drain())
        await wait_health(http, "arming_disabled", [], "Betaflight never became armable")
        ground = Ground(key, ("127.0.0.1", port_))
        await ground.join()
        say("session joined")
        current = [Setpoint(0.0, 0.0, 0.0, 0.0, 0)]
        sender = asyncio.create_task(stream(ground, current))
        await asyncio.sleep(0.5)
        current[0] = Setpoint(0.0, 0.0, 0.0, 0.0, int(SetpointFlag.ARM))
        await wait_health(http, "fc_armed", True, "Betaflight never armed")
        say("armed (Betaflight reports ARM)")
        for p in POWERS:
            current[0] = Setpoint(p, 0.0, 0.0, 0.0, int(SetpointFlag.ARM))
            await asyncio.sleep(0.4)
        seen = set(tap.throttles)
        for p in POWERS:
            if round(1000 + 1000 * p) not in seen:
                fail(f"throttle {1000 + 1000 * p:.0f} us (power {p}) never reached Betaflight")
        acks = tap.acks
        if acks < 10:
            fail(f"Betaflight acknowledged only {acks} MSP_SET_RAW_RC")
        say(f"setpoints reached Betaflight as RC ({len(tap.throttles)} frames, {acks} acked)")
        current[0] = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
        await wait_health(http, "fc_armed", False, "Betaflight never disarmed")
        codes = await ground.checker_codes()
        if not {int(CheckerEvent.ARMED), int(CheckerEvent.DISARMED)} <= codes:
            fail(f"LIST_CHECKER lacks ARMED / DISARMED: {sorted(codes)}")
        say("disarmed (Betaflight reports it; LIST_CHECKER has ARMED and DISARMED)")
        sender.cancel()
        await asyncio.gather(sender, return_exceptions=True)
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), 5)
        drain.cancel()
        await asyncio.gather(drain, return_exceptions=True)
        if rc != 0:
            fail(f"SIGTERM: exit {rc}")
        say("ok")
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        await tap.close()


def main() -> None:
    asyncio.run(main_async(sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:5761"))


if __name__ == "__main__":
    main()
