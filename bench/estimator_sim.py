"""Estimator in simulation: a 60 s flight with motor vibration, ours vs imufusion vs Madgwick.

    .venv/bin/python bench/estimator_sim.py [--seed N] [--duration S] [--config FILE]
                                            [--accel-bias-mg MG] [--plot PNG]

Flies the simulated vehicle in lockstep (virtual time, ``onboard.sim.Simulation``):
the plant and MPU6050 model of ``onboard.world`` (motor vibration on, default
``onboard/default.toml``) and the ``FlightController`` at 500 Hz closing the loop
on our IMU_Horizon, with a 10 Hz setpoint schedule: 1.5 s disarmed on the
ground (gyro calibration), arm, take off, 5° tilt steps on each axis held 1.5 s,
then sweeps of up to 8° on both axes with a yaw turn, then hover. Every 500 Hz
IMU sample the estimator saw is recorded with the plant's true attitude at that
instant; afterwards the SAME samples go through a fresh IMU_Horizon (defaults),
imufusion.Ahrs (gain 0.5, acceleration rejection 10°) and ahrs Madgwick
(default gain), and each one's tilt error against the truth is reported: the
angle between the true and the estimated "up" direction, RMS over the flight
after the first 2 s.

The sensor's per-run accelerometer bias (15 mg std per axis by default) is
indistinguishable from tilt for any gyro + accelerometer filter; the bench
also runs the same flight with that bias calibrated out.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import numpy.typing as npt
from peers import run_imufusion, run_madgwick

from onboard.config import SimConfig, load_config
from onboard.imu_horizon import ImuHorizon
from onboard.sim import Simulation
from shared import quaternion as Q
from shared.ids import SetpointFlag
from shared.messages import Setpoint

Array = npt.NDArray[np.float64]
CAL_S = 1.5
"""Seconds on the ground, disarmed, at the start (the MPU6050 driver's gyro calibration)."""
SKIP_S = 2.0
"""Start-up seconds left out of the RMS (every filter is still converging there)."""


def schedule(t: float, hover: float) -> Setpoint:
    """The test flight's setpoint at time ``t`` (s); ``hover`` is the hover power."""
    if t < CAL_S:
        return Setpoint(0.0)  # disarmed on the ground: the driver calibrates the gyro
    arm = int(SetpointFlag.ARM)
    if t < CAL_S + 0.5:
        return Setpoint(0.0, flags=arm)
    k = t - CAL_S - 0.5
    if k < 2.0:
        return Setpoint(min(1.0, hover + 0.1), flags=arm)  # take off
    p = hover
    k -= 2.0
    if k < 24.0:  # 5° tilt steps on each axis, held 1.5 s, back to level for 1.5 s
        seq = [(5.0, 0.0), (0.0, 0.0), (-5.0, 0.0), (0.0, 0.0),
               (0.0, 5.0), (0.0, 0.0), (0.0, -5.0), (0.0, 0.0)]  # fmt: skip
        ax, ay = seq[int(k // 1.5) % len(seq)]
        return Setpoint(p, ax, ay, 0.0, arm)
    k -= 24.0
    if k < 20.0:  # sweeps on both axes with a slow yaw turn
        ax = 8.0 * math.sin(2.0 * math.pi * 0.3 * k)
        ay = 6.0 * math.sin(2.0 * math.pi * 0.23 * k + 1.0)
        return Setpoint(p, ax, ay, Q.wrap_deg(6.0 * k), arm)
    return Setpoint(p, 0.0, 0.0, 120.0, arm)  # hover, heading held


Flight = tuple[Array, Array, Array, Array, float, Array]


def fly(cfg: SimConfig, seed: int, duration: float) -> Flight:
    """Lockstep flight; per control period: t, the gyro and accelerometer sample the
    estimator saw (gyro after the driver's start-up calibration), and the true
    attitude at the sample's instant; the wall time of the flight; and per period
    whether the firmware told the estimator it was flying (``ImuHorizon.flying``)."""
    sim = Simulation(cfg, seed=seed)
    hover = cfg.plant.hover_command
    n = round(duration / sim.dt)
    ts = np.empty(n)
    gyr = np.empty((n, 3))
    acc = np.empty((n, 3))
    qt = np.empty((n, 4))
    flying = np.zeros(n, dtype=np.float64)
    q_before = sim.world.q
    mpu = sim.fc.mpu
    imu = sim.fc.imu
    t0 = time.perf_counter()
    for i, rec in enumerate(sim.run(duration, lambda t: schedule(t, hover))):
        ts[i] = rec.t
        gyr[i] = mpu.gyro
        acc[i] = rec.accel
        flying[i] = imu.flying
        qt[i] = q_before  # rec.true_q is the end of the period; the sample is its start
        q_before = rec.true_q
    wall = time.perf_counter() - t0
    return ts, gyr, acc, qt, wall, flying


def tilt_errors_deg(q_est: Array, q_true: Array) -> Array:
    """Angle between true and estimated world "up" seen in the body frame, per row."""

    def up_body(q: Array) -> Array:
        w, x, y, z = q.T
        return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1)

    ue = up_body(q_est / np.linalg.norm(q_est, axis=1, keepdims=True))
    ut = up_body(q_true)
    dot = np.clip(np.sum(ue * ut, axis=1), -1.0, 1.0)
    err: Array = np.degrees(np.arccos(dot))
    return err


def run_ours(
    ts: Array, gyr: Array, acc: Array, flying: Array, params: dict[str, float] | None = None
) -> Array:
    """A fresh IMU_Horizon (defaults, or ``params``) over the samples, told when the
    vehicle flew exactly as the firmware told its own (so with the defaults this
    reproduces the estimate the controller flew on)."""
    est = ImuHorizon()
    for k, v in (params or {}).items():
        setattr(est, k, v)
    out = np.empty((len(ts), 4))
    dt = float(ts[1] - ts[0])
    update = est.update
    rows = zip(gyr.tolist(), acc.tolist(), flying.tolist(), strict=True)
    for i, (g, a, f) in enumerate(rows):
        est.flying = f > 0.5
        out[i] = update((g[0], g[1], g[2]), (a[0], a[1], a[2]), dt)
    return out


def report(
    label: str, cfg: SimConfig, seed: int, duration: float
) -> tuple[Array, Array, dict[str, Array]]:
    """Fly, print the table rows; return t, true tilt and each filter's tilt error."""
    ts, gyr, acc, qt, wall, flying = fly(cfg, seed, duration)
    keep = ts >= SKIP_S
    tilt_true = np.array([Q.tilt_deg((q[0], q[1], q[2], q[3])) for q in qt.tolist()])
    print(
        f"{label}: seed {seed}, {duration:.0f} s in {wall:.1f} s wall "
        f"({duration / wall:.0f}x real time, controller + estimator + plant); "
        f"true tilt RMS {np.sqrt(np.mean(tilt_true[keep] ** 2)):.1f}°, "
        f"max {tilt_true[keep].max():.1f}°"
    )
    # what trusting each accelerometer sample fully would give (in flight it reads thrust
    # + drag, not gravity, so this is large although |a| stays near 1 g)
    acc_only = np.array([Q.from_two_vectors((a[0], a[1], a[2]), (0.0, 0.0, 1.0))
                         for a in acc.tolist()])  # fmt: skip
    e_acc = tilt_errors_deg(acc_only, qt)[keep]
    print(f"  accelerometer alone: median tilt error {np.median(e_acc):.2f}°")
    errors = {}
    results = {
        "IMU_Horizon (ours)": run_ours(ts, gyr, acc, flying),
        "imufusion": run_imufusion(ts, gyr, acc),
        "ahrs Madgwick": run_madgwick(ts, gyr, acc),
    }
    for name, q_est in results.items():
        e = tilt_errors_deg(q_est, qt)
        errors[name] = e
        ek = e[keep]
        print(f"  {name:20s} tilt RMS {np.sqrt(np.mean(ek**2)):6.3f}°  max {ek.max():6.2f}°")
    return ts, tilt_true, errors


def plot(path: str, title: str, ts: Array, tilt_true: Array, errors: dict[str, Array]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax1.plot(ts, tilt_true, color="k", lw=0.8)
    ax1.set_ylabel("true tilt (deg)")
    ax1.set_title(title)
    for name, e in errors.items():
        ax2.plot(ts, e, lw=0.8, label=name)
    ax2.set_ylabel("tilt error (deg)")
    ax2.set_xlabel("t (s)")
    ax2.legend(loc="upper left")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--config", help="quad-sim TOML (default: onboard/default.toml)")
    ap.add_argument(
        "--accel-bias-mg",
        type=float,
        default=None,
        help="run once with this accelerometer bias std (default: the config's, then 0)",
    )
    ap.add_argument("--plot", metavar="PNG", help="plot the (first) flight's tilt errors here")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    if args.accel_bias_mg is None:
        ts, tilt, errors = report("as configured", cfg, args.seed, args.duration)
        if args.plot:
            title = f"60 s simulated flight, seed {args.seed}, MPU6050 model with vibration"
            plot(args.plot, title, ts, tilt, errors)
        calibrated = cfg.model_copy(
            update={"sensor": cfg.sensor.model_copy(update={"accel_bias_mg": 0.0})}
        )
        report("accel bias calibrated out", calibrated, args.seed, args.duration)
    else:
        c = cfg.model_copy(
            update={"sensor": cfg.sensor.model_copy(update={"accel_bias_mg": args.accel_bias_mg})}
        )
        ts, tilt, errors = report(
            f"accel bias {args.accel_bias_mg:g} mg", c, args.seed, args.duration
        )
        if args.plot:
            plot(args.plot, f"simulated flight, seed {args.seed}", ts, tilt, errors)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
