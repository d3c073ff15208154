"""The relay's counters, a latency histogram and their Prometheus text form."""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field

from shared.ids import RelayState

LATENCY_BUCKETS_S = (
    0.0001,
    0.0002,
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.02,
    0.05,
    0.1,
    0.25,
)
"""Upper bounds of the forwarding-latency histogram (UDP in -> serial write), seconds."""


class Histogram:
    def __init__(self, buckets: tuple[float, ...] = LATENCY_BUCKETS_S) -> None:
        self.buckets = buckets
        self.counts = [0] * (len(buckets) + 1)
        self.total = 0
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect.bisect_left(self.buckets, value)] += 1
        self.total += 1
        self.sum += value

    def lines(self, name: str) -> list[str]:
        out = []
        acc = 0
        for bound, n in zip(self.buckets, self.counts, strict=False):
            acc += n
            out.append(f'{name}_bucket{{le="{bound:g}"}} {acc}')
        out.append(f'{name}_bucket{{le="+Inf"}} {self.total}')
        out.append(f"{name}_sum {self.sum:.9f}")
        out.append(f"{name}_count {self.total}")
        return out


@dataclass
class Metrics:
    rx_accepted: int = 0
    rx_rejected: Counter[str] = field(default_factory=Counter)
    relay_commands: Counter[str] = field(default_factory=Counter)
    """Relay-level commands consumed (hello, join, ...)."""
    setpoints_held: int = 0
    """Ground-station SETPOINTs not forwarded because the watchdog had control."""
    serial_tx_frames: int = 0
    serial_rx_frames: int = 0
    serial_rx_rejected: Counter[str] = field(default_factory=Counter)
    serial_tx_dropped: Counter[str] = field(default_factory=Counter)
    serial_opens: int = 0
    failsafe_frames: int = 0
    downlink_frames: int = 0
    downlink_dropped: int = 0
    status_sent: int = 0
    sessions: int = 0
    """Sessions started (JOIN answered OK)."""
    joins_busy: int = 0
    """JOINs answered BUSY (another ground station's session holds the relay)."""
    downlink_unmatched: int = 0
    """Controller responses dropped: no request of the current session asked for them."""
    latency: Histogram = field(default_factory=Histogram)

    @property
    def rx_rejected_total(self) -> int:
        return sum(self.rx_rejected.values())


def _labelled(name: str, help_: str, kind: str, label: str, values: Counter[str]) -> list[str]:
    out = [f"# HELP {name} {help_}", f"# TYPE {name} {kind}"]
    for k in sorted(values):
        out.append(f'{name}{{{label}="{k}"}} {values[k]}')
    return out


def _one(name: str, help_: str, kind: str, value: float) -> list[str]:
    return [f"# HELP {name} {help_}", f"# TYPE {name} {kind}", f"{name} {value:g}"]


def render(
    m: Metrics,
    *,
    state: RelayState,
    serial_up: bool,
    uptime_s: float,
    failsafe_count: int,
    transitions: Counter[tuple[RelayState, RelayState]],
) -> str:
    """Prometheus text exposition format 0.0.4."""
    p = "quadlink_relay_"
    lines: list[str] = []
    lines += _one(p + "uptime_seconds", "Seconds since the relay started.", "gauge", uptime_s)
    lines += _one(p + "datagrams_accepted_total", "Datagrams accepted.", "counter", m.rx_accepted)
    lines += _labelled(
        p + "datagrams_rejected_total",
        "Datagrams dropped, by reason.",
        "counter",
        "reason",
        m.rx_rejected,
    )
    lines += _labelled(
        p + "relay_commands_total",
        "Relay-level commands consumed.",
        "counter",
        "cmd",
        m.relay_commands,
    )
    lines += _one(
        p + "setpoints_held_total",
        "Ground-station setpoints not forwarded while the watchdog had control.",
        "counter",
        m.setpoints_held,
    )
    frames = Counter({"uplink": m.serial_tx_frames, "downlink": m.serial_rx_frames})
    lines += _labelled(
        p + "serial_frames_total",
        "Frames written to (uplink) and read from (downlink) serial.",
        "counter",
        "direction",
        frames,
    )
    lines += _labelled(
        p + "serial_rx_rejected_total",
        "Bad frame candidates on the serial side, by reason.",
        "counter",
        "reason",
        m.serial_rx_rejected,
    )
    lines += _labelled(
        p + "serial_tx_dropped_total",
        "Frames not written to serial, by reason.",
        "counter",
        "reason",
        m.serial_tx_dropped,
    )
    lines += _one(
        p + "serial_opens_total", "Times the serial device opened.", "counter", m.serial_opens
    )
    lines += _one(p + "serial_up", "1 while the serial link is open.", "gauge", int(serial_up))
    lines += _one(
        p + "downlink_datagrams_total",
        "Serial frames sent back to the ground station.",
        "counter",
        m.downlink_frames,
    )
    lines += _one(p + "status_sent_total", "RELAY_STATUS datagrams sent.", "counter", m.status_sent)
    lines += _one(p + "failsafe_total", "Times the watchdog fired.", "counter", failsafe_count)
    lines += _one(
        p + "failsafe_frames_total",
        "Setpoints the relay wrote itself (failsafe and disarm).",
        "counter",
        m.failsafe_frames,
    )
    lines += _one(p + "sessions_total", "Sessions started (JOIN OK).", "counter", m.sessions)
    lines += _one(
        p + "joins_busy_total",
        "JOINs answered BUSY (another ground station holds the relay).",
        "counter",
        m.joins_busy,
    )
    lines += _one(
        p + "downlink_unmatched_total",
        "Controller responses no request of the current session asked for (dropped).",
        "counter",
        m.downlink_unmatched,
    )
    lines += [
        f"# HELP {p}state Relay state (0 WAITING, 1 LINKED, 2 FAILSAFE, 3 LANDED, 4 HOLD).",
        f"# TYPE {p}state gauge",
        f"{p}state {int(state)}",
    ]
    lines += [
        f"# HELP {p}state_transitions_total Watchdog transitions.",
        f"# TYPE {p}state_transitions_total counter",
    ]
    for (a, b), n in sorted(transitions.items()):
        lines.append(f'{p}state_transitions_total{{from="{a.name}",to="{b.name}"}} {n}')
    lines += [
        f"# HELP {p}forward_latency_seconds Datagram in to serial write.",
        f"# TYPE {p}forward_latency_seconds histogram",
    ]
    lines += m.latency.lines(p + "forward_latency_seconds")
    return "\n".join(lines) + "\n"
