"""``groundstation plot LOG``: one PNG per flight log, drawn with matplotlib (Agg).

Panels: setpoint vs measured angle for X, Y and Z; power and the four motors;
height and vertical speed (the controller's estimate; after a ``--sim`` flight
also the simulator's truth from the ``LOG-truth.jsonl`` beside the log, aligned
on the log's ``truth`` records, else at the controller's ARMED time); link round trip
(p50/p95), loss and the longest silence (30 s window). Failsafe spans (event "failsafe"
to "control_back" / "landed" / end) are shaded orange, abort spans ("abort" to end) red,
in every panel.
"""

from __future__ import annotations

import bisect
import json
import re
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from groundstation.logreader import read_log
from shared.extras import require

FAILSAFE_END = frozenset({"control_back", "landed"})
ALIGN_WINDOW_S = 2.0
"""Truth records within this much simulator time of a sample align it (see _aligner)."""
PLOT_MAX_ABS = 1e6
"""A value beyond this is no measurement of anything a flight log holds (angles, heights,
motors, round trips are far below; the decoder's ranges, shared/ranges.py, are <= 20,000):
it is left out of the picture (a gap), never drawn, so an axis cannot overflow."""


def plottable(v: object) -> float | None:
    """``v`` as a float to draw, or None (not a number, not finite, beyond PLOT_MAX_ABS)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if abs(f) <= PLOT_MAX_ABS else None  # NaN fails the comparison too


def spans(records: list[dict[str, Any]]) -> tuple[list[tuple[float, float]], ...]:
    """(failsafe spans, abort spans) in flight seconds."""
    end_t = max((float(r.get("t", 0.0)) for r in records), default=0.0)
    fs: list[tuple[float, float]] = []
    ab: list[tuple[float, float]] = []
    fs_start: float | None = None
    ab_start: float | None = None
    for r in records:
        if r.get("type") != "event":
            continue
        name, t = r.get("name"), float(r.get("t", 0.0))
        if name == "failsafe" and fs_start is None:
            fs_start = t
        elif name in FAILSAFE_END and fs_start is not None:
            fs.append((fs_start, t))
            fs_start = None
        elif name == "abort" and ab_start is None:
            ab_start = t
    if fs_start is not None:
        fs.append((fs_start, end_t))
    if ab_start is not None:
        ab.append((ab_start, end_t))
    return fs, ab


def truth_offsets(records: list[dict[str, Any]]) -> list[tuple[float, float]]:
    """(simulator time, simulator time - flight time) of each ``truth`` record, by sim time.

    A ``truth`` record is the truth log's newest line when the ground station read it
    (every 0.2 s): its flight ``t`` is at most one read period after its ``sim_t``.
    """
    out: list[tuple[float, float]] = []
    for r in records:
        st, t = r.get("sim_t"), r.get("t")
        if r.get("type") == "truth" and isinstance(st, int | float) and isinstance(t, int | float):
            out.append((float(st), float(st) - float(t)))
    out.sort()
    return out


def _aligner(records: list[dict[str, Any]]) -> Callable[[float], float] | None:
    """Simulator time -> flight time, or None when the log cannot line them up.

    From the ``truth`` records (the simulator's clock as the ground station read it, both
    backends; the least-delayed read within ALIGN_WINDOW_S of a sample wins, so a plant
    that slipped its clock mid-flight stays aligned), else from the "armed" event's
    ``ARMED at N ms`` (the project's controller only: its checker counts the truth log's
    clock; Betaflight's ARMED entries count the relay's, which drew the truth ~1.4 s late).
    """
    offs = truth_offsets(records)
    if offs:
        keys = [k for k, _ in offs]

        def from_truth(sim_t: float) -> float:
            lo = bisect.bisect_left(keys, sim_t - ALIGN_WINDOW_S)
            hi = bisect.bisect_right(keys, sim_t + ALIGN_WINDOW_S)
            near = offs[lo:hi] or [offs[min(lo, len(offs) - 1)]]
            return sim_t - max(o for _, o in near)

        return from_truth
    for r in records:
        m = re.search(r"ARMED at (\d+) ms", str(r.get("detail", "")))
        if r.get("type") == "event" and r.get("name") == "armed" and m:
            offset = int(m.group(1)) / 1000.0 - float(r.get("t", 0.0))
            return lambda sim_t: sim_t - offset
    return None


def truth_height(
    log: Path, records: list[dict[str, Any]]
) -> tuple[list[float], list[float], list[float]] | None:
    """(flight t, true z, true vz) from the truth log beside ``log``, or None.

    The truth log counts the simulator's time; :func:`_aligner` maps it to flight time.
    """
    truth = log.with_name(log.stem + "-truth.jsonl")
    if not truth.exists():
        return None
    align = _aligner(records)
    if align is None:
        return None
    ts: list[float] = []
    zs: list[float] = []
    vs: list[float] = []
    with truth.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
                t, z, vz = float(rec["t"]), float(rec["pos"][2]), float(rec["vel"][2])
            except (ValueError, KeyError, TypeError, IndexError, OverflowError):
                continue
            if plottable(t) is None or plottable(z) is None or plottable(vz) is None:
                continue
            ts.append(align(t))
            zs.append(z)
            vs.append(vz)
    return ts, zs, vs


def plot_log(log: Path, out: Path | None = None) -> Path:
    """Draw ``log``; returns the PNG path (default: the log's name with ``.png``).

    The log is validated first: :class:`~groundstation.logreader.LogInvalid` for
    anything that is not a flight log.
    """
    records = read_log(log)
    matplotlib = require("matplotlib")
    matplotlib.use("Agg")
    plt = require("matplotlib.pyplot")
    out = out or log.with_suffix(".png")
    series: dict[str, list[tuple[float, Any]]] = defaultdict(list)
    for r in records:
        series[r["type"]].append((float(r.get("t", 0.0)), r))
    fig, axes = plt.subplots(6, 1, figsize=(11, 15.5), sharex=True)
    title = next((r for r in records if r["type"] == "start"), {})
    fig.suptitle(
        f"{log.name}  ({title.get('mode', '?')}"
        + (f", {title.get('table')}" if title.get("table") else "")
        + ")"
    )

    def xy(kind: str, field: str) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for t, r in series.get(kind, []):
            v = plottable(r.get(field))
            if v is not None:
                xs.append(t)
                ys.append(v)
        return xs, ys

    for ax, axis in zip(axes[:3], ("angle_x", "angle_y", "angle_z"), strict=True):
        ax.step(*xy("setpoint", axis), where="post", label="setpoint", color="black", lw=1.2)
        ax.plot(*xy("attitude", axis), label="measured", color="tab:blue", lw=1.0)
        ax.set_ylabel(f"{axis} (deg)")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)

    ax = axes[3]
    ts, ps = xy("setpoint", "power")
    ax.step(ts, ps, where="post", label="power setpoint", color="black", lw=1.2)
    for i in range(4):
        pts = [
            (t, plottable(r["m"][i]))
            for t, r in series.get("motors", [])
            if len(r.get("m") or []) == 4
        ]
        mt = [t for t, v in pts if v is not None]
        mv = [v for _, v in pts if v is not None]
        ax.plot(mt, mv, label=f"motor {i + 1}", lw=0.8)
    ax.set_ylabel("power / motors (0..1)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="upper right", fontsize=8, ncol=5)
    ax.grid(alpha=0.3)

    ax = axes[4]
    ax.plot(*xy("vertical", "height"), label="height (estimate)", color="tab:blue", lw=1.2)
    ax.plot(*xy("vertical", "vz"), label="vertical speed (estimate)", color="tab:orange", lw=1.0)
    truth = truth_height(log, records)
    if truth is not None:
        tt, tz, tv = truth
        ax.plot(tt, tz, label="height (simulator truth)", color="tab:blue", ls=":", lw=1.2)
        ax.plot(tt, tv, label="vertical speed (truth)", color="tab:orange", ls=":", lw=1.0)
    ax.set_ylabel("height (m) / vertical speed (m/s)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax.grid(alpha=0.3)

    ax = axes[5]
    ax.plot(*xy("link", "rtt_p50_ms"), label="rtt p50", color="tab:green")
    ax.plot(*xy("link", "rtt_p95_ms"), label="rtt p95", color="tab:olive")
    gx, gy = xy("link", "longest_gap_s")
    ax.plot(gx, [g * 1000.0 for g in gy], label="longest silence", color="tab:purple", lw=0.8)
    ax.set_ylabel("round trip / silence (ms)")
    ax2 = ax.twinx()
    ax2.plot(*xy("link", "loss_pct"), label="loss", color="tab:red", ls="--")
    ax2.set_ylabel("loss (%)")
    ax2.set_ylim(0, 100)
    ax.legend(loc="upper left", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_xlabel("flight time (s)")

    fs, ab = spans(records)
    for a in axes:
        for t0, t1 in fs:
            a.axvspan(t0, t1, color="orange", alpha=0.25, lw=0)
        for t0, t1 in ab:
            a.axvspan(t0, t1, color="red", alpha=0.15, lw=0)
    if fs or ab:
        axes[0].text(
            0.01, 0.9, "orange: relay failsafe, red: abort", transform=axes[0].transAxes, fontsize=8
        )
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
