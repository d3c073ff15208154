"""Failsafe landings through the real processes: quad-sim on a pty + the relay on UDP.

    .venv/bin/python bench/failsafe_real.py [--heights 2 10 30]
                                            [--faults gs-kill ctrl-c relay-pulled]

Real time (a 30 m case takes ~45 s). Per height and fault: a pilot on this process's
LinkClient climbs to the height and holds it on the controller's own height estimate
(ATTITUDE_CTRL telemetry, 10 Hz), then:

* ``gs-kill``: the ground station stops sending (as if killed): the relay's watchdog
  sends FAILSAFE setpoints at the last commanded power;
* ``ctrl-c``: the ground station's abort (``groundstation.flight.abort_power`` /
  ``abort_setpoint`` at 10 Hz until LIST_CHECKER shows the controller disarmed);
* ``relay-pulled``: the relay is killed (SIGKILL): the controller's own watchdog.

The numbers come from quad-sim's truth log (``pos``, ``vel``, ``armed``): the vertical
speed just before the touchdown, the time from the touchdown to the disarm.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import tempfile
from pathlib import Path

from groundstation.client import LinkClient
from groundstation.flight import abort_power, abort_setpoint
from groundstation.simstack import SimStack
from shared.checker import Event
from shared.envelope import read_key_file
from shared.ids import Module
from shared.messages import ListChecker, ListCheckerResponse, MeasurementResponse, Setpoint
from shared.messages import RequestMeasurement as Req

ARM = 1
PERIOD_S = 0.1
DISARMED = {Event.DISARMED, Event.WATCHDOG_DISARMED, Event.LANDED_DISARMED}


async def one(height: float, fault: str, seed: int) -> dict[str, float | str]:
    async with SimStack(seed=seed) as stack:
        assert stack.relay is not None and stack.key_path is not None
        assert stack.truth_log is not None
        client = LinkClient(stack.relay, read_key_file(stack.key_path))
        await client.open()
        try:
            await client.check_link(3.0)
            loop = asyncio.get_running_loop()
            t = loop.time()
            est = (0.0, 0.0, 0.5)  # height, vz, hover

            async def tick() -> None:
                nonlocal t
                t += PERIOD_S
                await asyncio.sleep(max(0.0, t - loop.time()))

            async def poll() -> None:
                nonlocal est
                with contextlib.suppress(Exception):
                    m = await client.request(Req(Module.ATTITUDE_CTRL), 0.3)
                    if isinstance(m, MeasurementResponse) and len(m.values) >= 10:
                        est = (m.values[6], m.values[7], m.values[8])

            for _ in range(25):  # arm at 0 (the controller's gyro calibration: 1 s)
                client.send_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, ARM))
                await tick()
            steady = 0
            for _ in range(int((height / 1.2 + 30.0) / PERIOD_S)):
                await poll()
                h, vz, hover = est
                p = min(0.65, max(0.35, hover + 0.05 * (height - h) - 0.15 * vz))
                client.send_setpoint(Setpoint(p, 0.0, 0.0, 0.0, ARM))
                steady = steady + 1 if abs(h - height) < 0.3 and abs(vz) < 0.2 else 0
                if steady >= 20:
                    break
                await tick()
            last = p
            if fault == "relay-pulled":
                relay = next(proc for name, proc in stack._procs if name == "relay")
                relay.kill()
                await relay.wait()
                await asyncio.sleep(height + 10.0)
            elif fault == "gs-kill":
                await asyncio.sleep(height + 10.0)
            else:  # ctrl-c: the ground station's abort until the controller says it is down
                power = abort_power(last, est[2])
                for _ in range(int((height + 15.0) / PERIOD_S)):
                    client.send_setpoint(abort_setpoint(Setpoint(last, 0, 0, 0, ARM), power))
                    with contextlib.suppress(Exception):
                        m = await client.request(ListChecker(), 0.3)
                        if isinstance(m, ListCheckerResponse) and any(
                            e.code in DISARMED and e.time_ms > 3000 for e in m.entries
                        ):
                            break
                    await tick()
                for _ in range(5):
                    client.send_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, 0))
                    await tick()
        finally:
            client.close()
        truth_path = Path(tempfile.mkdtemp(prefix="failsafe-real-")) / "truth.jsonl"
        stack.keep_truth_log(truth_path)
        await stack.stop()
    recs = [json.loads(x) for x in truth_path.read_text().splitlines() if x]
    truth_path.unlink()
    truth_path.parent.rmdir()
    top = max(r["pos"][2] for r in recs)
    peak = max(range(len(recs)), key=lambda i: recs[i]["pos"][2])
    down = next((i for i in range(peak, len(recs)) if recs[i]["pos"][2] == 0.0), None)
    if down is None:
        return {"height": height, "fault": fault, "top": top, "touchdown_mps": "never"}
    speed = -min(r["vel"][2] for r in recs[max(peak, down - 5) : down])
    disarm = next((r["t"] for r in recs[down:] if not r["armed"]), None)
    return {
        "height": height,
        "fault": fault,
        "top": top,
        "touchdown_mps": speed,
        "disarm_after_touchdown_s": "never" if disarm is None else disarm - recs[down]["t"],
    }


async def main_async(args: argparse.Namespace) -> None:
    print("through quad-sim + relay processes, real time (truth log at 50 Hz)")
    print(f"{'fault':14s} {'height m':>8s} {'top m':>6s} {'touchdown m/s':>14s} {'disarm s':>9s}")
    for fault in args.faults:
        for h in args.heights:
            r = await one(h, fault, args.seed)
            td = r["touchdown_mps"]
            da = r.get("disarm_after_touchdown_s", "-")
            tds = f"{td:.2f}" if isinstance(td, float) else str(td)
            das = f"{da:.2f}" if isinstance(da, float) else str(da)
            print(f"{fault:14s} {h:8g} {float(r['top']):6.1f} {tds:>14s} {das:>9s}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heights", type=float, nargs="+", default=[2.0, 10.0, 30.0])
    ap.add_argument("--faults", nargs="+", default=["gs-kill", "ctrl-c", "relay-pulled"])
    ap.add_argument("--seed", type=int, default=1)
    asyncio.run(main_async(ap.parse_args()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
