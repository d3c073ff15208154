"""Dashboard cost on the flight loop, and publish -> browser latency.

    .venv/bin/python bench/dashboard_publish.py [--clients 4] [--seconds 10] [--stalled 1]

Publishes a synthetic flight (setpoint, attitude, motors at 20 Hz, relay status at 4 Hz,
link + progress at 1 Hz: about 64 records/s, more than a real flight logs) into a real
Dashboard on 127.0.0.1 with N aiohttp WebSocket clients reading and M stalled clients
(handshake done, never read), and reports:
  * the cost of one publish() call (the only dashboard code the flight loop runs),
  * the lateness of the 20 Hz publishing loop (absolute schedule),
  * publish -> client receive latency (median / p95 / max), measured on attitude records,
  * frames dropped for the stalled clients.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import aiohttp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from groundstation.dashboard import Dashboard
from tests.dashboard.synth import stalled_ws_client, start_record, tick_records

RATE_HZ = 20.0


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


async def reader(url: str, sent_at: dict[float, float], lat: list[float]) -> None:
    async with aiohttp.ClientSession() as s, s.ws_connect(url + "ws") as ws:
        async for msg in ws:
            now = time.perf_counter()
            data: dict[str, Any] = msg.json()
            for r in data["records"]:
                if r.get("type") == "attitude" and r["t"] in sent_at and data["type"] == "batch":
                    lat.append(now - sent_at[r["t"]])


async def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--stalled", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()

    dash = Dashboard("127.0.0.1", 0)
    await dash.start()
    port = int(dash.url.rsplit(":", 1)[1].strip("/"))
    sent_at: dict[float, float] = {}
    lat: list[float] = []
    readers = [asyncio.create_task(reader(dash.url, sent_at, lat)) for _ in range(args.clients)]
    stalled = [await stalled_ws_client("127.0.0.1", port) for _ in range(args.stalled)]
    for _ in range(500):  # readers connect in the background
        if dash.client_count >= args.clients + args.stalled:
            break
        await asyncio.sleep(0.01)

    dash.publish(start_record())
    cost: list[float] = []
    late: list[float] = []
    loop = asyncio.get_running_loop()
    start = loop.time()
    n = int(args.seconds * RATE_HZ)
    for k in range(n):
        for r in tick_records(k, RATE_HZ):
            t0 = time.perf_counter()
            dash.publish(r)
            cost.append(time.perf_counter() - t0)
            if r["type"] == "attitude":
                sent_at[r["t"]] = t0
        due = start + (k + 1) / RATE_HZ
        await asyncio.sleep(max(0.0, due - loop.time()))
        late.append(loop.time() - due)
    await asyncio.sleep(0.3)
    health = dash.health()
    for t in readers:
        t.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await t
    for s in stalled:
        s.close()
    await dash.stop()

    us = [c * 1e6 for c in cost]
    ms = [x * 1e3 for x in lat]
    print(
        f"records published: {len(cost)} in {args.seconds:g} s "
        f"({len(cost) / args.seconds:.0f}/s), {args.clients} reading + {args.stalled} stalled"
    )
    print(
        f"publish() cost: median {statistics.median(us):.1f} us, p99 {pct(us, 0.99):.1f} us, "
        f"max {max(us):.1f} us"
    )
    print(
        f"20 Hz loop lateness: median {statistics.median(late) * 1e3:.2f} ms, "
        f"max {max(late) * 1e3:.2f} ms"
    )
    if ms:
        print(
            f"publish -> client latency: median {statistics.median(ms):.1f} ms, "
            f"p95 {pct(ms, 0.95):.1f} ms, max {max(ms):.1f} ms  ({len(ms)} samples)"
        )
    print(
        f"batches sent: {health['batches']}, frames dropped (stalled clients): "
        f"{health['frames_dropped']}"
    )


if __name__ == "__main__":
    asyncio.run(main())
