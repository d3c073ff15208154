"""Estimator with an in-flight gyro drift: a long lockstep flight, worst tilt error.

    .venv/bin/python bench/estimator_drift.py [--seed N] [--minutes 10]
        [--drift-dps-per-min 0.1] [--est NAME=VALUE ...] [--plot PNG]

The MPU6050 model's zero-rate offset drifts linearly during the flight
(``sensor.gyro_drift_dps_per_min``: every axis at that rate, random sign per
axis and run; the firmware's start-up calibration removes only the offset at
power-up). The vehicle flies the 60 s pattern of bench/estimator_sim.py again
and again (5° steps on each axis, 8°/6° sweeps with a yaw turn, hover), the
firmware's IMU_Horizon in the loop, in flight mode while armed. A simple
"pilot" holds the altitude (power from the true height and climb rate, as a
person with the sticks would) so that a 10 minute flight neither climbs away
nor lands; horizontal position is left free. Reported: the in-loop estimate's
tilt error against the plant (angle between true and estimated "up", 100 Hz),
RMS and maximum per minute and over the whole flight, and the residual gyro
bias (true offset minus the driver's calibration) against the estimator's.
"""

from __future__ import annotations

import argparse
import math
import time

from estimator_sim import CAL_S, schedule

from onboard.config import load_config
from onboard.sim import Simulation
from shared.ids import Module
from shared.messages import Setpoint
from shared.quaternion import tilt_error_deg

CYCLE_S = 60.0
"""The manoeuvre pattern of bench/estimator_sim.py (after take-off) repeats this often."""
START_S = CAL_S + 2.5
"""Ground calibration, arm, take-off: then the cycles begin."""
ALT_M = 3.0
"""The pilot's altitude."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--drift-dps-per-min", type=float, default=0.1)
    ap.add_argument("--config", help="quad-sim TOML (default: onboard/default.toml)")
    ap.add_argument("--est", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--plot", metavar="PNG")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    cfg = cfg.model_copy(
        update={
            "sensor": cfg.sensor.model_copy(
                update={"gyro_drift_dps_per_min": args.drift_dps_per_min}
            )
        }
    )
    sim = Simulation(cfg, seed=args.seed)
    for item in args.est:
        name, _, value = item.partition("=")
        sim.fc.params.set_by_name(Module.IMU_HORIZON, name.strip(), float(value))
    hover = cfg.plant.hover_command
    world = sim.world

    def setpoint(t: float) -> Setpoint:
        if t < START_S:
            return schedule(t, hover)
        k = (t - START_S) % CYCLE_S
        sp = schedule(START_S + k, hover)
        # the pilot: hover power corrected for tilt, plus altitude hold on the truth
        tilt = math.radians(math.hypot(sp.angle_x, sp.angle_y))
        p = hover / math.sqrt(max(0.5, math.cos(tilt)))
        p += 0.05 * (ALT_M - world.pos[2]) - 0.05 * world.vel[2]
        return Setpoint(min(0.9, max(0.3, p)), sp.angle_x, sp.angle_y, sp.angle_z, sp.flags)

    duration = args.minutes * 60.0
    ts: list[float] = []
    errs: list[float] = []
    t0 = time.perf_counter()
    for rec in sim.run(duration, setpoint, every=5):
        if rec.t >= 2.0:
            ts.append(rec.t)
            errs.append(tilt_error_deg(rec.est_q, rec.true_q))
    wall = time.perf_counter() - t0
    d = world.gyro_drift
    print(
        f"seed {args.seed}: {args.minutes:g} min flight in {wall:.0f} s wall; gyro drift "
        f"{args.drift_dps_per_min:g} deg/s per min per axis (signs "
        + ", ".join("+" if v > 0 else "-" for v in d)
        + f"); estimator {', '.join(args.est) or 'defaults'}"
    )
    n_min = math.ceil(args.minutes)
    for m in range(n_min):
        sel = [e for t, e in zip(ts, errs, strict=True) if m * 60.0 <= t < (m + 1) * 60.0]
        if sel:
            rms = math.sqrt(sum(e * e for e in sel) / len(sel))
            print(f"  minute {m + 1:2d}: tilt error RMS {rms:5.2f}°  max {max(sel):5.2f}°")
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    print(f"  whole flight: tilt error RMS {rms:.2f}°, max {max(errs):.2f}°")
    resid = tuple(
        math.degrees(b - o) for b, o in zip(world.gyro_bias, sim.fc.mpu.offset, strict=True)
    )
    learnt = tuple(math.degrees(b) for b in sim.fc.imu.bias)
    print(
        "  at the end: residual gyro bias (deg/s) "
        + ", ".join(f"{v:+.3f}" for v in resid)
        + "; estimator's bias "
        + ", ".join(f"{v:+.3f}" for v in learnt)
        + f"; altitude {world.pos[2]:.1f} m"
    )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(10, 3.5))
        ax.plot([t / 60.0 for t in ts], errs, lw=0.6)
        ax.set_xlabel("t (min)")
        ax.set_ylabel("tilt error (deg)")
        ax.set_title(
            f"in-loop IMU_Horizon, gyro drift {args.drift_dps_per_min:g} deg/s/min per axis, "
            f"seed {args.seed}"
        )
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=100)
        plt.close(fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
