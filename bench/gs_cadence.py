"""Ground station 10 Hz cadence: jitter and drift of the setpoint stream on real UDP.

Runs the ground station's own client (session envelope, LinkClient.send_setpoint) on its
absolute schedule (groundstation.schedule.Periodic) for --seconds, sending to a
loopback UDP receiver in the same event loop, and reports the sender's lateness
per tick, skipped ticks, the receiver's inter-arrival jitter and the drift of the
whole stream against the ideal start + k * 0.1 s.

    .venv/bin/python bench/gs_cadence.py --seconds 60
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import statistics
import time

from groundstation.client import LinkClient
from shared.defaults import SETPOINT_PERIOD_S
from shared.envelope import Direction, Session, generate_key, new_nonce
from shared.messages import Setpoint
from shared.models import HostPort
from shared.schedule import Periodic


class Sink(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.arrivals: list[float] = []

    def datagram_received(self, data: bytes, addr: object) -> None:
        self.arrivals.append(time.monotonic())


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


async def run(seconds: float) -> dict[str, object]:
    loop = asyncio.get_running_loop()
    transport, sink = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    key = generate_key()
    client = LinkClient(HostPort(host="127.0.0.1", port=port), key)
    await client.open()
    # The sink does not verify anything, so the bench skips the handshake: a session
    # of its own, sealing every setpoint exactly as in flight (session key, counter).
    client.session = Session(key, new_nonce(), new_nonce(), Direction.DOWNLINK)
    n_ticks = round(seconds / SETPOINT_PERIOD_S)
    sp = Setpoint(0.4, 0.0, 5.0, 0.0, 1)

    def tick(k: int) -> bool:
        client.send_setpoint(sp)
        return k + 1 < n_ticks

    sched = Periodic(SETPOINT_PERIOD_S, tick)
    await sched.run()
    await asyncio.sleep(0.05)
    client.close()
    transport.close()
    arr = sink.arrivals
    iv = [b - a for a, b in itertools.pairwise(arr)]
    late = [x * 1000 for x in sched.stats.lateness_s]
    assert sched.start is not None
    ideal_last = sched.start + (n_ticks - 1) * SETPOINT_PERIOD_S
    return {
        "seconds": seconds,
        "ticks": sched.stats.ticks,
        "skipped": sched.stats.skipped,
        "received": len(arr),
        "lateness_ms": {
            "p50": round(pct(late, 50), 3),
            "p95": round(pct(late, 95), 3),
            "p99": round(pct(late, 99), 3),
            "max": round(max(late), 3),
        },
        "interval_ms": {
            "mean": round(statistics.fmean(iv) * 1000, 4),
            "stdev": round(statistics.pstdev(iv) * 1000, 3),
            "min": round(min(iv) * 1000, 3),
            "max": round(max(iv) * 1000, 3),
        },
        "drift_ms": round((arr[-1] - ideal_last) * 1000, 3),
        "drift_ppm": round((arr[-1] - ideal_last) / (ideal_last - sched.start) * 1e6, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    args = p.parse_args()
    print(json.dumps(asyncio.run(run(args.seconds)), indent=2))


if __name__ == "__main__":
    main()
