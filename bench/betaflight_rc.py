"""RC cadence to the flight controller and added latency setpoint -> controller frame,
``relay --fc betaflight`` against ``relay --fc quadlink`` in the same run
(docs/PERFORMANCE.md, "Betaflight backend"):

    .venv/bin/python bench/betaflight_rc.py [--seconds 20] [--stall 0.4]

Both relays are the real console script (``--insecure``: the envelope costs the same
for both and is measured by bench/relay_bench.py). The ground station side sends
SETPOINTs at 10 Hz with one ``--stall`` gap every 5 s (a cellular hiccup).

* quadlink: the relay forwards each SETPOINT to a pty; latency = the frame's arrival
  on the pty - the datagram's send time; cadence = intervals between frames.
* betaflight: the relay talks MSP to a scripted controller on a TCP socket
  (``socket://`` URL, as to the SITL) that answers the identification and status
  requests, acknowledges each MSP_SET_RAW_RC and reports itself armed while AUX1 is
  high. Latency = the first RC frame carrying a setpoint's throttle - its send time;
  cadence = intervals between RC frames (the 50 Hz stream).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import random
import socket
import statistics
import struct
import sys
import tempfile
import time
import tty
from pathlib import Path

from relay.msp import MspCmd
from shared.defaults import SETPOINT_PERIOD_S
from shared.messages import Setpoint, encode
from shared.msp import Direction, MspDecoder
from shared.msp import encode as msp_encode
from shared.stream import StreamDecoder

RELAY = str(Path(sys.executable).parent / "relay")


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100 * len(s)))]


def summary(name: str, lat: list[float], intervals: list[float]) -> dict[str, object]:
    return {
        "backend": name,
        "latency_ms_p50": round(statistics.median(lat) * 1e3, 2) if lat else None,
        "latency_ms_p99": round(pct(lat, 99) * 1e3, 2) if lat else None,
        "samples": len(lat),
        "interval_ms_p50": round(statistics.median(intervals) * 1e3, 2),
        "interval_ms_p99": round(pct(intervals, 99) * 1e3, 2),
        "interval_ms_max": round(max(intervals) * 1e3, 2),
        "frames": len(intervals) + 1,
    }


async def start_relay(*args: str, tmp: Path) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        RELAY,
        *args,
        "--listen",
        f"127.0.0.1:{PORTS['udp']}",
        "--insecure",
        "--state-dir",
        str(tmp / "state"),
        "--log-level",
        "WARNING",
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )


PORTS: dict[str, int] = {}


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


async def ground(
    seconds: float, stall: float, sent: dict[int, float], armed: asyncio.Event | None
) -> None:
    """SETPOINTs at 10 Hz on an absolute schedule; the power encodes the sample number."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    loop = asyncio.get_running_loop()
    start = loop.time()
    k = 0
    t_next_stall = 5.0
    while loop.time() - start < seconds:
        k += 1
        t = start + k * SETPOINT_PERIOD_S
        if t - start >= t_next_stall:
            t_next_stall += 5.0
            k += round(stall / SETPOINT_PERIOD_S)
            t = start + k * SETPOINT_PERIOD_S
        # a random phase against the relay's 50 Hz grid, as a real network has
        await asyncio.sleep(max(0.0, t + random.uniform(0.0, 0.02) - loop.time()))
        if armed is not None and not armed.is_set():
            sp = Setpoint(0.0, 0.0, 0.0, 0.0, 1)
        else:
            sp = Setpoint(0.2 + (k % 500) * 0.001, 0.0, 0.0, 0.0, 1)
            sent[round(1000 + 1000 * sp.power)] = time.perf_counter()
        sock.sendto(encode(sp, 0), ("127.0.0.1", PORTS["udp"]))
    sock.sendto(encode(Setpoint(0, 0, 0, 0, 0), 0), ("127.0.0.1", PORTS["udp"]))
    sock.close()


async def bench_quadlink(seconds: float, stall: float, tmp: Path) -> dict[str, object]:
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    relay = await start_relay("--serial", path, "--fc", "quadlink", tmp=tmp)
    loop = asyncio.get_running_loop()
    dec = StreamDecoder()
    times: list[float] = []
    lat: list[float] = []
    sent: dict[int, float] = {}

    def readable() -> None:
        with contextlib.suppress(BlockingIOError):
            data = os.read(master, 4096)
            now = time.perf_counter()
            for f in dec.feed(data):
                if f.cmd == 0x10:
                    times.append(now)
                    power = struct.unpack_from("<f", f.args)[0]
                    t0 = sent.pop(round(1000 + 1000 * power), None)
                    if t0 is not None:
                        lat.append(now - t0)

    loop.add_reader(master, readable)
    try:
        await asyncio.sleep(1.0)
        await ground(seconds, stall, sent, None)
    finally:
        loop.remove_reader(master)
        relay.terminate()
        await relay.wait()
        os.close(master)
        os.close(slave)
    return summary("quadlink (pty)", lat, [b - a for a, b in itertools.pairwise(times[1:])])


class ScriptedFc:
    """Answers the Betaflight backend's MSP requests like Betaflight 4.6 does."""

    def __init__(self) -> None:
        self.armed = False
        self.armed_event: asyncio.Event | None = None
        self.rc_times: list[float] = []
        self.on_rc: list[tuple[float, int]] = []

    def reply(self, cmd: int, payload: bytes) -> bytes | None:
        if cmd == MspCmd.SET_RAW_RC:
            ch = struct.unpack(f"<{len(payload) // 2}H", payload)
            now = time.perf_counter()
            self.rc_times.append(now)
            self.on_rc.append((now, ch[2]))
            self.armed = ch[4] > 1700
            if self.armed and self.armed_event is not None:
                self.armed_event.set()
            return b""
        status = bytearray(25)
        struct.pack_into("<I", status, 6, 1 if self.armed else 0)
        status[16] = 29
        tuning = bytearray(24)
        for off, v in ((0, 67), (12, 67), (11, 20), (2, 67), (3, 67), (4, 20), (22, 3)):
            tuning[off] = v
        pid_adv = bytearray(30)
        pid_adv[17] = 45
        answers = {
            MspCmd.API_VERSION: bytes([0, 1, 47]),
            MspCmd.FC_VARIANT: b"BTFL",
            MspCmd.FC_VERSION: bytes([4, 6, 0]),
            MspCmd.BOXIDS: bytes([0, 1, 2, 6, 27]),
            MspCmd.RC_TUNING: bytes(tuning),
            MspCmd.PID_ADVANCED: bytes(pid_adv),
            MspCmd.MODE_RANGES: bytes([0, 0, 32, 48, 1, 1, 32, 48]) + bytes(72),
            MspCmd.STATUS_EX: bytes(status),
            MspCmd.ATTITUDE: bytes(6),
            MspCmd.MOTOR: bytes(16),
            MspCmd.ANALOG: bytes(9),
            MspCmd.RAW_IMU: bytes(18),
        }
        if cmd == MspCmd.MULTIPLE_MSP:  # one | size | payload | per command asked for
            parts = [answers.get(MspCmd(c), b"") for c in payload if c in MspCmd._value2member_map_]
            return b"".join(bytes([len(a)]) + a for a in parts)
        return answers.get(MspCmd(cmd)) if cmd in MspCmd._value2member_map_ else None

    async def serve(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        dec = MspDecoder()
        while data := await r.read(4096):
            for f in dec.feed(data):
                out = self.reply(f.cmd, f.payload)
                w.write(
                    msp_encode(
                        f.cmd, out or b"", Direction.FROM_FC if out is not None else Direction.ERROR
                    )
                )
        w.close()


async def bench_betaflight(seconds: float, stall: float, tmp: Path) -> dict[str, object]:
    fc = ScriptedFc()
    server = await asyncio.start_server(fc.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    relay = await start_relay(
        "--serial", f"socket://127.0.0.1:{port}", "--fc", "betaflight", tmp=tmp
    )
    armed = asyncio.Event()
    sent: dict[int, float] = {}

    try:
        await asyncio.sleep(1.5)
        fc.armed_event = armed
        await ground(seconds, stall, sent, armed)
    finally:
        relay.terminate()
        await relay.wait()
        server.close()
        await server.wait_closed()
    lat = []
    for thr, t0 in sent.items():
        hits = [t for t, th in fc.on_rc if th == thr and t >= t0]
        if hits:
            lat.append(hits[0] - t0)
    rc = fc.rc_times
    return summary(
        "betaflight (MSP over TCP)", lat, [b - a for a, b in itertools.pairwise(rc[50:])]
    )


async def main_async(args: argparse.Namespace) -> list[dict[str, object]]:
    PORTS["udp"] = free_port(socket.SOCK_DGRAM)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        q = await bench_quadlink(args.seconds, args.stall, tmp)
        PORTS["udp"] = free_port(socket.SOCK_DGRAM)
        b = await bench_betaflight(args.seconds, args.stall, tmp)
    return [q, b]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--stall", type=float, default=0.4, help="ground-station gap every 5 s (s)")
    args = p.parse_args(argv)
    for row in asyncio.run(main_async(args)):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
