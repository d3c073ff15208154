"""The Betaflight preflight against real SITL flights of the same tables.

    .venv/bin/python bench/preflight_vs_sitl.py [--tables T1.csv T2.csv ...] [--runs 1]

For each table: ``groundstation check TABLE --sim --fc betaflight``'s flight model
(``groundstation/airframe.py``: Betaflight's ANGLE mode on quad-sim's 5-inch, lockstep)
and a real flight, ``groundstation fly TABLE --sim --fc betaflight`` (quad-sim + Betaflight
4.6 SITL + relay, real time: minutes; it waits for the machine-wide SITL lock). Compared
on the simulator's truth log: the highest height, the horizontal drift when the table
ends (the relay then lands a vehicle still in the air: ``landed`` in the table) and the
fastest touchdown. The bound on heights: within ±20 % or ±1 m of the SITL runs' mean;
and each SITL run within the preflight's band (the highest height with the hover 1 % off
either way, ±1 m): open-loop rows near hover integrate a 1 % throttle difference into
metres.

A table the preflight refuses (climbs away) is not flown: ``fly`` refuses it too.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from groundstation.airframe import model_for  # noqa: E402
from groundstation.preflight import preflight  # noqa: E402
from groundstation.tables import load_table  # noqa: E402

GS = str(ROOT / ".venv" / "bin" / "groundstation")
TABLES = (
    "tests/data/betaflight-short.csv",
    "tests/data/betaflight-flight.csv",
    "tests/data/betaflight-hover-high.csv",
    "tests/data/betaflight-hover-tilt.csv",
    "tables/square.csv",
)
GROUND_M = 0.005


def _records(path: Path) -> list[dict[str, Any]]:
    out = []
    for ln in path.read_text().splitlines():
        try:
            out.append(json.loads(ln))
        except ValueError:
            continue
    return out


def sitl_flight(table: Path, workdir: Path) -> dict[str, Any]:
    """Fly ``table`` for real; the truth log's highest height, drift at the table's end,
    fastest touchdown."""
    logs = workdir / "flights"
    r = subprocess.run(
        [GS, "fly", str(table), "--sim", "--fc", "betaflight", "--log", str(logs), "--no-plot"],
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, TMPDIR=str(workdir)),
    )
    flights = [p for p in logs.glob("*.jsonl") if not p.name.endswith("-truth.jsonl")]
    truths = list(logs.glob("*-truth.jsonl"))
    if not flights or not truths:
        tail = " | ".join(r.stderr.strip().splitlines()[-3:])
        return {"rc": r.returncode, "error": f"no flight/truth log (exit {r.returncode}): {tail}"}
    flight = flights[0]
    truth = _records(truths[0])
    log = _records(flight)
    # the end of the table on the ground station's clock -> the plant's (truth records
    # the ground station logged carry both)
    end_t = next(
        (e["t"] for e in log if e["type"] == "event" and e["name"] in ("landing", "disarmed")),
        None,
    )
    pairs = [(e["t"], e["sim_t"]) for e in log if e["type"] == "truth"]
    drift = math.nan
    if end_t is not None and pairs:
        _, sim_end = min(pairs, key=lambda p: abs(p[0] - end_t))
        at = min(truth, key=lambda t: abs(t["t"] - sim_end))
        drift = math.hypot(at["pos"][0], at["pos"][1])
    top = max(t["pos"][2] for t in truth)
    touchdown = 0.0
    for a, b in itertools.pairwise(truth):
        if a["pos"][2] > GROUND_M >= b["pos"][2]:
            touchdown = max(touchdown, -a["vel"][2])
    landed = any(e["type"] == "event" and e["name"] == "landing" for e in log)
    return {
        "rc": r.returncode,
        "top": top,
        "drift": drift,
        "touchdown": touchdown,
        "landed": landed,
        "final": truth[-1]["pos"][2],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tables", nargs="*", default=list(TABLES))
    ap.add_argument("--runs", type=int, default=1, help="SITL flights per table")
    args = ap.parse_args()
    model = model_for("betaflight")
    print(f"{'table':28s} {'':6s} {'highest m':>9s} {'drift m':>8s} {'touchdown m/s':>13s}  notes")
    for name in args.tables:
        path = ROOT / name
        pre = preflight(load_table(path), 0, model)
        band = pre.height_range_m or (pre.max_height_m, pre.max_height_m)
        note = f"band {band[0]:.1f}-{band[1]:.1f} m (hover ±1 %)"
        if pre.landed_by_relay:
            note += ", landed by the relay"
        if pre.climbs_away:
            note = "REFUSED (climbs away): not flown"
        print(
            f"{path.name:28s} {'model':6s} {pre.max_height_m:9.2f} {pre.drift_m:8.2f}"
            f" {pre.touchdown_mps:13.2f}  {note}"
        )
        if pre.climbs_away:
            continue
        runs = []
        for k in range(args.runs):
            with tempfile.TemporaryDirectory(prefix="pf-vs-sitl-") as d:
                s = sitl_flight(path, Path(d))
            if "error" in s:
                print(f"{'':28s} {'SITL' + str(k + 1):6s} {s['error']}")
                continue
            runs.append(s)
            inside = band[0] - 1.0 <= s["top"] <= band[1] + 1.0
            print(
                f"{'':28s} {'SITL' + str(k + 1):6s} {s['top']:9.2f} {s['drift']:8.2f}"
                f" {s['touchdown']:13.2f}  {'in' if inside else 'OUTSIDE'} the band"
                f"{', landed by the relay' if s['landed'] else ''}, exit {s['rc']}"
            )
        if runs:
            top = sum(s["top"] for s in runs) / len(runs)
            drift = sum(s["drift"] for s in runs) / len(runs)
            td = sum(s["touchdown"] for s in runs) / len(runs)
            dh = pre.max_height_m - top
            ok = abs(dh) <= 1.0 or abs(dh) <= 0.2 * top
            lo, hi = min(s["top"] for s in runs), max(s["top"] for s in runs)
            print(
                f"{'':28s} {'mean':6s} {top:9.2f} {drift:8.2f} {td:13.2f}  model height"
                f" {dh:+.2f} m ({100 * dh / top:+.0f} %) {'within' if ok else 'OUTSIDE'}"
                f" ±20 % / ±1 m; SITL runs {lo:.2f}..{hi:.2f} m"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
