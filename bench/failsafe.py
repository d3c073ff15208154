"""Failsafe landings, take-off after a long ground idle, vertical estimate, hover learning.

    .venv/bin/python bench/failsafe.py [--baseline-src DIR] [--seeds 3]

Lockstep (virtual time) with the default airframe, per seed and per fault:

* ``gs-kill``: the ground station dies at 2, 10, 30 m (hovering there on a pilot that
  holds height on the truth): the relay's watchdog writes ARM|FAILSAFE setpoints at
  10 Hz from 0.5 s later (power: now the last commanded one; old: min(last, 0.3)),
  and disarms after its failsafe_duration (now 120 s; old 10 s);
* ``ctrl-c``: the ground station's abort from the first tick (now: ARM|FAILSAFE at
  the last power raised to the controller's hover + 10 %, until the controller is
  disarmed; old: ARM at min(last, 0.3) for 10 s, then disarm);
* ``relay-pulled``: nothing arrives any more: the controller's own watchdog (1 s).

Reported: the touchdown's vertical speed (the fastest arrival), the time from the
touchdown to the disarm (negative: disarmed in the air, then a free fall) and the
highest point after the fault. Then: eight seconds on the ground at 40 % and a climb
at 65 % (the largest true tilt in the 2 s after liftoff), the vertical speed
estimate's RMS error against the truth over a 10 s failsafe from 10 m, and the hover
power learned after 10 s of level flight from a prior 20 % off.

``--baseline-src DIR`` (a checkout of the code before the change, e.g. main) runs the
same scenarios on that code in a subprocess, side by side in this run (a checkout from
2026-12-22 on: the climb to the fault's height is ``onboard.steptest.climb_to``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from typing import Any

HEIGHTS = (2.0, 10.0, 30.0)
FAULTS = ("gs-kill", "ctrl-c", "relay-pulled")
ARM = 1
FS = 2
OLD_FAILSAFE_POWER = 0.3
OLD_DURATION_S = 10.0
NEW_RELAY_DURATION_S = 120.0


def _is_new() -> bool:
    from onboard.attitude import AttitudeCtrl

    return any(t.name == "descent_rate" for t in AttitudeCtrl.TUNABLES)


def armed_sim(seed: int) -> Any:
    from onboard.sim import Simulation

    sim = Simulation(seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    return sim


def fault(seed: int, height: float, kind: str, new: bool) -> dict[str, float | None]:
    from onboard.steptest import climb_to
    from shared.messages import Setpoint

    sim = armed_sim(seed)
    climb_to(sim, height, settle_s=8.0)
    w = sim.world
    last = sim.fc.setpoint[0]
    heading = sim.fc.setpoint[3]
    t0 = sim.t
    if new:
        from groundstation.flight import abort_power

        hover = sim.fc.att.vertical.hover
    duration = NEW_RELAY_DURATION_S if new else OLD_DURATION_S

    def fn(t: float) -> Setpoint | None:
        dt = t - t0
        if kind == "relay-pulled":
            return None
        if kind == "gs-kill":
            if dt < 0.5:
                return None
            if dt - 0.5 >= duration:
                return Setpoint(0.0, 0.0, 0.0, 0.0, 0)
            p = last if new else min(last, OLD_FAILSAFE_POWER)
            return Setpoint(p, 0.0, 0.0, heading, ARM | FS)
        # ctrl-c
        if not new:
            if dt >= OLD_DURATION_S:
                return Setpoint(0.0, 0.0, 0.0, 0.0, 0)
            return Setpoint(min(last, OLD_FAILSAFE_POWER), 0.0, 0.0, heading, ARM)
        if not sim.fc.armed:
            return Setpoint(0.0, 0.0, 0.0, 0.0, 0)  # it reported itself disarmed
        return Setpoint(abort_power(last, hover), 0.0, 0.0, heading, ARM | FS)

    w.touchdown_peak = 0.0
    top = w.pos[2]
    t_down: float | None = None
    t_disarm: float | None = None
    first = 0.0
    for r in sim.run(max(3.0 * height, 15.0) + 20.0, fn, 10.0, every=5):
        top = max(top, w.pos[2])
        if t_down is None and w.on_ground:
            t_down = r.t
            first = w.touchdown_speed  # (the old plant has no touchdown_peak)
        if t_disarm is None and not sim.fc.armed:
            t_disarm = r.t
        if t_down is not None and t_disarm is not None:
            break
    return {
        "touchdown_mps": max(w.touchdown_peak, first) if t_down is not None else None,
        "disarm_after_touchdown_s": (
            None if t_down is None or t_disarm is None else t_disarm - t_down
        ),
        "climb_after_fault_m": top - height,
        "descent_s": None if t_down is None else t_down - t0,
    }


def takeoff_tilt(seed: int) -> float:
    from shared.messages import Setpoint
    from shared.quaternion import tilt_deg

    sim = armed_sim(seed)
    for _ in sim.run(8.0, lambda t: Setpoint(0.4, 0, 0, 0, ARM), every=100):
        pass
    t_lift: float | None = None
    worst = 0.0
    for r in sim.run(4.0, lambda t: Setpoint(0.65, 0, 0, 0, ARM)):
        if t_lift is None and not sim.world.on_ground:
            t_lift = r.t
        if t_lift is not None and r.t <= t_lift + 2.0:
            worst = max(worst, tilt_deg(r.true_q))
    return worst


def estimate_rms(seed: int) -> dict[str, float]:
    from onboard.steptest import climb_to
    from shared.messages import Setpoint

    sim = armed_sim(seed)
    climb_to(sim, 10.0, settle_s=8.0)
    v = sim.fc.att.vertical
    errs, herr = [], 0.0
    for _ in sim.run(10.0, lambda t: Setpoint(0.55, 0, 0, 0, ARM | FS), every=5):
        errs.append(v.vz - sim.world.vel[2])
        herr = v.height - sim.world.pos[2]
    return {
        "vz_rms_mps": math.sqrt(sum(e * e for e in errs) / len(errs)),
        "vz_max_mps": max(abs(e) for e in errs),
        "height_err_m": herr,
    }


def hover_learning(seed: int) -> dict[str, float]:
    from shared.messages import Setpoint

    sim = armed_sim(seed)
    v = sim.fc.att.vertical
    v.hover_prior = v.hover = 0.6  # 20 % off the true 0.5
    v.on_arm()
    w = sim.world
    for _ in sim.run(2.0, lambda t: Setpoint(0.56, 0, 0, 0, ARM), every=50):
        pass
    t_level = sim.t

    def pilot(t: float) -> Setpoint:
        p = 0.5 + 0.05 * (3.0 - w.pos[2]) - 0.15 * w.vel[2]
        return Setpoint(min(0.65, max(0.35, p)), 0.0, 0.0, 0.0, ARM)

    for _ in sim.run(10.0, pilot, every=50):
        pass
    true = sim.config.plant.hover_command
    return {"learned": v.hover, "true": true, "err_pct": 100.0 * (v.hover - true) / true,
            "after_s": sim.t - t_level}  # fmt: skip


def worker(seeds: int) -> dict[str, Any]:
    new = _is_new()
    out: dict[str, Any] = {"new": new, "faults": {}, "takeoff_tilt_deg": []}
    for kind in FAULTS:
        for h in HEIGHTS:
            out["faults"][f"{kind}@{h:g}"] = [fault(s, h, kind, new) for s in range(1, seeds + 1)]
    out["takeoff_tilt_deg"] = [takeoff_tilt(s) for s in range(1, seeds + 1)]
    if new:
        out["estimate"] = [estimate_rms(s) for s in range(1, seeds + 1)]
        out["hover"] = [hover_learning(s) for s in range(1, seeds + 1)]
    return out


def _worst(rows: list[dict[str, float | None]], key: str, hi: bool = True) -> str:
    vals = [r[key] for r in rows]
    if any(v is None for v in vals):
        return "never"
    nums = [float(v) for v in vals if v is not None]
    return f"{(max(nums) if hi else min(nums)):.2f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument(
        "--baseline-src", help="checkout of the old code (a worktree of the commit before)"
    )
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        json.dump(worker(args.seeds), sys.stdout)
        return 0
    t0 = time.perf_counter()
    new = worker(args.seeds)
    old = None
    if args.baseline_src:
        env = dict(os.environ, PYTHONPATH=os.path.abspath(args.baseline_src))
        r = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--worker", "--seeds", str(args.seeds)],
            env=env, cwd=args.baseline_src, capture_output=True, text=True, check=True,
        )  # fmt: skip
        old = json.loads(r.stdout)
    print(f"seeds 1..{args.seeds}, worst case over seeds; lockstep, default airframe")
    print(f"{'fault':18s} {'touchdown m/s':>20s} {'disarm after td s':>20s} {'climb m':>14s}")
    print(f"{'':18s} {'new':>9s} {'old':>10s} {'new':>9s} {'old':>10s} {'new':>6s} {'old':>7s}")
    for name, rows in new["faults"].items():
        orow = old["faults"][name] if old else None
        td = _worst(rows, "touchdown_mps")
        tdo = _worst(orow, "touchdown_mps") if orow else "-"
        da = _worst(rows, "disarm_after_touchdown_s")
        dao = _worst(orow, "disarm_after_touchdown_s", hi=False) if orow else "-"
        cl = _worst(rows, "climb_after_fault_m")
        clo = _worst(orow, "climb_after_fault_m") if orow else "-"
        print(f"{name:18s} {td:>9s} {tdo:>10s} {da:>9s} {dao:>10s} {cl:>6s} {clo:>7s}")
    tt = max(new["takeoff_tilt_deg"])
    tto = f"{max(old['takeoff_tilt_deg']):.2f}" if old else "-"
    print(f"take-off after 8 s at 40 %, max true tilt in 2 s: new {tt:.2f} deg, old {tto} deg")
    est = new["estimate"]
    print(
        "vertical speed estimate over a 10 s failsafe from 10 m: RMS "
        + ", ".join(f"{e['vz_rms_mps']:.3f}" for e in est)
        + " m/s (max |err| "
        + ", ".join(f"{e['vz_max_mps']:.3f}" for e in est)
        + "), height error at the end "
        + ", ".join(f"{e['height_err_m']:+.2f}" for e in est)
        + " m"
    )
    hv = new["hover"]
    learned = ", ".join(f"{h['learned']:.4f} ({h['err_pct']:+.1f} %)" for h in hv)
    print(f"hover learning, prior 0.6, true {hv[0]['true']:.4f}: after 10 s level {learned}")
    took = time.perf_counter() - t0
    print(f"('disarm after td' negative = disarmed in the air; bench took {took:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
