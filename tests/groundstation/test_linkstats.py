"""The windowed link statistics and the hold tracker, in virtual time (pure, no sockets)."""

from __future__ import annotations

from groundstation.linkstats import HoldTracker, LinkStats, percentile, quality_text


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_percentile_nearest_rank() -> None:
    assert percentile([], 50) is None
    assert percentile([1.0, 2.0, 3.0], 50) == 2.0
    assert percentile([float(i) for i in range(101)], 99) == 99.0


def test_rtt_and_loss_cover_the_last_30_s_only() -> None:
    clock = Clock()
    s = LinkStats(clock)
    for k in range(300):  # 30 s at 10 Hz: 50 ms, one in ten lost
        clock.t = k * 0.1
        s.sent()
        if k % 10 == 9:
            s.lost()
        else:
            s.answered(0.05)
        s.heard()
    snap = s.snapshot()
    assert snap.rtt_p50_ms == 50.0 and snap.loss_pct == 10.0 and snap.requests == 300
    assert snap.timeouts == 30 and snap.longest_gap_s is not None and snap.longest_gap_s < 0.2
    for k in range(300, 600):  # the next 30 s: 200 ms, nothing lost
        clock.t = k * 0.1
        s.sent()
        s.answered(0.2)
        s.heard()
    snap = s.snapshot()
    assert snap.rtt_p50_ms == 200.0 and snap.rtt_max_ms == 200.0 and snap.loss_pct == 0.0
    assert snap.timeouts == 30  # totals stay


def test_the_longest_silence_includes_the_current_one_and_ages_out() -> None:
    clock = Clock()
    s = LinkStats(clock)
    assert s.snapshot().longest_gap_s is None
    s.heard()
    clock.t = 1.3
    s.heard()  # a 1.3 s silence
    clock.t = 1.4
    s.heard()
    assert s.snapshot().longest_gap_s == 1.3
    clock.t = 3.4  # silent for 2 s now
    assert s.snapshot().longest_gap_s == 2.0 and s.silence_s() == 2.0
    s.heard()
    for k in range(1, 400):  # 40 s of 10 Hz: the old silences leave the window
        clock.t = 3.4 + k * 0.1
        s.heard()
    snap = s.snapshot()
    assert snap.longest_gap_s is not None and snap.longest_gap_s < 0.2
    assert s.longest_gap_total_s == 2.0
    assert "gap 0.1 s" in quality_text(snap)


def test_holds_from_relay_states() -> None:
    states = [(0.0, "LINKED"), (1.0, "HOLD"), (1.5, "HOLD"), (1.7, "LINKED")]
    states += [(5.0, "HOLD"), (8.0, "FAILSAFE"), (9.0, "HOLD")]
    tr = HoldTracker.from_states(states, end_t=9.5)
    assert [(h.start_t, round(h.duration_s, 2), h.ended) for h in tr.holds] == [
        (1.0, 0.7, "LINKED"),
        (5.0, 3.0, "FAILSAFE"),
        (9.0, 0.5, "end"),
    ]


def test_whole_flight_percentiles_and_long_silences() -> None:
    clock = Clock()
    s = LinkStats(clock)
    for k in range(100):
        clock.t = 100.0 * k
        s.answered(0.001 * (k + 1))  # 1 .. 100 ms, far apart: only the histogram keeps them
    s.heard()
    clock.t += 0.6
    s.heard()
    snap = s.snapshot()
    assert snap.rtt_p50_ms == 100.0  # the window holds only the last
    assert (snap.all_rtt_p50_ms, snap.all_rtt_p99_ms, snap.all_rtt_max_ms) == (51.0, 99.0, 100.0)
    assert snap.long_silences == 1 and snap.all_longest_gap_s == 0.6
