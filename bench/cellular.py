"""A 100 s table flown over a replayed cellular link, window after window of a trace.

    .venv/bin/python bench/cellular.py tests/data/lte/lab-2025-03-18-lte-rtt.csv
        [--table tables/hover-tilts-100s.csv] [--windows N] [--seed 1] [--json out.json]

Real time, real programs: each window is ``groundstation fly TABLE --sim --link TRACE
--link-start S`` (quad-sim + a real relay on loopback, the replayed link of
``groundstation/linkreplay.py`` in between), run in this process one after the other, with
the windows' starts spread over the whole trace; one more flight of the same table and seed
without impairment is the reference. Per window: whether the flight completed (or aborted,
and why), link holds (relay state HOLD: protocol v3 relays only), stage-2 events (relay
FAILSAFE), the gaps between setpoints as they left the replayed link towards the relay
(p50 / p95 / p99 / max, and how many reached link_timeout; with a table played on the
relay, v3, the gaps between its HEARTBEATs, the supervision the relay holds on), and the
attitude tracking error (rms over angle_x and angle_y) against the reference flight.
Holds and stage-2 events are counted by the relay's own counters in its statuses
(``hold_count``, ``failsafe_count``): one shorter than the status period shows in no
status's state. About 110 s per window.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any, ClassVar

from groundstation import cli
from groundstation import session as session_mod
from groundstation.linkreplay import Direction, LinkProxy, load_trace
from groundstation.linkstats import percentile
from groundstation.report import analyse
from shared.defaults import LINK_TIMEOUT_S
from shared.envelope import ENVELOPE_OVERHEAD_BYTES
from shared.frame import FrameError, decode_frame
from shared.ids import Cmd

OBSERVED = frozenset({Cmd.SETPOINT, Cmd.SETPOINT_V, Cmd.HEARTBEAT})
"""Uplink commands whose gaps are measured: the setpoints, or with a table played on the
relay (v3) its supervision, the HEARTBEATs (a sealed datagram is the frame's bytes, then
the envelope's counter and tag)."""
FLIGHT_S = 105.0
"""The table (100 s), its arming second and the set-up: the trace a window uses."""


class ObservedProxy(LinkProxy):
    """The replayed link, noting when each setpoint left it towards the relay."""

    deliveries: ClassVar[list[float]] = []

    def _forward(self, direction: Direction, data: bytes) -> None:
        if direction == Direction.UP and _cmd(data) in OBSERVED:
            ObservedProxy.deliveries.append(self.model_time())
        super()._forward(direction, data)


def _cmd(datagram: bytes) -> int | None:
    try:
        return decode_frame(datagram[:-ENVELOPE_OVERHEAD_BYTES]).cmd
    except FrameError:
        return None


def _fly(argv: list[str], logdir: Path) -> tuple[int, dict[str, Any], str]:
    before = set(logdir.glob("*.jsonl"))
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = cli.main(argv)
    new = sorted(p for p in set(logdir.glob("*.jsonl")) - before if not p.stem.endswith("-truth"))
    if not new:
        return code, {}, out.getvalue()
    rep = analyse(new[-1], new[-1].with_name(new[-1].stem + "-truth.jsonl"))
    counts = _relay_counts(new[-1])
    return code, rep.as_dict() | {"_holds": rep.holds} | counts, out.getvalue()


def _relay_counts(log: Path) -> dict[str, int]:
    """Stage-2 events and holds by the relay's own counters (RELAY_STATUS failsafe_count,
    v3 hold_count): a FAILSAFE or a hold shorter than the status period (0.5 s) never shows
    as a state in a status, but it counts."""
    fs: list[int] = []
    hc: list[int] = []
    for line in log.read_text(encoding="utf-8").splitlines():
        rec = json.loads(line)
        if rec.get("type") != "relay_status":
            continue
        if isinstance(rec.get("failsafe_count"), int):
            fs.append(rec["failsafe_count"])
        if isinstance(rec.get("hold_count"), int):
            hc.append(rec["hold_count"])
    return {
        "relay_failsafes": max(fs) - min(fs) if fs else 0,
        "relay_holds": max(hc) - min(hc) if hc else 0,
    }


def _rms(rep: dict[str, Any]) -> float | None:
    tr = rep.get("tracking", {})
    vals = [tr.get(a, {}).get("rms_deg") for a in ("angle_x", "angle_y")]
    if any(v is None for v in vals):
        return None
    return math.sqrt(sum(v * v for v in vals) / 2)


def _gaps(times: list[float]) -> dict[str, float | int | None]:
    gaps = [b - a for a, b in itertools.pairwise(times)]
    ms = [g * 1000 for g in gaps]
    return {
        "p50_ms": percentile(ms, 50),
        "p95_ms": percentile(ms, 95),
        "p99_ms": percentile(ms, 99),
        "max_ms": max(ms) if ms else None,
        "over_link_timeout": sum(g >= LINK_TIMEOUT_S for g in gaps),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trace", type=Path, help="RTT trace (time,rtt_ms), e.g. tests/data/lte/*.csv")
    ap.add_argument("--table", type=Path, default=Path("tables/hover-tilts-100s.csv"))
    ap.add_argument("--windows", type=int, help="how many windows (default: the whole trace)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write every number here too")
    ap.add_argument("--only", type=int, nargs="+", metavar="K", help="fly only these windows")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the flight logs here")
    args = ap.parse_args()
    trace = load_trace(args.trace)  # TraceInvalid: FILE:LINE
    n = args.windows or max(1, math.floor(trace.duration_s / FLIGHT_S))
    stride = (trace.duration_s - FLIGHT_S) / max(1, n - 1) if n > 1 else 0.0
    starts = [round(k * stride, 1) for k in range(n)]
    session_mod.LinkProxy = ObservedProxy  # type: ignore[attr-defined]  # notes setpoints
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="cellular-") as tmp:
        logdir = args.keep if args.keep is not None else Path(tmp)
        logdir.mkdir(parents=True, exist_ok=True)
        base = ["fly", str(args.table), "--sim", "--seed", str(args.seed)]
        base += ["--log", str(logdir), "--no-plot"]
        code, ref, _ = _fly(base, logdir)
        ref_rms = _rms(ref)
        print(f"reference (no impairment): exit {code}, tracking rms {ref_rms}", flush=True)
        print(
            "window start_s  result     holds  stage2  sp_gap p50/p95/p99/max ms  "
            ">=0.5s  rms_deg (ref)",
            flush=True,
        )
        for k, start in enumerate(starts):
            if args.only is not None and k not in args.only:
                continue
            ObservedProxy.deliveries = []
            argv = [*base, "--link", str(args.trace), "--link-start", str(start)]
            code, rep, text = _fly(argv, logdir)
            gaps = _gaps(ObservedProxy.deliveries)
            why = ""
            if code != 0:
                lines = [ln for ln in text.splitlines() if "aborted" in ln or "error" in ln]
                tail = text.strip().splitlines()
                why = lines[-1] if lines else (tail[-1] if tail else "")
            row = {
                "window": k,
                "start_s": start,
                "exit": code,
                "result": rep.get("result", "?"),
                "why": why,
                "holds": max(len(rep.get("_holds", [])), rep.get("relay_holds", 0)),
                "hold_longest_s": max((h.duration_s for h in rep.get("_holds", [])), default=0.0),
                "stage2": max(rep.get("failsafes", 0), rep.get("relay_failsafes", 0)),
                "setpoint_gaps": gaps,
                "rms_deg": _rms(rep),
                "link": rep.get("link", {}),
            }
            results.append(row)

            def f(v: Any) -> str:
                return "-" if v is None else f"{v:.0f}"

            print(
                f"{k:6d} {start:7.0f}  {row['result']:9s}  {row['holds']:5d}  {row['stage2']:6d}  "
                f"{f(gaps['p50_ms'])}/{f(gaps['p95_ms'])}/{f(gaps['p99_ms'])}/{f(gaps['max_ms'])}"
                f"{'':14s}{gaps['over_link_timeout']:6d}  {row['rms_deg'] or 0:.2f} "
                f"({ref_rms or 0:.2f}) {why}",
                flush=True,
            )
    done = sum(r["exit"] == 0 for r in results)
    stage2 = sum(r["stage2"] for r in results)
    holds = sum(r["holds"] for r in results)
    print(
        f"\n{done}/{len(results)} flights completed, {len(results) - done} aborted; "
        f"{holds} holds, {stage2} stage-2 events; "
        f"setpoint gaps >= {LINK_TIMEOUT_S:g} s: "
        f"{sum(r['setpoint_gaps']['over_link_timeout'] for r in results)}; "
        f"worst setpoint gap {max((r['setpoint_gaps']['max_ms'] or 0) for r in results):.0f} ms",
        flush=True,
    )
    rms = [r["rms_deg"] for r in results if r["rms_deg"] is not None]
    if rms:
        mean = sum(rms) / len(rms)
        print(f"tracking rms (x/y): mean {mean:.2f} deg over the windows, reference {ref_rms}")
    if args.json is not None:
        doc = {"reference_rms_deg": ref_rms, "windows": results}
        args.json.write_text(json.dumps(doc, indent=1))
    return 0 if done == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
