"""The link, measured: round trips, losses and silences over the last 30 s (pure, clocked).

:class:`LinkStats` is what :class:`groundstation.client.LinkClient` keeps (``client.stats``)
and what ``groundstation link-test`` measures with. It is fed by the client:

* :meth:`LinkStats.sent` for every request, :meth:`LinkStats.answered` with its round-trip
  time when the response came, :meth:`LinkStats.lost` when it timed out;
* :meth:`LinkStats.heard` for every datagram of the session that was accepted (responses and
  RELAY_STATUS, which the relay sends twice a second): the gaps between them are the link's
  *silences* as the ground station sees them.

:meth:`LinkStats.snapshot` gives totals since the start and, over the last :data:`WINDOW_S`
seconds, the RTT percentiles (p50 / p95 / p99 / max), the loss (the share of the requests
that ended in the window without an answer) and the longest silence (the current one
included). No wire change: everything is measured with what the protocol already carries.

The clock is injected (the event loop's in the client, a virtual one in tests); nothing here
does I/O or sleeps.

:class:`HoldTracker` turns relay states into link holds (stage 1 of the two-stage link loss
of protocol v3: RelayState HOLD) with their durations, for the report and the screen.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from shared.defaults import LINK_TIMEOUT_S

WINDOW_S = 30.0
"""The window of the windowed statistics (the progress line, the dashboard, the log)."""
GAP_MIN_S = 0.1
"""Silences shorter than this are not kept (datagrams arrive ~30 per second in a flight)."""
HOLD_STATE = "HOLD"
"""RELAY_STATUS state name of a link hold (RelayState 4, protocol v3 sessions only)."""


def percentile(values: list[float], q: float) -> float | None:
    """Nearest-rank percentile of ``values`` (None when empty)."""
    if not values:
        return None
    s = sorted(values)
    k = max(0, min(len(s) - 1, round(q / 100.0 * (len(s) - 1))))
    return s[k]


def _ms(v: float | None) -> float | None:
    return None if v is None else round(v, 2)


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    """The link now: windowed figures (``rtt_*``, ``loss_pct``, ``longest_gap_s``) and totals."""

    rtt_p50_ms: float | None
    rtt_p95_ms: float | None
    loss_pct: float
    requests: int
    responses: int
    timeouts: int
    rtt_p99_ms: float | None = None
    rtt_max_ms: float | None = None
    longest_gap_s: float | None = None
    """The longest silence in the window (None: nothing heard yet)."""
    window_s: float = WINDOW_S
    all_rtt_p50_ms: float | None = None
    all_rtt_p95_ms: float | None = None
    all_rtt_p99_ms: float | None = None
    all_rtt_max_ms: float | None = None
    """RTT percentiles since the start (1 ms resolution)."""
    all_longest_gap_s: float = 0.0
    """The longest silence since the start."""
    long_silences: int = 0
    """Silences of at least ``link_timeout`` (0.5 s) since the start: each one would have
    been a hold of the relay if it had been a gap of the setpoint direction too."""


class LinkStats:
    """Round trips, losses and silences: totals, and figures over the last ``window_s``."""

    def __init__(self, clock: Callable[[], float], window_s: float = WINDOW_S) -> None:
        self._clock = clock
        self.window_s = window_s
        self.requests = 0
        self.responses = 0
        self.timeouts = 0
        self._outcomes: deque[tuple[float, float | None]] = deque()  # (when, rtt s | None)
        self._gaps: deque[tuple[float, float]] = deque()  # (end, length s), >= GAP_MIN_S
        self._last_heard: float | None = None
        self.longest_gap_total_s = 0.0
        """The longest silence since the start (between two datagrams of the session)."""
        self.long_silences = 0
        self._all_ms: Counter[int] = Counter()  # whole-flight RTT histogram, 1 ms bins

    def _trim(self, now: float) -> None:
        edge = now - self.window_s
        while self._outcomes and self._outcomes[0][0] < edge:
            self._outcomes.popleft()
        while self._gaps and self._gaps[0][0] < edge:
            self._gaps.popleft()

    def sent(self) -> None:
        self.requests += 1

    def answered(self, rtt_s: float) -> None:
        self.responses += 1
        self._all_ms[round(rtt_s * 1000.0)] += 1
        now = self._clock()
        self._outcomes.append((now, rtt_s))
        self._trim(now)

    def lost(self) -> None:
        self.timeouts += 1
        now = self._clock()
        self._outcomes.append((now, None))
        self._trim(now)

    def heard(self) -> None:
        """A datagram of the session arrived (a response or a RELAY_STATUS)."""
        now = self._clock()
        if self._last_heard is not None:
            gap = now - self._last_heard
            if gap >= GAP_MIN_S:
                self._gaps.append((now, gap))
                self.longest_gap_total_s = max(self.longest_gap_total_s, gap)
                self.long_silences += gap >= LINK_TIMEOUT_S
        self._last_heard = now
        self._trim(now)

    def silence_s(self) -> float | None:
        """How long nothing has been heard (None: nothing heard yet)."""
        return None if self._last_heard is None else self._clock() - self._last_heard

    def snapshot(self) -> LinkSnapshot:
        now = self._clock()
        self._trim(now)
        rtts = [r * 1000.0 for _, r in self._outcomes if r is not None]
        n = len(self._outcomes)
        loss = 100.0 * (n - len(rtts)) / n if n else 0.0
        gap: float | None = None
        if self._last_heard is not None:
            gap = max([now - self._last_heard, *(g for _, g in self._gaps)])
        return LinkSnapshot(
            rtt_p50_ms=_ms(percentile(rtts, 50)),
            rtt_p95_ms=_ms(percentile(rtts, 95)),
            loss_pct=round(loss, 1),
            requests=self.requests,
            responses=self.responses,
            timeouts=self.timeouts,
            rtt_p99_ms=_ms(percentile(rtts, 99)),
            rtt_max_ms=_ms(max(rtts) if rtts else None),
            longest_gap_s=None if gap is None else round(gap, 3),
            window_s=self.window_s,
            all_rtt_p50_ms=self._all_percentile(50),
            all_rtt_p95_ms=self._all_percentile(95),
            all_rtt_p99_ms=self._all_percentile(99),
            all_rtt_max_ms=float(max(self._all_ms)) if self._all_ms else None,
            all_longest_gap_s=round(self.longest_gap_total_s, 3),
            long_silences=self.long_silences,
        )

    def _all_percentile(self, q: float) -> float | None:
        """Nearest-rank percentile of every RTT since the start, from the histogram."""
        n = sum(self._all_ms.values())
        if not n:
            return None
        k = max(0, min(n - 1, round(q / 100.0 * (n - 1))))
        seen = 0
        for ms in sorted(self._all_ms):
            seen += self._all_ms[ms]
            if seen > k:
                return float(ms)
        raise AssertionError("unreachable")


def quality_text(snap: LinkSnapshot) -> str:
    """The link's quality in one short phrase: ``rtt 56/250 ms loss 1% gap 0.4 s``."""

    def f0(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f}"

    gap = "-" if snap.longest_gap_s is None else f"{snap.longest_gap_s:.1f}"
    return (
        f"rtt {f0(snap.rtt_p50_ms)}/{f0(snap.rtt_p95_ms)} ms loss {snap.loss_pct:.0f}% gap {gap} s"
    )


@dataclass(frozen=True, slots=True)
class Hold:
    """One link hold: from the first HOLD status to the first status that was not HOLD."""

    start_t: float
    duration_s: float
    ended: str
    """The state that ended it (``LINKED`` = resumed, ``FAILSAFE`` = stage 2), or ``end``."""


class HoldTracker:
    """Link holds from a sequence of (time, relay state name); pure."""

    def __init__(self) -> None:
        self.holds: list[Hold] = []
        self._since: float | None = None

    @property
    def holding_since(self) -> float | None:
        return self._since

    def state(self, t: float, name: str) -> Hold | None:
        """A relay status at ``t``; the hold it ended, if it ended one."""
        if name == HOLD_STATE:
            if self._since is None:
                self._since = t
            return None
        if self._since is None:
            return None
        hold = Hold(self._since, t - self._since, name)
        self.holds.append(hold)
        self._since = None
        return hold

    def finish(self, t: float) -> Hold | None:
        """The end of the record: a hold still open ends here."""
        return self.state(t, "end")

    @classmethod
    def from_states(cls, states: Iterable[tuple[float, str]], end_t: float) -> HoldTracker:
        tracker = cls()
        for t, name in states:
            tracker.state(t, name)
        tracker.finish(end_t)
        return tracker
