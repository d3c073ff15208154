"""A synthetic 1 Hz RTT trace with the figures of an LTE link recorded in flight.

    .venv/bin/python bench/flight_like_trace.py OUT.csv [--seconds 600] [--seed 1]

The development trace (tests/data/lte/) is a bench recording: no lost probe, max 569 ms.
A link in flight is rougher; the figures published for one (a UAV's LTE link, 1 Hz probes:
median 56 ms, p95 251 ms, p99 493 ms, spikes to 979 ms, 1.5 % of probes lost, outages of
2-3 s) are what this draws, seeded: a log-normal body (median 56 ms), a heavy tail (6 %
of the probes between 250 and 600 ms, 0.8 % between 600 and 980 ms), and outages of 2 or
3 lost probes in a row, one every ~160 s. It writes the trace format ``time,rtt_ms`` (empty =
lost) that ``--link`` replays; the real in-flight trace is held back, this stands in for it
in ``bench/cellular.py`` (docs/PERFORMANCE.md "Cellular link").
"""

from __future__ import annotations

import argparse
import math
import random
from pathlib import Path

from groundstation.linkreplay import HEADER, format_time


def draw(seconds: int, seed: int) -> list[float | None]:
    rng = random.Random(seed)
    out: list[float | None] = []
    while len(out) < seconds:
        u = rng.random()
        if u < 1 / 160:  # an outage: 2 or 3 probes lost
            out += [None] * rng.choice((2, 3))
            continue
        if u < 0.008 + 1 / 160:
            out.append(rng.uniform(600.0, 980.0))
        elif u < 0.068 + 1 / 160:
            out.append(rng.uniform(250.0, 600.0))
        else:
            out.append(max(40.0, 56.0 * math.exp(rng.gauss(0.0, 0.35))))
    return out[:seconds]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seconds", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rtts = draw(args.seconds, args.seed)
    lines = [HEADER] + [
        f"{format_time(12 * 3600 + k)[:8]},{'' if r is None else f'{r:.1f}'}"
        for k, r in enumerate(rtts)
    ]
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    got = sorted(r for r in rtts if r is not None)

    def q(p: float) -> float:
        return got[round(p / 100 * (len(got) - 1))]

    lost = sum(r is None for r in rtts)
    print(
        f"{args.out}: {len(rtts)} probes, median {q(50):.0f} ms, p95 {q(95):.0f}, p99 {q(99):.0f},"
        f" max {got[-1]:.0f} ms, lost {lost} ({100 * lost / len(rtts):.1f} %)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
