"""RC cadence to the flight controller and added latency setpoint -> controller frame,
``relay --fc betaflight`` against ``relay --fc quadlink`` in the same run
(docs/PERFORMANCE.md, "Betaflight backend"):

    .venv/bin/python bench/betaflight_rc.py [--seconds 20] [--stall 0.4] [--garbage 1e6]

Both relays are the real console script (``--insecure``: the envelope costs the same
for both and is measured by bench/relay_bench.py). The ground station side sends
SETPOINTs at 10 Hz with one ``--stall`` gap every 5 s (a cellular hiccup).

* quadlink: the relay forwards each SETPOINT to a pty; latency = the frame's arrival
  on the pty - the datagram's send time; cadence = intervals between frames.
* betaflight: the relay talks MSP to the scripted controller of
  tests/relay/scripted_fc.py on a TCP socket (``socket://`` URL, as to the SITL): it
  answers the identification and status requests, acknowledges each MSP_SET_RAW_RC
  and reports itself armed while AUX1 is high. ``--garbage BPS`` adds that many bytes
  a second of MSP-looking garbage (bad checksums) to its replies.
  Latency = the first RC frame carrying a setpoint's throttle - its send time;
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # for tests.relay.scripted_fc

from shared.defaults import SETPOINT_PERIOD_S
from shared.messages import Setpoint, encode
from shared.stream import StreamDecoder
from tests.relay.scripted_fc import ScriptedFc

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


async def bench_betaflight(
    seconds: float, stall: float, tmp: Path, garbage_bps: float = 0.0
) -> dict[str, object]:
    fc = ScriptedFc()
    armed = asyncio.Event()

    def on_rc(ch: tuple[int, ...]) -> None:
        if fc.armed:
            armed.set()

    url = await fc.start()
    relay = await start_relay("--serial", url, "--fc", "betaflight", tmp=tmp)
    sent: dict[int, float] = {}
    flood = asyncio.create_task(garbage(fc, garbage_bps)) if garbage_bps > 0 else None
    try:
        await asyncio.sleep(1.5)
        fc.on_rc = on_rc
        await ground(seconds, stall, sent, armed)
    finally:
        if flood is not None:
            flood.cancel()
            await asyncio.gather(flood, return_exceptions=True)
        relay.terminate()
        await relay.wait()
        await fc.close()
    lat = []
    for thr, t0 in sent.items():
        hits = [t for t, ch in fc.rc if ch[2] == thr and t >= t0]
        if hits:
            lat.append(hits[0] - t0)
    rc = [t for t, _ in fc.rc]
    name = "betaflight (MSP over TCP)" + (f", {garbage_bps:.0f} B/s garbage" if garbage_bps else "")
    return summary(name, lat, [b - a for a, b in itertools.pairwise(rc[50:])])


async def garbage(fc: ScriptedFc, bps: float) -> None:
    """MSP-looking garbage (``$M>`` frames with bad checksums, random bytes) to the relay,
    in 10 ms bursts, on every connection the relay has open."""
    rng = random.Random(1)
    chunk = max(1, round(bps / 100))
    while True:
        await asyncio.sleep(0.01)
        junk = bytearray()
        while len(junk) < chunk:
            n = rng.randrange(0, 40)
            junk += b"$M>" + bytes([n, rng.randrange(256)]) + rng.randbytes(n) + b"\x00"
            junk += rng.randbytes(rng.randrange(0, 16))
        for w in fc.writers:
            if not w.is_closing():
                w.write(bytes(junk))


async def main_async(args: argparse.Namespace) -> list[dict[str, object]]:
    PORTS["udp"] = free_port(socket.SOCK_DGRAM)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        q = await bench_quadlink(args.seconds, args.stall, tmp)
        PORTS["udp"] = free_port(socket.SOCK_DGRAM)
        b = await bench_betaflight(args.seconds, args.stall, tmp)
        out = [q, b]
        if args.garbage:
            PORTS["udp"] = free_port(socket.SOCK_DGRAM)
            out.append(await bench_betaflight(args.seconds, args.stall, tmp, args.garbage))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--stall", type=float, default=0.4, help="ground-station gap every 5 s (s)")
    p.add_argument(
        "--garbage", type=float, default=0.0, help="also a run with this many B/s of garbage"
    )
    args = p.parse_args(argv)
    for row in asyncio.run(main_async(args)):
        print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
