"""Forwarding smoke test that runs INSIDE the relay image (deploy/image-test.sh).

Standard library plus the image's own ``shared`` package: starts the image's
``relay`` on a pty, sends a sealed SETPOINT and a HELLO over loopback UDP,
checks the bytes on the serial side and the sealed RELAY_STATUS, runs the
image's health-check command while the serial link is up (exit 0) and after
it vanished (exit 1), then SIGTERM (clean exit 0 within a second).

For a foreign-architecture image tried from the host (deploy/image-foreign.sh):
``QUADLINK_SMOKE_PYTHON`` is the command that runs the image's Python (e.g.
``qemu-aarch64-static -L ROOT ROOT/usr/bin/python3.11``): the relay and its health check
then run as ``$QUADLINK_SMOKE_PYTHON -m relay.cli`` / ``-m relay.healthcheck``, and
``QUADLINK_SMOKE_TIMEOUT_S`` scales every wait (emulation is slow) and the SIGTERM bound.
"""

# ruff: noqa: T201
from __future__ import annotations

import os
import select
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tty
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
from shared.messages import (
    Challenge,
    Hello,
    Join,
    JoinResponse,
    RelayStatus,
    Setpoint,
    decode,
    encode,
)

TIMEOUT_S = float(os.environ.get("QUADLINK_SMOKE_TIMEOUT_S", "10"))
SIGTERM_WITHIN_S = TIMEOUT_S / 10
PYTHON = shlex.split(os.environ.get("QUADLINK_SMOKE_PYTHON", ""))
"""The image's Python as a command; empty: this one (inside the image)."""
RELAY = [*PYTHON, "-m", "relay.cli"] if PYTHON else ["relay"]


def fail(msg: str) -> NoReturn:
    print(f"image smoke test: FAILED: {msg}", file=sys.stderr)
    raise SystemExit(1)


class Lines:
    """Lines of the relay's stderr, read from the raw pipe (select and a buffered
    readline do not mix: lines already in Python's buffer never wake select)."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stderr is not None
        self.fd = proc.stderr.fileno()
        self.buf = b""

    def wait(self, needle: str) -> str:
        end = time.monotonic() + TIMEOUT_S
        while True:
            while b"\n" in self.buf:
                raw, self.buf = self.buf.split(b"\n", 1)
                line = raw.decode(errors="replace")
                sys.stderr.write("  relay| " + line + "\n")
                if needle in line:
                    return line.strip()
            left = end - time.monotonic()
            if left <= 0 or not select.select([self.fd], [], [], left)[0]:
                break
            chunk = os.read(self.fd, 65536)
            if not chunk:
                break
            self.buf += chunk
        fail(f"no {needle!r} from the relay")
        return ""


def healthcheck(http: str) -> int:
    env = dict(os.environ, QUADLINK_RELAY_HTTP=http)
    return subprocess.run(
        [*(PYTHON or [sys.executable]), "-m", "relay.healthcheck"],
        env=env,
        timeout=TIMEOUT_S,
        check=False,
    ).returncode


def main() -> None:
    work = Path(tempfile.mkdtemp(prefix="quadlink-smoke-"))
    key = write_key_file(work / "relay.key")
    master, slave = os.openpty()
    tty.setraw(slave)
    (work / "fc").symlink_to(os.ttyname(slave))
    env = dict(
        os.environ,
        QUADLINK_RELAY_SERIAL=str(work / "fc"),
        QUADLINK_RELAY_KEY=str(work / "relay.key"),
        QUADLINK_RELAY_LISTEN="127.0.0.1:0",
        QUADLINK_RELAY_HTTP="127.0.0.1:0",
    )
    proc = subprocess.Popen(RELAY, env=env, stderr=subprocess.PIPE)
    lines = Lines(proc)
    try:
        http = lines.wait("http on ").split("http on ")[1].split()[0]
        port = int(lines.wait("listening on").rsplit(":", 1)[1])
        lines.wait("open at")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(TIMEOUT_S)
        relay = ("127.0.0.1", port)
        # The v2 handshake: HELLO -> CHALLENGE -> JOIN -> OK, then a status sealed with S.
        nonce_g = new_nonce()
        sock.sendto(seal_handshake(key, Direction.UPLINK, encode(Hello(nonce_g))), relay)
        challenge = decode(open_datagram(key, Direction.DOWNLINK, sock.recvfrom(1024)[0])[0])
        if not isinstance(challenge, Challenge) or challenge.nonce_g != nonce_g:
            fail(f"unexpected answer to HELLO: {challenge}")
        join = Join(nonce_g, challenge.nonce_r)
        sock.sendto(seal_handshake(key, Direction.UPLINK, encode(join)), relay)
        answer = decode(open_datagram(key, Direction.DOWNLINK, sock.recvfrom(1024)[0])[0])
        if not isinstance(answer, JoinResponse) or answer.busy:
            fail(f"unexpected answer to JOIN: {answer}")
        session = Session(key, nonce_g, challenge.nonce_r, Direction.DOWNLINK)
        status = decode(session.receive(sock.recvfrom(1024)[0]) or b"")
        if not isinstance(status, RelayStatus) or not status.serial_up:
            fail(f"unexpected first status of the session: {status}")
        print(f"image smoke test: session joined: {status}")
        frame = encode(Setpoint(0.0, 0.0, 0.0, 90.0, 1), 42)
        sock.sendto(session.seal(frame), relay)
        got = b""
        end = time.monotonic() + TIMEOUT_S
        while len(got) < len(frame) and time.monotonic() < end:
            if select.select([master], [], [], end - time.monotonic())[0]:
                got += os.read(master, 4096)
        if got[: len(frame)] != frame:
            fail(f"serial got {got.hex()} instead of {frame.hex()}")
        print("image smoke test: sealed SETPOINT forwarded byte for byte")
        if healthcheck(http) != 0:
            fail("health check failed while the serial link is up")
        print("image smoke test: health check 0 with the serial link up")
        os.close(master)
        os.close(slave)
        lines.wait("lost")
        if healthcheck(http) == 0:
            fail("health check passed without a serial link")
        print("image smoke test: health check 1 without the serial link")
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=TIMEOUT_S)
        took = time.monotonic() - t0
        if rc != 0 or took > SIGTERM_WITHIN_S:
            fail(f"SIGTERM: exit {rc} after {took:.2f} s")
        print(f"image smoke test: ok (SIGTERM exit 0 in {took:.2f} s)")
    finally:
        if proc.poll() is None:
            proc.kill()


if __name__ == "__main__":
    main()
