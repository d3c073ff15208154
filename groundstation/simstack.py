"""``--sim``: a local simulator and a real relay on loopback, started and always stopped.

:class:`SimStack` (an async context manager):

1. makes a private temporary folder (mode 0700) with a fresh key file;
2. starts ``quad-sim --pty-link DIR/fc --truth-log DIR/truth.jsonl`` and waits for
   its ``ready <PATH>`` line on stdout;
3. picks a free loopback UDP port (bind port 0, read it, close), starts ``relay
   --serial DIR/fc --listen 127.0.0.1:PORT --key DIR/key``
   with ``NOTIFY_SOCKET`` pointing at a unix datagram socket of ours, and waits
   for ``READY=1`` on it (no sleeping);
4. on exit (normal, error, Ctrl-C or cancellation) sends SIGTERM to each process
   group, waits, SIGKILLs what is left, and removes the folder.

With ``fc="betaflight"`` (``--sim --fc betaflight``, docs/BETAFLIGHT.md "Try it without
hardware") step 2 is ``quad-sim --fc betaflight --sitl BINARY`` (Betaflight's own
firmware as SITL flying the project's plant; ``BINARY`` from ``--sitl`` or the lookup of
:func:`onboard.betaflight_sitl.sitl_path`), which prints ``ready socket://127.0.0.1:5761``;
then ``relay fc-setup --serial URL`` configures the factory-default SITL (with the
failsafe settings of the flight), and the relay runs with ``--fc betaflight`` and
``--http`` on a free loopback port, whose ``/healthz`` is polled until Betaflight reports
nothing that blocks arming (its 5 s boot grace, its calibration).

Both programs run in their own session so the terminal's Ctrl-C reaches only the
ground station, which then lands the simulated vehicle through the relay. On Linux they
also get SIGTERM if the ground station dies without cleaning up (SIGKILL): prctl
PR_SET_PDEATHSIG.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

from groundstation.errors import GroundStationError
from shared.envelope import write_key_file
from shared.models import HostPort

log = logging.getLogger(__name__)

START_TIMEOUT_S = 15.0
STOP_TIMEOUT_S = 3.0
BF_START_TIMEOUT_S = 120.0
"""quad-sim --fc betaflight: the machine-wide SITL lock (another SITL run) and the boot."""
BF_SETUP_TIMEOUT_S = 30.0
BF_ARMABLE_TIMEOUT_S = 20.0
"""Betaflight's boot grace (5 s) and calibration clear within this (measured 4.4-5 s)."""
HEALTH_POLL_S = 0.2


def _die_with_parent() -> None:
    """Child side, before exec: get SIGTERM when the ground station dies (even SIGKILLed)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        with contextlib.suppress(Exception):
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM))


class SimError(GroundStationError):
    """The simulator or relay did not start; the message is one line."""


def script(name: str) -> str:
    """A console script of this installation (next to the running interpreter)."""
    cand = Path(sys.executable).parent / name
    if cand.exists():
        return str(cand)
    found = shutil.which(name)
    if found is None:
        raise SimError(f"cannot find the {name!r} program next to {sys.executable}")
    return found


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


async def _healthz(host: str, port: int) -> dict[str, Any]:
    """GET /healthz of the relay (HTTP/1.0 over a plain socket)."""
    async with asyncio.timeout(2.0):
        reader, writer = await asyncio.open_connection(host, port)
        try:
            writer.write(f"GET /healthz HTTP/1.0\r\nHost: {host}\r\n\r\n".encode())
            await writer.drain()
            data = await reader.read()
        finally:
            writer.close()
    body = data.decode(errors="replace").partition("\r\n\r\n")[2]
    out: dict[str, Any] = json.loads(body)
    return out


async def _read_ready(stream: asyncio.StreamReader, timeout_s: float) -> str:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        left = deadline - loop.time()
        if left <= 0:
            raise TimeoutError
        line = await asyncio.wait_for(stream.readline(), left)
        if not line:
            raise EOFError
        text = line.decode(errors="replace").strip()
        if text.startswith("ready"):
            return text.partition(" ")[2]


class _NotifyProtocol(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.ready: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def datagram_received(self, data: bytes, addr: object) -> None:
        fields = data.decode(errors="replace").split("\n")
        if "READY=1" in fields and not self.ready.done():
            self.ready.set_result(None)


class SimStack:
    """quad-sim on a pty + relay on loopback, for one ground station command."""

    def __init__(
        self,
        seed: int = 1,
        extra_sim_args: list[str] | None = None,
        extra_relay_args: list[str] | None = None,
        *,
        listen: HostPort | None = None,
        key_file: Path | None = None,
        truth_log: bool = True,
        fc: str = "quadlink",
        sitl: Path | None = None,
        failsafe: tuple[float, float] | None = None,
    ) -> None:
        """``listen``: the relay's UDP address (default: a free loopback port);
        ``key_file``: an existing key to use (default: a fresh one in the private folder);
        ``truth_log``: whether quad-sim writes one (a long-running stack may not want it).
        """
        self.seed = seed
        self.listen = listen
        self.key_file = key_file
        self.want_truth = truth_log
        self.fc = fc
        self.sitl = sitl
        self.failsafe = failsafe
        """(power, duration) for ``relay fc-setup`` (Betaflight's own failsafe layer)."""
        self.setup_output = ""
        self.extra_sim_args = extra_sim_args or []
        self.extra_relay_args = extra_relay_args or []
        self.dir: Path | None = None
        self.key_path: Path | None = None
        self.relay: HostPort | None = None
        self.truth_log: Path | None = None
        self._procs: list[tuple[str, asyncio.subprocess.Process]] = []
        self._drain: list[asyncio.Task[None]] = []
        self.stderr_tail: dict[str, list[str]] = {}
        self._truth_dest: Path | None = None

    async def __aenter__(self) -> SimStack:
        try:
            await self._start()
        except BaseException:
            await self.stop()
            raise
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.stop()

    async def _spawn(self, name: str, args: list[str], env: dict[str, str] | None = None) -> None:
        proc = await asyncio.create_subprocess_exec(
            script(name),
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            start_new_session=True,
            env=env,
            preexec_fn=_die_with_parent,
        )
        self._procs.append((name, proc))
        assert proc.stderr is not None
        self._drain.append(asyncio.create_task(self._drain_stderr(name, proc.stderr)))

    async def _drain_stderr(self, name: str, stream: asyncio.StreamReader) -> None:
        tail = self.stderr_tail.setdefault(name, [])
        while line := await stream.readline():
            tail.append(line.decode(errors="replace").rstrip())
            del tail[:-20]
            log.debug("%s: %s", name, tail[-1])

    def _why(self, name: str) -> str:
        tail = self.stderr_tail.get(name) or []
        return f": {tail[-1]}" if tail else ""

    async def _start(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="quadlink-sim-"))
        os.chmod(self.dir, 0o700)
        if self.key_file is not None:
            self.key_path = self.key_file
        else:
            self.key_path = self.dir / "key"
            write_key_file(self.key_path)
        truth_args: list[str] = []
        if self.want_truth:
            self.truth_log = self.dir / "truth.jsonl"
            truth_args = ["--truth-log", str(self.truth_log)]
        betaflight = self.fc == "betaflight"
        if betaflight:
            from onboard.betaflight_sitl import sitl_path, sitl_usable

            binary = self.sitl if self.sitl is not None else sitl_path()
            if not sitl_usable(binary):
                raise SimError(
                    f"Betaflight SITL not found at {binary}: run 'make betaflight-sitl'"
                    " (or give --sitl BINARY)"
                )
            sim_args = ["--fc", "betaflight", "--sitl", str(binary)]
            timeout = BF_START_TIMEOUT_S
        else:
            sim_args = ["--pty-link", str(self.dir / "fc")]
            timeout = START_TIMEOUT_S
        await self._spawn(
            "quad-sim",
            [
                *sim_args,
                "--seed",
                str(self.seed),
                *truth_args,
                *self.extra_sim_args,
            ],
        )
        sim = self._procs[-1][1]
        assert sim.stdout is not None
        try:
            serial = await _read_ready(sim.stdout, timeout)
        except TimeoutError:
            raise SimError(f"quad-sim did not get ready within {timeout:g} s") from None
        except EOFError:
            await asyncio.sleep(0.05)  # let the stderr drain catch the reason
            raise SimError(f"quad-sim exited before it was ready{self._why('quad-sim')}") from None
        self._drain.append(asyncio.create_task(self._drain_stdout(sim.stdout)))
        relay_fc: list[str] = []
        http: tuple[str, int] | None = None
        if betaflight:
            await self._fc_setup(serial)
            http = ("127.0.0.1", free_tcp_port())
            relay_fc = ["--fc", "betaflight", "--http", f"{http[0]}:{http[1]}"]
        else:
            serial = str(self.dir / "fc")

        loop = asyncio.get_running_loop()
        notify_path = self.dir / "notify"
        nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        nsock.bind(str(notify_path))
        transport, proto = await loop.create_datagram_endpoint(_NotifyProtocol, sock=nsock)
        try:
            if self.listen is not None and self.listen.port != 0:
                self.relay = self.listen
            else:
                host = "127.0.0.1" if self.listen is None else self.listen.host
                self.relay = HostPort(host=host, port=free_udp_port(host))
            env = dict(os.environ, NOTIFY_SOCKET=str(notify_path))
            await self._spawn(
                "relay",
                [
                    *relay_fc,
                    "--serial",
                    serial,
                    "--listen",
                    str(self.relay),
                    "--key",
                    str(self.key_path),
                    *self.extra_relay_args,
                ],
                env=env,
            )
            relay = self._procs[-1][1]
            waiter: asyncio.Future[Any] = asyncio.ensure_future(relay.wait())
            ready: asyncio.Future[Any] = proto.ready
            try:
                done, _ = await asyncio.wait(
                    {ready, waiter},
                    timeout=START_TIMEOUT_S,
                    return_when=asyncio.FIRST_COMPLETED,
                )
            finally:
                waiter.cancel()
            if proto.ready not in done:
                if waiter in done:
                    await asyncio.sleep(0.05)
                    raise SimError(f"relay exited before it was ready{self._why('relay')}")
                raise SimError(f"relay did not report READY=1 within {START_TIMEOUT_S:g} s")
        finally:
            transport.close()
        if relay.stdout is not None:
            self._drain.append(asyncio.create_task(self._drain_stdout(relay.stdout)))
        if http is not None:
            await self._wait_armable(*http)

    async def _fc_setup(self, url: str) -> None:
        """``relay fc-setup`` on the factory-default SITL (what a newcomer does once)."""
        args = ["fc-setup", "--serial", url]
        if self.failsafe is not None:
            args += ["--failsafe-power", str(self.failsafe[0])]
            args += ["--failsafe-duration", str(self.failsafe[1])]
        proc = await asyncio.create_subprocess_exec(
            script("relay"),
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        try:
            out, _ = await asyncio.wait_for(proc.communicate(), BF_SETUP_TIMEOUT_S)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
            raise SimError(
                f"relay fc-setup did not finish within {BF_SETUP_TIMEOUT_S:g} s"
            ) from None
        self.setup_output = out.decode(errors="replace")
        for line in self.setup_output.splitlines():
            log.debug("fc-setup: %s", line)
        if proc.returncode != 0:
            last = (self.setup_output.strip().splitlines() or ["no output"])[-1]
            raise SimError(f"relay fc-setup failed (exit {proc.returncode}): {last}")

    async def _wait_armable(self, host: str, port: int) -> None:
        """Until the relay reports Betaflight armable (no arming-disable flag, settings usable)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + BF_ARMABLE_TIMEOUT_S
        h: dict[str, Any] = {}
        while True:
            with contextlib.suppress(OSError, ValueError, TimeoutError):
                h = await _healthz(host, port)
                if h.get("arming_disabled") == [] and h.get("rates_problem") is None:
                    return
            if loop.time() >= deadline:
                flags = " ".join(h.get("arming_disabled") or []) or "no status"
                raise SimError(
                    f"Betaflight SITL not armable after {BF_ARMABLE_TIMEOUT_S:g} s ({flags})"
                )
            await asyncio.sleep(HEALTH_POLL_S)

    async def wait_exit(self) -> str:
        """Wait until quad-sim or the relay exits by itself; returns why, one line."""
        waits = {asyncio.ensure_future(p.wait()): n for n, p in self._procs}
        try:
            done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        name = waits[next(iter(done))]
        await asyncio.sleep(0.05)  # let the stderr drain catch the reason
        return f"{name} exited{self._why(name)}"

    async def _drain_stdout(self, stream: asyncio.StreamReader) -> None:
        while await stream.readline():
            pass

    async def stop(self) -> None:
        """Stop both processes (SIGTERM, then SIGKILL the group) and remove the folder."""
        for name, proc in reversed(self._procs):
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
                except TimeoutError:
                    log.warning("%s did not stop on SIGTERM; killing it", name)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # whatever it left behind in its group
            if proc.returncode is None:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(proc.wait(), STOP_TIMEOUT_S)
        self._procs.clear()
        for task in self._drain:
            task.cancel()
        for task in self._drain:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._drain.clear()
        self._copy_truth()
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
            self.dir = None

    def keep_truth_log(self, dest: Path) -> None:
        """Copy the truth log to ``dest`` when the stack stops (after quad-sim flushed it)."""
        self._truth_dest = dest

    def _copy_truth(self) -> None:
        dest, src = self._truth_dest, self.truth_log
        if dest is None or src is None or not src.exists():
            return
        try:
            shutil.copyfile(src, dest)
        except OSError as exc:
            log.warning("cannot keep the truth log: %s", exc)
