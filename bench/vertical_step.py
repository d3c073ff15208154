"""The controller's vertical loop in lockstep simulation: height step, hold, climb rate, attitude.

    .venv/bin/python bench/vertical_step.py [--seeds 1 2 3] [--hold 60] [--baro-tau S]

Per seed (default airframe, sensor noise and motor vibration on):

* **height step**: climb to 1 m in height mode, hold 10 s, then a 2 m step (to 3 m):
  rise time (10-90 %), overshoot, settling into ±5 % (0.1 m), for the controller's own
  height estimate and the plant's true height (relative to its value before the step);
* **hold**: the next ``--hold`` seconds at 3 m: the largest deviation of the estimate
  from 3 m, of the TRUE height from 3 m above the take-off point, and how far the true
  height moved from where the step ended;
* **climb rate**: a fresh flight, 5 s at 2 m, then climb +1.0 m/s for 3 s and -0.5 m/s
  for 4 s: mean and RMS of the true vertical speed minus the command after the first
  second of each, and the RMS of the estimate's;
* **attitude**: a 5° step on angle_x while holding height (height mode) against the same
  step at a fixed hover power (power mode, as bench/sim_step.py): rise, overshoot.

``--baro-tau S`` sets the barometer fusion's time constant (ATTITUDE_CTRL ``baro_tau_s``;
0 = the accelerometer alone, the estimate before the barometer).
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Callable

from onboard.config import SimConfig, load_config
from onboard.sim import Simulation
from onboard.steptest import step_metrics
from shared.ids import SetpointFlag, VerticalMode
from shared.messages import Setpoint
from shared.quaternion import attitude_angles

ARM = int(SetpointFlag.ARM)
STEP_FROM_M = 1.0
STEP_M = 2.0


def height(h: float, ax: float = 0.0) -> Setpoint:
    return Setpoint(1.0, ax, 0.0, 0.0, ARM, VerticalMode.HEIGHT, h)


def climb(v: float) -> Setpoint:
    return Setpoint(1.0, 0.0, 0.0, 0.0, ARM, VerticalMode.CLIMB, v)


def constant(sp: Setpoint) -> Callable[[float], Setpoint]:
    return lambda t: sp


CONFIG: SimConfig = load_config()


def armed_sim(seed: int) -> Simulation:
    sim = Simulation(CONFIG, seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    for _ in sim.run(1.0, lambda t: Setpoint(0.0, 0, 0, 0, ARM), every=1000):
        pass
    return sim


def run_seed(seed: int, hold_s: float) -> dict[str, float]:
    out: dict[str, float] = {}
    sim = armed_sim(seed)
    v = sim.fc.att.vertical
    for _ in sim.run(10.0, lambda t: height(STEP_FROM_M), every=1000):
        pass
    z0, e0 = sim.world.pos[2], v.height
    t0 = sim.t
    ts: list[float] = []
    est: list[float] = []
    true: list[float] = []
    target = STEP_FROM_M + STEP_M
    for r in sim.run(8.0, lambda t: height(target), every=5):
        ts.append(r.t - t0)
        est.append(v.height - e0)
        true.append(r.position[2] - z0)
    for name, y in (("est", est), ("true", true)):
        m = step_metrics(ts, y, STEP_M)
        out[f"rise_{name}"] = m.rise_s
        out[f"over_{name}"] = m.overshoot_pct
        out[f"settle_{name}"] = m.settling_s
    z1 = sim.world.pos[2]
    dev = 0.0
    zs: list[float] = []
    for r in sim.run(hold_s, lambda t: height(target), every=10):
        dev = max(dev, abs(v.height - target))
        zs.append(r.position[2])
    out["hold_est"] = dev
    out["hold_true"] = max(abs(z - target) for z in zs)
    out["hold_true_move"] = max(abs(z - z1) for z in zs)
    # climb rate tracking (a fresh flight: 5 s at 2 m first)
    sim = armed_sim(seed)
    v = sim.fc.att.vertical
    for _ in sim.run(5.0, lambda t: height(2.0), every=1000):
        pass
    for rate, secs in ((1.0, 3.0), (-0.5, 4.0)):
        errs, eerrs = [], []
        t0 = sim.t
        for r in sim.run(secs, constant(climb(rate)), every=5):
            if r.t - t0 >= 1.0:
                errs.append(sim.world.vel[2] - rate)
                eerrs.append(v.vz - rate)
        out[f"climb_{rate:+g}_true_mean"] = statistics.fmean(errs)
        out[f"climb_{rate:+g}_true_rms"] = math.sqrt(statistics.fmean(e * e for e in errs))
        out[f"climb_{rate:+g}_est_rms"] = math.sqrt(statistics.fmean(e * e for e in eerrs))
    # attitude: 5 deg step on angle_x, height mode vs power mode
    for label in ("height", "power"):
        sim = armed_sim(seed)
        for _ in sim.run(8.0, lambda t: height(2.0), every=1000):
            pass
        p = sim.fc.power
        before = [attitude_angles(sim.world.q)[0]]
        t0 = sim.t
        ts, ys = [], []
        step = height(2.0, 5.0) if label == "height" else Setpoint(p, 5.0, 0.0, 0.0, ARM)
        for r in sim.run(3.0, constant(step), every=1):
            ts.append(r.t - t0)
            ys.append(attitude_angles(r.true_q)[0] - before[0])
        m = step_metrics(ts, ys, 5.0)
        out[f"att_rise_{label}"] = m.rise_s
        out[f"att_over_{label}"] = m.overshoot_pct
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--hold", type=float, default=60.0, help="hold time at 3 m (s)")
    ap.add_argument("--baro-tau", type=float, default=None, help="baro_tau_s (s); 0 = off")
    args = ap.parse_args()
    if args.baro_tau is not None:
        global CONFIG
        CONFIG = CONFIG.model_copy(
            update={"controller": {"ATTITUDE_CTRL": {"baro_tau_s": args.baro_tau}}}
        )
    rows = {s: run_seed(s, args.hold) for s in args.seeds}
    keys = list(next(iter(rows.values())))
    print("| measure | " + " | ".join(f"seed {s}" for s in rows) + " |")
    print("|---|" + "---:|" * len(rows))
    for k in keys:
        print(f"| {k} | " + " | ".join(f"{rows[s][k]:.3f}" for s in rows) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
