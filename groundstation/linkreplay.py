"""A replayed cellular link: an RTT trace, a seeded model of it, and a UDP proxy that plays it.

``--link TRACE.csv`` (with ``--sim`` on ``fly``, ``joystick`` and ``sim``) puts a
:class:`LinkProxy` between the ground station and the simulator's relay; docs/LINK.md
describes the model and its limits. Three layers:

* :func:`load_trace` reads a trace in the format of ``tests/data/lte/`` (CSV
  ``time,rtt_ms``; ``time`` is ``HH:MM:SS`` or ``HH:MM:SS.fff``; an empty ``rtt_ms`` is a
  lost probe), what ``groundstation link-test --record`` writes. A bad file is a
  :class:`TraceInvalid` whose message is one ``FILE:LINE: message`` line.
* :class:`LinkModel` (pure, seeded, no clock of its own): for a datagram sent at model time
  ``t`` in one direction, when it is delivered, or that it is dropped. Probe *i* covers its
  interval ``[o_i, o_{i+1})`` (until the next probe; the last one the trace's median
  spacing). Every datagram gets the one-way base delay (half the trace's minimum RTT). A
  probe's excess over the minimum RTT is a *stall* of that length starting at a random
  moment of its interval, in one random direction: a datagram sent into a stall is held and
  delivered, in order, when the stall ends. A lost probe drops every datagram of its interval,
  both directions. The trace loops (lap after lap, new random draws each lap); ``start_s``
  picks where in it the replay begins.
* :class:`LinkProxy`: two asyncio datagram endpoints on loopback (one the ground station sends
  to, one connected to the relay), each direction a FIFO pumped by one timer at the model's
  delivery times, so order is kept.
"""

from __future__ import annotations

import asyncio
import bisect
import logging
import math
import random
import statistics
from collections import deque
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from groundstation.errors import GroundStationError
from shared.models import HostPort

log = logging.getLogger(__name__)

MAX_TRACE_BYTES = 64 * 1024 * 1024
MAX_RTT_MS = 60_000.0
"""A probe beyond a minute is not an RTT: refused."""
LOOKBACK_PROBES = 8
"""Stalls of this many earlier probes are looked at (a stall longer than 8 probe intervals
that chains into later ones is cut there)."""
HEADER = "time,rtt_ms"


class TraceInvalid(GroundStationError):
    """A trace file that cannot be replayed; ``str()`` is ``FILE:LINE: message``."""

    def __init__(self, path: Path, line: int | None, message: str) -> None:
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True, slots=True)
class Trace:
    """Probes: offsets (s, from the first probe) and RTTs (ms, None = lost)."""

    name: str
    offsets: tuple[float, ...]
    rtts_ms: tuple[float | None, ...]

    @property
    def period_s(self) -> float:
        """The median spacing of the probes (1 s for the LTE traces)."""
        d = [b - a for a, b in zip(self.offsets, self.offsets[1:], strict=False)]
        return statistics.median(d) if d else 1.0

    @property
    def duration_s(self) -> float:
        return self.offsets[-1] + self.period_s

    @property
    def min_rtt_ms(self) -> float:
        got = [r for r in self.rtts_ms if r is not None]
        return min(got) if got else 0.0

    def lost_fraction(self) -> float:
        return sum(r is None for r in self.rtts_ms) / len(self.rtts_ms)


def parse_time(text: str) -> float:
    """``HH:MM:SS`` or ``HH:MM:SS.fff`` as seconds of the day; ValueError otherwise."""
    parts = text.split(":")
    if len(parts) != 3:
        raise ValueError(f"time {text!r} is not HH:MM:SS")
    h, m = int(parts[0]), int(parts[1])
    s = float(parts[2])
    if not (0 <= h < 24 and 0 <= m < 60 and 0.0 <= s < 61.0) or not math.isfinite(s):
        raise ValueError(f"time {text!r} out of range")
    return h * 3600 + m * 60 + s


def format_time(seconds_of_day: float) -> str:
    """Seconds of the day as ``HH:MM:SS.fff`` (what ``link-test --record`` writes)."""
    s = seconds_of_day % 86400.0
    h, rest = divmod(s, 3600.0)
    m, sec = divmod(rest, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{sec:06.3f}"


def parse_trace(text: str, path: Path) -> Trace:
    """A trace from its text; :class:`TraceInvalid` (``FILE:LINE: ...``) at the first problem."""
    lines = text.splitlines()
    if not lines or lines[0].strip().replace(" ", "").lower() != HEADER:
        first = lines[0][:40] if lines else ""
        raise TraceInvalid(path, 1, f"header must be {HEADER!r}, got {first!r}")
    offsets: list[float] = []
    rtts: list[float | None] = []
    t0: float | None = None
    day = 0.0
    prev: float | None = None
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        cells = line.split(",")
        if len(cells) != 2:
            raise TraceInvalid(path, lineno, f"expected 2 fields (time,rtt_ms), got {len(cells)}")
        try:
            t = parse_time(cells[0].strip())
        except ValueError as exc:
            raise TraceInvalid(path, lineno, str(exc)) from None
        cell = cells[1].strip()
        rtt: float | None
        if cell == "":
            rtt = None
        else:
            try:
                rtt = float(cell)
            except ValueError:
                raise TraceInvalid(path, lineno, f"rtt_ms {cell!r} is not a number") from None
            if not math.isfinite(rtt) or not 0.0 < rtt <= MAX_RTT_MS:
                raise TraceInvalid(path, lineno, f"rtt_ms {cell} outside 0 .. {MAX_RTT_MS:g}")
        if prev is not None and t + day < prev:
            if prev - (t + day) > 12 * 3600:
                day += 86400.0  # past midnight
            else:
                raise TraceInvalid(path, lineno, f"time {cells[0].strip()} goes backwards")
        if prev is not None and t + day == prev:
            raise TraceInvalid(path, lineno, f"time {cells[0].strip()} repeats the line before")
        prev = t + day
        if t0 is None:
            t0 = prev
        offsets.append(prev - t0)
        rtts.append(rtt)
    if len(offsets) < 2:
        raise TraceInvalid(path, None, "fewer than 2 probes: nothing to replay")
    if all(r is None for r in rtts):
        raise TraceInvalid(path, None, "every probe is lost: no RTT to replay")
    return Trace(path.name, tuple(offsets), tuple(rtts))


def load_trace(path: Path) -> Trace:
    """Read and check a trace file (:class:`TraceInvalid` for anything else)."""
    try:
        if not path.is_file():
            raise TraceInvalid(
                path, None, "no such trace file" if not path.exists() else "not a file"
            )
        if path.stat().st_size > MAX_TRACE_BYTES:
            raise TraceInvalid(path, None, f"larger than {MAX_TRACE_BYTES // 2**20} MiB")
        data = path.read_bytes()
    except OSError as exc:
        raise TraceInvalid(path, None, exc.strerror or str(exc)) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise TraceInvalid(path, data[: exc.start].count(b"\n") + 1, "not UTF-8 text") from None
    return parse_trace(text, path)


class Direction(Enum):
    UP = "up"
    """Ground station -> relay (setpoints, requests)."""
    DOWN = "down"
    """Relay -> ground station (responses, RELAY_STATUS)."""


@dataclass(frozen=True, slots=True)
class Probe:
    """One probe's effect: its interval, and its stall (or that it was lost)."""

    start: float
    end: float
    lost: bool
    stall_start: float = 0.0
    stall_s: float = 0.0
    direction: Direction = Direction.UP


class LinkModel:
    """The pure, seeded model of a trace: each datagram's delivery time, or None (dropped).

    Times are model seconds since the replay started (``start_s`` into the trace).
    """

    def __init__(self, trace: Trace, seed: int = 1, start_s: float = 0.0) -> None:
        if not 0.0 <= start_s < trace.duration_s:
            raise ValueError(f"start {start_s:g} s outside the trace (0 .. {trace.duration_s:g} s)")
        self.trace = trace
        self.seed = seed
        self.start_s = start_s
        self.one_way_s = trace.min_rtt_ms / 2000.0
        self._n = len(trace.offsets)
        self._period = trace.period_s
        self._duration = trace.duration_s
        self._cache: dict[int, Probe] = {}

    def probe(self, j: int) -> Probe:
        """Probe ``j`` of the looped trace (lap ``j // n``), drawn once from (seed, j)."""
        got = self._cache.get(j)
        if got is not None:
            return got
        lap, i = divmod(j, self._n)
        base = lap * self._duration
        start = base + self.trace.offsets[i]
        end = base + (self.trace.offsets[i + 1] if i + 1 < self._n else self._duration)
        rtt = self.trace.rtts_ms[i]
        if rtt is None:
            p = Probe(start, end, True)
        else:
            rng = random.Random(self.seed * 1_000_003 + j)
            excess = max(0.0, rtt - self.trace.min_rtt_ms) / 1000.0
            at = start + rng.random() * (end - start)
            d = Direction.UP if rng.random() < 0.5 else Direction.DOWN
            p = Probe(start, end, False, at, excess, d)
        if len(self._cache) > 4096:
            self._cache.clear()
        self._cache[j] = p
        return p

    def _index(self, g: float) -> int:
        """The probe whose interval holds trace time ``g`` (looped)."""
        lap = math.floor(g / self._duration)
        local = g - lap * self._duration
        i = max(0, bisect.bisect_right(self.trace.offsets, local) - 1)
        return lap * self._n + i

    def deliver_at(self, direction: Direction, t: float) -> float | None:
        """When a datagram sent at model time ``t`` arrives (model time), None = dropped."""
        g = self.start_s + t
        j = self._index(g)
        if self.probe(j).lost:
            return None
        release = g
        stalls = sorted(
            (p.stall_start, p.stall_start + p.stall_s)
            for k in range(j - LOOKBACK_PROBES, j + 1)
            if not (p := self.probe(k)).lost and p.direction == direction and p.stall_s > 0
        )
        for s, e in stalls:  # chained stalls: held until the last one covering it ends
            if s <= release < e:
                release = e
        return release - self.start_s + self.one_way_s

    def stalls(self, t0: float, t1: float) -> list[Probe]:
        """The probes with a stall or a loss between model times ``t0`` and ``t1`` (tests)."""
        j0, j1 = self._index(self.start_s + t0), self._index(self.start_s + t1)
        return [p for j in range(j0, j1 + 1) if (p := self.probe(j)).lost or p.stall_s > 0]


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, proxy: LinkProxy, direction: Direction) -> None:
        self.proxy = proxy
        self.direction = direction

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.proxy._received(self.direction, data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("link proxy %s: %s", self.direction.value, exc)


class _Lane:
    """One direction: a FIFO of (delivery time, datagram), pumped by one timer."""

    def __init__(self) -> None:
        self.queue: deque[tuple[float, bytes]] = deque()
        self.timer: asyncio.TimerHandle | None = None
        self.sent = 0
        self.dropped = 0
        self.held = 0
        """Datagrams delivered later than the base delay (held in a stall)."""


class LinkProxy:
    """UDP proxy on loopback between a ground station and ``relay``, playing ``model``.

    ``async with LinkProxy(model, relay) as proxy``: the ground station sends to
    ``proxy.address``; the relay sees every datagram come from the proxy's one upstream
    socket, and its answers go back to the last ground station address heard.
    """

    def __init__(self, model: LinkModel, relay: HostPort, host: str = "127.0.0.1", port: int = 0):
        self.model = model
        self.relay = relay
        self.host = host
        self.port = port
        self._front: asyncio.DatagramTransport | None = None
        self._back: asyncio.DatagramTransport | None = None
        self._gs: tuple[Any, ...] | None = None
        self._t0 = 0.0
        self.lanes = {Direction.UP: _Lane(), Direction.DOWN: _Lane()}

    @property
    def address(self) -> HostPort:
        assert self._front is not None, "the proxy is not running"
        host, port = self._front.get_extra_info("sockname")[:2]
        return HostPort(host=str(host), port=int(port))

    async def __aenter__(self) -> LinkProxy:
        loop = asyncio.get_running_loop()
        self._front, _ = await loop.create_datagram_endpoint(
            lambda: _Endpoint(self, Direction.UP), local_addr=(self.host, self.port)
        )
        try:
            self._back, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self, Direction.DOWN), remote_addr=self.relay.pair
            )
        except BaseException:
            self._front.close()
            raise
        self._t0 = loop.time()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for lane in self.lanes.values():
            if lane.timer is not None:
                lane.timer.cancel()
                lane.timer = None
            lane.queue.clear()
        for tr in (self._front, self._back):
            if tr is not None:
                tr.close()
        self._front = self._back = None

    def model_time(self) -> float:
        return asyncio.get_running_loop().time() - self._t0

    def _received(self, direction: Direction, data: bytes, addr: tuple[Any, ...]) -> None:
        if direction == Direction.UP:
            self._gs = addr
        lane = self.lanes[direction]
        t = self.model_time()
        at = self.model.deliver_at(direction, t)
        if at is None:
            lane.dropped += 1
            return
        if at > t + self.model.one_way_s + 1e-3:
            lane.held += 1
        if lane.queue and at < lane.queue[-1][0]:
            at = lane.queue[-1][0]  # never overtake (the model is monotonic; a guard)
        lane.queue.append((at, data))
        if lane.timer is None:
            self._arm(direction)

    def _arm(self, direction: Direction) -> None:
        lane = self.lanes[direction]
        loop = asyncio.get_running_loop()
        lane.timer = loop.call_at(self._t0 + lane.queue[0][0], self._pump, direction)

    def _pump(self, direction: Direction) -> None:
        lane = self.lanes[direction]
        lane.timer = None
        now = self.model_time()
        while lane.queue and lane.queue[0][0] <= now + 1e-4:
            _, data = lane.queue.popleft()
            self._forward(direction, data)
            lane.sent += 1
        if lane.queue:
            self._arm(direction)

    def _forward(self, direction: Direction, data: bytes) -> None:
        if direction == Direction.UP:
            if self._back is not None:
                self._back.sendto(data)
        elif self._front is not None and self._gs is not None:
            self._front.sendto(data, self._gs)

    def counts(self) -> dict[str, int]:
        """Datagrams sent on, dropped and held, per direction (for the log and tests)."""
        out: dict[str, int] = {}
        for d, lane in self.lanes.items():
            out |= {f"{d.value}_sent": lane.sent, f"{d.value}_dropped": lane.dropped}
            out[f"{d.value}_held"] = lane.held
        return out


def replay_model(path: Path, seed: int, start_s: float) -> LinkModel:
    """The model of the trace at ``path`` from ``start_s`` (:class:`TraceInvalid` if bad)."""
    trace = load_trace(path)
    if start_s >= trace.duration_s:
        raise TraceInvalid(
            path,
            None,
            f"--link-start {start_s:g} s is past the trace's end ({trace.duration_s:g} s)",
        )
    return LinkModel(trace, seed, start_s)


def describe(model: LinkModel) -> str:
    """One line for the operator: which trace, from where, what it holds."""
    tr = model.trace
    rtts = sorted(r for r in tr.rtts_ms if r is not None)
    p95 = rtts[min(len(rtts) - 1, round(0.95 * (len(rtts) - 1)))]
    return (
        f"replayed link: {tr.name} from {model.start_s:g} s of {tr.duration_s:.0f} s "
        f"(rtt min {tr.min_rtt_ms:.0f} ms, p95 {p95:.0f} ms, max {rtts[-1]:.0f} ms, "
        f"{100 * tr.lost_fraction():.1f} % lost; seed {model.seed})"
    )
