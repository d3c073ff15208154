"""``groundstation link-test``: measure the real path through a session, and what it means.

At 10 Hz (the setpoint rate) the test sends one read-only request through the session
(REQUEST_MEASUREMENT of IMU_HORIZON: it goes through the relay and the serial link to the
controller and back, and changes nothing on the vehicle; no setpoint is ever sent) and
records each one's round trip, or that none came within :data:`PROBE_TIMEOUT_S`. Then:

* the distribution: probes, lost, RTT p50 / p90 / p95 / p99 / max;
* the silences: the longest time with no answered probe;
* a verdict against the relay's ``link_timeout`` and ``hold_timeout`` (protocol v3's
  two-stage link loss, docs/LINK.md): the setpoint stream would have gone quiet at the relay
  whenever the estimated arrivals of answered probes (sent + RTT/2) were more than
  ``link_timeout`` apart; each such gap is a hold of ``gap - link_timeout`` seconds, and a
  landing when the hold would have lasted ``hold_timeout``.

``--record FILE`` writes the probes in the trace format of ``tests/data/lte/`` (CSV
``time,rtt_ms``, empty = lost; ``time`` as ``HH:MM:SS.fff`` UTC), which ``--link FILE``
replays. :func:`verdict` and :func:`summarise` are pure (tests feed them virtual probes).
"""

from __future__ import annotations

import asyncio
import datetime as dt
import itertools
from dataclasses import dataclass
from pathlib import Path

from groundstation.client import LinkClient, LinkError, RequestTimeout
from groundstation.linkreplay import HEADER, format_time
from groundstation.linkstats import percentile
from shared.defaults import HOLD_TIMEOUT_S, LINK_TIMEOUT_S, SETPOINT_PERIOD_S
from shared.ids import Module
from shared.messages import Message, RequestMeasurement
from shared.schedule import Periodic

PROBE_TIMEOUT_S = 3.0
"""A probe without an answer for this long is lost (longer round trips are not measured)."""
DEFAULT_SECONDS = 60.0


@dataclass(frozen=True, slots=True)
class Probe:
    sent: float
    """Seconds since the test started."""
    rtt_s: float | None
    """The round trip, None = lost."""
    utc: float = 0.0
    """Wall-clock seconds of the UTC day when sent (for ``--record``)."""


@dataclass(frozen=True, slots=True)
class Verdict:
    holds: int
    longest_hold_s: float
    longest_gap_s: float
    landings: int
    seconds: float

    def text(self, link_timeout_s: float, hold_timeout_s: float) -> str:
        held = f"held {self.holds} time{'s' if self.holds != 1 else ''}"
        if self.holds:
            held += f", longest {self.longest_hold_s:.1f} s"
        return (
            f"verdict: in {self.seconds:.0f} s this link would have {held}, and landed "
            f"{self.landings} time{'s' if self.landings != 1 else ''} (link_timeout "
            f"{link_timeout_s:g} s, hold_timeout {hold_timeout_s:g} s; longest gap "
            f"{self.longest_gap_s:.2f} s)"
        )


def verdict(
    probes: list[Probe],
    seconds: float,
    link_timeout_s: float = LINK_TIMEOUT_S,
    hold_timeout_s: float = HOLD_TIMEOUT_S,
) -> Verdict:
    """Holds and landings the relay would have had if the probes had been setpoints."""
    arrivals = sorted(p.sent + p.rtt_s / 2 for p in probes if p.rtt_s is not None)
    edges = [0.0, *arrivals, seconds]
    holds = landings = 0
    longest_hold = longest_gap = 0.0
    for a, b in itertools.pairwise(edges):
        gap = b - a
        longest_gap = max(longest_gap, gap)
        if gap > link_timeout_s:
            hold = gap - link_timeout_s
            holds += 1
            if hold >= hold_timeout_s:
                landings += 1
                hold = hold_timeout_s
            longest_hold = max(longest_hold, hold)
    return Verdict(holds, longest_hold, longest_gap, landings, seconds)


def summarise(probes: list[Probe]) -> list[str]:
    """The distribution, a few lines."""
    rtts = [p.rtt_s * 1000.0 for p in probes if p.rtt_s is not None]
    lost = len(probes) - len(rtts)
    pct = 100.0 * lost / len(probes) if probes else 0.0

    def ms(q: float) -> str:
        v = percentile(rtts, q)
        return "-" if v is None else f"{v:.0f}"

    out = [
        f"probes: {len(probes)} at {1 / SETPOINT_PERIOD_S:g} Hz, lost {lost} ({pct:.1f} %)",
        (
            f"rtt ms: min {min(rtts, default=0):.0f}  p50 {ms(50)}  p90 {ms(90)}  "
            f"p95 {ms(95)}  p99 {ms(99)}  max {max(rtts, default=0):.0f}"
        ),
    ]
    for limit in (150, 250, 500, 1000):
        over = sum(r > limit for r in rtts)
        out.append(f"  over {limit:4d} ms: {over} ({100.0 * over / max(1, len(rtts)):.1f} %)")
    return out


def write_record(path: Path, probes: list[Probe]) -> None:
    """The probes as a trace (``time,rtt_ms``; empty = lost)."""
    lines = [HEADER]
    for p in probes:
        rtt = "" if p.rtt_s is None else f"{p.rtt_s * 1000.0:.3f}"
        lines.append(f"{format_time(p.utc)},{rtt}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _utc_of_day() -> float:
    now = dt.datetime.now(dt.UTC)
    return now.hour * 3600 + now.minute * 60 + now.second + now.microsecond / 1e6


async def measure(client: LinkClient, seconds: float) -> list[Probe]:
    """Probe the session at 10 Hz for ``seconds``; every probe, answered or lost."""
    loop = asyncio.get_running_loop()
    probes: list[Probe] = []
    pending: list[asyncio.Future[Message]] = []
    start = loop.time()
    n = max(1, round(seconds / SETPOINT_PERIOD_S))

    def done(fut: asyncio.Future[Message], sent: float, utc: float) -> None:
        if fut.cancelled():
            return
        lost = isinstance(fut.exception(), RequestTimeout)  # an error answer: a round trip
        probes.append(Probe(sent, None if lost else loop.time() - start - sent, utc))

    def tick(k: int) -> bool:
        if k >= n:
            return False
        sent, utc = loop.time() - start, _utc_of_day()
        try:
            fut = client.submit(RequestMeasurement(Module.IMU_HORIZON), PROBE_TIMEOUT_S)
        except LinkError:  # no session right now (a rejoin): a lost probe
            probes.append(Probe(sent, None, utc))
            return True
        fut.add_done_callback(lambda f: done(f, sent, utc))
        pending.append(fut)
        return True

    await Periodic(SETPOINT_PERIOD_S, tick).run(start)
    if pending:
        await asyncio.wait(pending, timeout=PROBE_TIMEOUT_S + 1.0)
    return sorted(probes, key=lambda p: p.sent)
