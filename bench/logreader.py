"""What validating every flight-log record costs: the validating reader against plain JSON.

    .venv/bin/python bench/logreader.py [--minutes 10] [--repeat 3]

Writes a synthetic table flight with the real writer (FlightLog: setpoint, attitude, quat,
motors at 10 Hz, link at 1 Hz, as a real flight logs them) into a temporary folder and
reads it back, side by side in the same run:
  * baseline: what the readers did before (json.loads per line, keep the dicts),
  * read_log: groundstation.logreader.read_log (depth check, JSON, one pydantic model per
    record type, t bounds),
and the flight report built on it (groundstation.report.analyse). Best of --repeat runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from groundstation.flightlog import FlightLog
from groundstation.logreader import read_log
from groundstation.report import analyse


def write_flight(folder: Path, minutes: float) -> Path:
    flog = FlightLog(folder, "bench")
    flog.write("start", mode="table", table="bench.csv", relay="127.0.0.1:1", sim=True)
    flog.event("armed", "controller confirmed (ARMED at 1000 ms)")
    for k in range(int(minutes * 60 * 10)):
        sp = {"angle_x": 1.0, "angle_y": -2.0, "angle_z": 0.0}
        flog.write("setpoint", seq=k, power=0.5, flags=1, source="table", row=k // 100, **sp)
        flog.write(
            "attitude", angle_x=1.1, angle_y=-1.9, angle_z=0.1, rate_x=0.1, rate_y=0, rate_z=0
        )
        flog.write("quat", w=1.0, x=0.0, y=0.0, z=0.0)
        flog.write("motors", m=[0.5, 0.51, 0.49, 0.5])
        if k % 10 == 0:
            flog.write("link", rtt_p50_ms=40.0, rtt_p95_ms=80.0, loss_pct=0.5, requests=k)
    flog.write("end", result="completed", exit_code=0)
    flog.close()
    return flog.path


def baseline(path: Path) -> list[dict[str, Any]]:
    out = []
    with path.open(encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
    return out


def best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="flight length (10)")
    ap.add_argument("--repeat", type=int, default=3, help="runs, best kept (3)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = write_flight(Path(tmp), args.minutes)
        n = len(baseline(path))
        size = path.stat().st_size / 2**20
        print(f"log: {args.minutes:g} min table flight, {n} records, {size:.1f} MiB")
        print(f"{'reader':32s} {'s':>7s} {'records/s':>11s}")
        for name, fn in (
            ("baseline (json.loads only)", lambda: baseline(path)),
            ("read_log (validating)", lambda: read_log(path)),
            ("analyse (read_log + report)", lambda: analyse(path)),
        ):
            s = best(fn, args.repeat)
            print(f"{name:32s} {s:7.2f} {n / s:11.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
