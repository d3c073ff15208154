"""The link's part of the flight report: round trips, loss, silences and link holds.

Built from a flight log's last ``link`` record (:class:`groundstation.linkstats.LinkSnapshot`
as written once a second: whole-flight RTT percentiles, totals, the longest silence) and its
holds: the ``hold`` records (the relay's own hold report, once each hold is over: v3) or,
in a log without them, the runs of ``relay_status`` in state ``HOLD`` (stage 1 of protocol
v3's two-stage link loss, docs/LINK.md), timed from the first HOLD status to the first that
is not (to within the status period, 0.5 s). A v2 relay never holds: ``link holds: none``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from groundstation.linkstats import Hold


def _ms(v: Any) -> str:
    return "-" if not isinstance(v, int | float) else f"{v:.2f} ms"


def hold_summary(holds: list[Hold]) -> dict[str, Any]:
    """The holds of a flight as numbers (``report --json``)."""
    return {
        "count": len(holds),
        "longest_s": round(max((h.duration_s for h in holds), default=0.0), 2),
        "total_s": round(sum(h.duration_s for h in holds), 2),
        "resumed": sum(h.ended == "LINKED" for h in holds),
        "landed": sum(h.ended in ("FAILSAFE", "LANDED") for h in holds),
        "holds": [
            {"t": round(h.start_t, 2), "duration_s": round(h.duration_s, 2), "ended": h.ended}
            for h in holds
        ],
    }


def link_lines(link: Mapping[str, Any], holds: list[Hold], failsafes: int) -> list[str]:
    """The report's link lines."""
    if not link:
        return [f"  link: no statistics logged; relay failsafes {failsafes}", _holds_line(holds)]
    whole = "all_rtt_p50_ms" in link
    pre = "all_" if whole else ""  # older logs: only the window's figures
    rtt = f"rtt p50 {_ms(link.get(pre + 'rtt_p50_ms'))} p95 {_ms(link.get(pre + 'rtt_p95_ms'))}"
    if whole:
        rtt += f" p99 {_ms(link.get('all_rtt_p99_ms'))} max {_ms(link.get('all_rtt_max_ms'))}"
    out = [
        (
            f"  link: {rtt}, loss {link.get('loss_pct') or 0:.1f}% "
            f"({link.get('responses', 0)}/{link.get('requests', 0)} answered), "
            f"relay failsafes {failsafes}"
        )
    ]
    if whole:
        gap = link.get("all_longest_gap_s") or 0.0
        n = link.get("long_silences") or 0
        out.append(
            f"  link silences: longest {gap:.2f} s, {n} of 0.5 s or more (nothing heard from"
            " the relay)"
        )
    out.append(_holds_line(holds))
    return out


def _holds_line(holds: list[Hold]) -> str:
    s = hold_summary(holds)
    if not s["count"]:
        return "  link holds: none"
    return (
        f"  link holds: {s['count']}, longest {s['longest_s']:.1f} s, total "
        f"{s['total_s']:.1f} s; resumed {s['resumed']}, landed {s['landed']}"
    )
