"""A keyboard flight over a replayed cellular link: does it fly 60 s without an abort?

    .venv/bin/python bench/keyboard_link.py tests/data/lte/lab-2025-03-18-lte-rtt.csv
        [--seconds 60] [--link-start S] [--seed 1]

Runs ``groundstation joystick --keyboard --sim --link TRACE`` with its stdin on a real pty
and types what a pilot would: ``t`` (arm), then ``w``/``s`` to hold about 3 m (one or two
2.5 % steps around the 50 % hover of the simulated X525, on the simulator's truth height
as the flight log has it), a small tilt every 3 s, then Ctrl-C (land) after ``--seconds``
armed. The flight log says the rest: whether the relay went to FAILSAFE or the
ground station aborted before the pilot's Ctrl-C, the link holds, the longest silence and the
round trips. The pilot reads a height up to ~1.2 s old (the log is flushed once a second), so
it bobs a few metres about 3 m: the check is the link, not the piloting.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
from pathlib import Path
from typing import Any

from groundstation.report import analyse

GS = str(Path(sys.executable).parent / "groundstation")
HOVER_PRESSES = 20
"""``w`` presses to the hover: 20 x 2.5 % = 50 % (keyboard.POWER_STEPS: 32 presses to 0.8)."""
HOLD_M = 3.0


def _truth(logs: Path) -> tuple[float, float]:
    """The newest ``truth`` record (height, vz) in the flight log being written."""
    found = [p for p in logs.glob("*.jsonl") if not p.stem.endswith("-truth")]
    if not found:
        return 0.0, 0.0
    for line in reversed(found[0].read_text(encoding="utf-8").splitlines()):
        if '"type":"truth"' in line.replace(" ", ""):
            rec = json.loads(line)
            return float(rec["height"]), float(rec["vz"])
    return 0.0, 0.0


async def _expect(stream: asyncio.StreamReader, needle: str, timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):
        while True:
            line = (await stream.readline()).decode(errors="replace")
            if not line:
                raise EOFError(f"exited before {needle!r}")
            if needle in line:
                return


async def fly(trace: Path, seconds: float, start: float, seed: int, tmp: Path) -> dict[str, Any]:
    master, slave = os.openpty()
    logs = tmp / "logs"
    proc = await asyncio.create_subprocess_exec(
        GS, "joystick", "--keyboard", "--sim", "--seed", str(seed), "--link", str(trace),
        "--link-start", str(start), "--log", str(logs), "--no-plot",
        stdin=slave, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    os.close(slave)
    assert proc.stderr is not None and proc.stdout is not None
    errs: list[str] = []

    def keys(text: str) -> None:
        os.write(master, text.encode())

    try:
        await _expect(proc.stderr, "not armed", 60.0)  # the keys are read from here on
        keys("t")
        await _expect(proc.stderr, "controller armed", 10.0)
        loop = asyncio.get_running_loop()
        armed_at = loop.time()
        level = 0  # presses above zero power
        k = 0
        while loop.time() - armed_at < seconds:
            h, vz = _truth(logs)  # the simulator's truth, as the flight log has it (<= 1.2 s old)
            # a pilot holding about 3 m: one step (2.5 %) above or below the hover
            err = (HOLD_M - h) - vz
            want = HOVER_PRESSES + (2 if err > 2 else 1 if err > 0.5 else -1 if err < -0.5 else 0)
            if want != level:
                keys(("w" if want > level else "s") * abs(want - level))
                level = want
            if k % 6 == 5:
                keys("ijkl"[(k // 6) % 4])  # a small tilt every 3 s; it recentres by itself
            k += 1
            await asyncio.sleep(0.5)
        proc.send_signal(signal.SIGINT)  # the pilot's Ctrl-C: land
        async with asyncio.timeout(180):  # the controller lands itself at 1 m/s
            _, stderr = await proc.communicate()
        errs = stderr.decode(errors="replace").splitlines()
    finally:
        os.close(master)
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    (log,) = [p for p in logs.glob("*.jsonl") if not p.stem.endswith("-truth")]
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    aborts = [r for r in recs if r["type"] == "event" and r["name"] == "abort"]
    ctrl_c = next((r["t"] for r in aborts if r.get("detail") == "Ctrl-C"), None)
    bad = [
        f"{r['t']:.1f} s {r['name']}: {r.get('detail', '')}"
        for r in recs
        if r["type"] == "event"
        and r["name"] in ("failsafe", "abort", "link_lost", "landed")
        and (ctrl_c is None or r["t"] < ctrl_c)
    ]
    rep = analyse(log, log.with_name(log.stem + "-truth.jsonl"))
    link = rep.link
    return {
        "exit": proc.returncode,
        "ctrl_c_at_s": ctrl_c,
        "before_ctrl_c": bad,
        "holds": len(rep.holds),
        "hold_longest_s": max((h.duration_s for h in rep.holds), default=0.0),
        "relay_failsafes": rep.failsafes,
        "max_height_m": rep.max_height_m,
        "longest_silence_s": link.get("all_longest_gap_s"),
        "rtt_p50_p95_p99_max_ms": [
            link.get(f"all_rtt_{q}_ms") for q in ("p50", "p95", "p99", "max")
        ],
        "summary": rep.summary(),
        "stderr_tail": errs[-3:],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trace", type=Path)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--link-start", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the flight log here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="kbd-link-") as tmp:
        where = args.keep if args.keep is not None else Path(tmp)
        res = asyncio.run(fly(args.trace, args.seconds, args.link_start, args.seed, where))
    for k, v in res.items():
        print(f"{k}: {v}")
    ok = not res["before_ctrl_c"] and res["ctrl_c_at_s"] is not None
    print(f"verdict: {'flew' if ok else 'did NOT fly'} {args.seconds:g} s without an abort")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
