"""The whole Betaflight stack for end-to-end tests, every part a real process or socket:

    groundstation fly --> relay --fc betaflight --> TCP proxy (this process) --> Betaflight
    SITL (started by quad-sim --fc betaflight, which flies the plant and holds the
    machine-wide SITL lock for its lifetime, so SITL tests serialise themselves)

The proxy lets a test "unplug" the serial link (close the relay's TCP connection) the
way a USB cable is pulled, without touching the SITL.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from shared import msp
from shared.ids import SetpointFlag
from shared.messages import Setpoint
from tests.betaflight import MSP_SET_RAW_RC, sitl_binary
from tests.relay.helpers import BIN, QUAD_SIM, Ground, RelayProc, http_get, make_key

GROUNDSTATION = str(BIN / "groundstation")
RELAY = str(BIN / "relay")
SITL_HOST = "127.0.0.1"
SITL_PORT = 5761
READY_WITHIN_S = 300.0
"""quad-sim waits for the machine-wide SITL lock (another SITL run may hold it for minutes)."""
ARMABLE_WITHIN_S = 15.0
"""Betaflight's boot grace (5 s) and calibration must clear within this."""


class Proxy:
    """TCP proxy 127.0.0.1:port -> the SITL's MSP port; :meth:`cut` drops the connections."""

    def __init__(self) -> None:
        self.server: asyncio.Server | None = None
        self.port = 0
        self.pairs: list[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = []
        self.tasks: set[asyncio.Task[None]] = set()
        self.connections = 0
        self.rc: list[tuple[float, tuple[int, ...]]] = []
        """(loop time, channels) of every MSP_SET_RAW_RC the relay sent through the proxy."""

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    async def _client(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.wait_for(asyncio.open_connection(SITL_HOST, SITL_PORT), 5)
        except (OSError, TimeoutError):
            w.close()
            return
        self.connections += 1
        self.pairs.append((w, uw))
        for a, b, tap in ((r, uw, self._tap_rc), (ur, w, None)):
            t = asyncio.create_task(self._pipe(a, b, tap))
            self.tasks.add(t)
            t.add_done_callback(self.tasks.discard)

    def _tap_rc(self, data: bytes, decoder: msp.MspDecoder) -> None:
        now = asyncio.get_running_loop().time()
        for f in decoder.feed(data):
            if f.cmd == MSP_SET_RAW_RC and len(f.payload) >= 8:
                n = len(f.payload) // 2
                self.rc.append((now, struct.unpack(f"<{n}H", f.payload[: 2 * n])))

    @staticmethod
    async def _pipe(
        r: asyncio.StreamReader,
        w: asyncio.StreamWriter,
        tap: Callable[[bytes, msp.MspDecoder], None] | None,
    ) -> None:
        decoder = msp.MspDecoder()
        with contextlib.suppress(OSError, asyncio.CancelledError):
            while data := await r.read(4096):
                w.write(data)
                if tap is not None:
                    tap(data, decoder)
                await w.drain()
        w.close()

    def cut(self) -> None:
        for a, b in self.pairs:
            a.close()
            b.close()
        self.pairs.clear()

    async def close(self) -> None:
        self.cut()
        for t in list(self.tasks):
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()


class SetpointStream:
    """A joined ground session sending :attr:`sp` at 10 Hz on an absolute schedule (the
    test changes it as it flies); :meth:`close` disarms, then stops."""

    def __init__(self, ground: Ground) -> None:
        self.ground = ground
        self.sp = Setpoint(0.0, 0.0, 0.0, 0.0, int(SetpointFlag.ARM))
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        start, k = loop.time(), 0
        while True:
            self.ground.send(self.sp)
            k += 1
            await asyncio.sleep(max(0.0, start + k * 0.1 - loop.time()))

    async def close(self) -> None:
        self.sp = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
        await asyncio.sleep(0.3)
        self.task.cancel()
        await asyncio.gather(self.task, return_exceptions=True)
        self.ground.close()


async def run(*args: str, within: float) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), within)
    except TimeoutError:
        proc.kill()
        out, _ = await proc.communicate()
        return -9, out.decode(errors="replace")
    assert proc.returncode is not None
    return proc.returncode, out.decode(errors="replace")


@dataclass
class Stack:
    tmp: Path
    sim: asyncio.subprocess.Process
    proxy: Proxy
    relay: RelayProc
    key_path: Path
    truth_path: Path
    setup_output: str
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def relay_addr(self) -> str:
        host, port = self.relay.listen
        return f"{host}:{port}"

    async def health(self) -> dict[str, Any]:
        _, body = await http_get(self.relay.http, "/healthz")
        out: dict[str, Any] = json.loads(body)
        return out

    async def wait_health(self, pred: Any, within: float, what: str) -> dict[str, Any]:
        async with asyncio.timeout(within):
            while True:
                with contextlib.suppress(OSError, ValueError, TimeoutError):
                    h = await self.health()
                    if pred(h):
                        return h
                await asyncio.sleep(0.1)
        raise AssertionError(what)  # pragma: no cover

    def truth(self) -> list[dict[str, Any]]:
        out = []
        for line in self.truth_path.read_text().splitlines():
            with contextlib.suppress(ValueError):
                out.append(json.loads(line))
        return out

    async def fly(self, table: Path, *extra: str) -> asyncio.subprocess.Process:
        return await asyncio.create_subprocess_exec(
            GROUNDSTATION,
            "fly",
            str(table),
            "--relay",
            self.relay_addr,
            "--key",
            str(self.key_path),
            "--log",
            str(self.tmp / "flights"),
            "--no-plot",
            *extra,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
        )

    async def gs(self, *args: str, within: float = 20) -> tuple[int, str]:
        """A one-shot ``groundstation`` command (param, modules, errors) via the relay."""
        return await run(
            GROUNDSTATION,
            *args,
            "--relay",
            self.relay_addr,
            "--key",
            str(self.key_path),
            within=within,
        )

    def flight_log(self) -> list[dict[str, Any]]:
        logs = sorted((self.tmp / "flights").glob("*.jsonl"))
        logs = [p for p in logs if not p.name.endswith("-truth.jsonl")]
        assert logs, "no flight log"
        out = []
        for line in logs[-1].read_text().splitlines():
            with contextlib.suppress(ValueError):
                out.append(json.loads(line))
        return out


class NeverArmable(AssertionError):
    pass


async def start_stack(
    tmp: Path, *relay_extra: str, setup_extra: tuple[str, ...] = (), armable: bool = True
) -> Stack:
    """quad-sim + SITL, fc-setup on the factory-default SITL, relay --fc betaflight;
    returns once Betaflight reports nothing that blocks arming.

    Started at most twice: about one SITL start in five on this loaded machine stops
    sending motor packets and keeps its boot-grace arming block for good (measured
    before this project's code runs: docs/BETAFLIGHT.md, "Known limits"); a second
    start in a fresh directory is then tried, and said so in the log."""
    try:
        return await _start_stack(tmp / "a", relay_extra, setup_extra, armable)
    except NeverArmable as exc:
        logging.getLogger(__name__).warning("SITL start failed (%s); starting it again", exc)
        return await _start_stack(tmp / "b", relay_extra, setup_extra, armable)


async def _start_stack(
    tmp: Path, relay_extra: tuple[str, ...], setup_extra: tuple[str, ...], armable: bool
) -> Stack:
    os.makedirs(tmp, exist_ok=True)
    binary = sitl_binary()
    truth = tmp / "truth.jsonl"
    sim = await asyncio.create_subprocess_exec(
        QUAD_SIM,
        "--fc",
        "betaflight",
        "--sitl",
        str(binary),
        "--seed",
        "1",
        "--truth-log",
        str(truth),
        stdout=asyncio.subprocess.PIPE,
        stderr=(tmp / "quad-sim.log").open("wb"),
    )
    proxy = Proxy()
    relay: RelayProc | None = None
    try:
        assert sim.stdout is not None
        line = await asyncio.wait_for(sim.stdout.readline(), READY_WITHIN_S)
        assert line.decode().startswith("ready socket://"), (
            line,
            (tmp / "quad-sim.log").read_text(),
        )
        await proxy.start()
        rc, setup = await run(RELAY, "fc-setup", "--serial", proxy.url, *setup_extra, within=30)
        assert rc == 0, setup
        proxy.cut()  # fc-setup has closed its side; make sure the SITL is free again
        key_path, _ = make_key(tmp)
        relay = await RelayProc.start(
            tmp,
            "--fc",
            "betaflight",
            "--serial",
            proxy.url,
            "--listen",
            "127.0.0.1:0",
            "--key",
            str(key_path),
            "--state-dir",
            str(tmp / "state"),
            "--http",
            "127.0.0.1:0",
            *relay_extra,
        )
        stack = Stack(tmp, sim, proxy, relay, key_path, truth, setup)
        if not armable:  # identified and usable, Betaflight's boot grace may still run
            await stack.wait_health(
                lambda h: h.get("rates_problem") is None and h.get("arming_disabled") is not None,
                ARMABLE_WITHIN_S,
                "the relay never identified the controller",
            )
            return stack
        try:
            await stack.wait_health(
                lambda h: h.get("arming_disabled") == [] and h.get("rates_problem") is None,
                ARMABLE_WITHIN_S,
                "Betaflight never became armable",
            )
        except TimeoutError:
            h = await stack.health()
            raise NeverArmable(f"not armable after {ARMABLE_WITHIN_S:g} s: {h}") from None
        return stack
    except BaseException:
        if relay is not None:
            await relay.stop()
        await proxy.close()
        await stop_sim(sim)
        raise


async def stop_sim(sim: asyncio.subprocess.Process) -> None:
    if sim.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            sim.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(sim.wait(), 10)
        except TimeoutError:
            sim.kill()
            await sim.wait()


async def stop_stack(s: Stack) -> None:
    await s.relay.stop()
    await s.proxy.close()
    await stop_sim(s.sim)
