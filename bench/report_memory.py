"""The memory `groundstation report` needs for a large log (it streams).

    .venv/bin/python bench/report_memory.py [--mb 40]

Writes a synthetic table flight with the real writer (bench/logreader.py's
``write_flight``: setpoint, attitude, quat, motors at 10 Hz, link at 1 Hz) until the log
is at least --mb MB, then runs the real `groundstation report LOG` and prints the log's
size, the command's peak RSS (``wait4``'s ru_maxrss) and its wall time; then the same for
a log a tenth of that size, so the growth with the log's size is plain. ``--tree DIR``
runs the report of another checkout (``git archive REV | tar -x -C DIR``) for a before /
after comparison.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from logreader import write_flight  # bench/logreader.py

GS = str(Path(sys.executable).parent / "groundstation")
MB_PER_MINUTE = 0.27
"""About what write_flight writes per simulated minute (measured once; only sizes it)."""


def measure(log: Path, tree: str | None) -> tuple[float, float]:
    """Peak RSS (MB) and wall time (s) of `groundstation report LOG`."""
    t0 = time.perf_counter()
    cmd = [GS, "report", str(log)]
    env = None
    if tree is not None:
        cmd = [
            sys.executable,
            "-c",
            "from groundstation.cli import main; main()",
            "report",
            str(log),
        ]
        env = dict(os.environ, PYTHONPATH=tree)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    assert proc.returncode == 0, proc.returncode
    return usage.ru_maxrss / 1024, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=40.0)
    ap.add_argument("--tree", help="run the report of this checkout instead (before/after)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for mb in (args.mb / 10, args.mb):
            folder = Path(tmp) / f"{mb:g}"
            log = write_flight(folder, mb / MB_PER_MINUTE)
            size = log.stat().st_size / 1e6
            rss, wall = measure(log, args.tree)
            print(f"log {size:6.1f} MB: report peak RSS {rss:6.1f} MB, {wall:5.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
