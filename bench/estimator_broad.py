"""Estimator on real data: IMU_Horizon vs imufusion and ahrs Madgwick on two BROAD trials.

    .venv/bin/python bench/estimator_broad.py BROAD_DIR [--grid]   # BROAD trials, not in the repo

Ours runs through ``quad-sim estimate`` (``onboard.estimate.estimate_main``, the
path users take) with its default parameters; the peers (the ``bench`` extra)
run in-process on the same rows. Scoring is the BROAD paper's, as the data's
README says: e = q_est ⊗ q_true⁻¹, inclination error 2·acos(sqrt(e_w² + e_z²)),
RMS over rows with movement = 1 and a finite reference, in degrees. Heading
is unobservable and the inclination error ignores it, so no alignment of the
world frames (ours: Z up, arbitrary heading; BROAD: ENU) is needed.

``--grid`` also runs the joint parameter search documented in docs/ESTIMATOR.md
(every combination over both trials, in-process, same code as the CLI).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt
from peers import run_imufusion, run_madgwick

from onboard.estimate import estimate_main
from onboard.imu_horizon import ImuHorizon

TRIALS = ("01_undisturbed_slow_rotation_A.csv", "07_undisturbed_fast_rotation_B.csv")
PUBLISHED = {  # the data README's peer table, degrees
    TRIALS[0]: {"imufusion": 0.82, "ahrs Madgwick": 0.72, "ahrs Mahony": 0.59},
    TRIALS[1]: {"imufusion": 3.32, "ahrs Madgwick": 2.05, "ahrs Mahony": 4.02},
}
BEST_PEER = tuple(min(PUBLISHED[t].values()) for t in TRIALS)
Array = npt.NDArray[np.float64]


def load(path: Path) -> dict[str, Array]:
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        data = np.array([[float(c) for c in row] for row in reader], dtype=np.float64)
    cols = {name: i for i, name in enumerate(header)}
    return {
        "t": data[:, cols["t"]],
        "gyr": data[:, [cols["gx"], cols["gy"], cols["gz"]]],
        "acc": data[:, [cols["ax"], cols["ay"], cols["az"]]],
        "q_true": data[:, [cols["true_qw"], cols["true_qx"], cols["true_qy"], cols["true_qz"]]],
        "movement": data[:, cols["movement"]],
    }


def inclination_rms_deg(q_est: Array, q_true: Array, movement: Array) -> float:
    """RMS of 2·acos(sqrt(e_w² + e_z²)), e = q_est ⊗ q_true⁻¹, over scored rows."""
    ok = (movement == 1) & np.all(np.isfinite(q_true), axis=1)
    a = q_est[ok]
    b = q_true[ok] * np.array([1.0, -1.0, -1.0, -1.0])  # conjugate
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    ew = aw * bw - ax * bx - ay * by - az * bz
    ez = aw * bz + ax * by - ay * bx + az * bw
    norm2 = np.sum(a * a, axis=1) * np.sum(b * b, axis=1)
    c = np.sqrt(np.clip((ew * ew + ez * ez) / norm2, 0.0, 1.0))
    err = np.degrees(2.0 * np.arccos(c))
    return float(np.sqrt(np.mean(err * err)))


def run_ours_cli(path: Path) -> Array:
    """Our estimator through estimate_main (the `quad-sim estimate` path)."""
    fd, out = tempfile.mkstemp(suffix=".csv")
    os.close(fd)
    try:
        rc = estimate_main([str(path), "-o", out])
        if rc != 0:
            raise SystemExit(f"quad-sim estimate failed on {path} (exit {rc})")
        with open(out, newline="") as f:
            reader = csv.reader(f)
            next(reader)
            return np.array([[float(c) for c in row[1:5]] for row in reader], dtype=np.float64)
    finally:
        os.unlink(out)


def run_ours_direct(d: dict[str, Array], params: dict[str, float]) -> Array:
    est = ImuHorizon()
    for k, v in params.items():
        setattr(est, k, v)
    t = d["t"].tolist()
    gyr = [tuple(r) for r in d["gyr"].tolist()]
    acc = [tuple(r) for r in d["acc"].tolist()]
    out = np.empty((len(t), 4))
    prev = t[0]
    update = est.update
    for i, (ti, g, a) in enumerate(zip(t, gyr, acc, strict=True)):
        out[i] = update(g, a, ti - prev)
        prev = ti
    return out


def sim_tilt_rms(
    flight: tuple[Array, Array, Array, Array, float, Array], params: dict[str, float]
) -> float:
    """Our tilt RMS on a recorded simulated flight (bench/estimator_sim.py), told when
    the vehicle flew as the firmware was."""
    import estimator_sim

    ts, gyr, acc, qt, _wall, flying = flight
    out = estimator_sim.run_ours(ts, gyr, acc, flying, params)
    e = estimator_sim.tilt_errors_deg(out, qt)[ts >= estimator_sim.SKIP_S]
    return float(np.sqrt(np.mean(e * e)))


def grid(datasets: dict[str, dict[str, Array]], sim_seeds: list[int], lpf: bool = False) -> None:
    """The joint search of docs/ESTIMATOR.md: both BROAD trials (+ simulated flights)."""
    space: dict[str, list[float]] = {
        "acc_weight": [0.001, 0.002, 0.005],
        "corr_rate_min": [0.01, 0.02],
        "corr_per_rad": [0.05, 0.1, 0.2],
        "max_corr_rate": [0.07, 0.1, 0.15],
        "bias_gain": [0.05, 0.1],
    }
    if lpf:  # the later search over the accelerometer low-pass (docs/ESTIMATOR.md)
        space = {
            "acc_weight": [0.001, 0.002],
            "acc_lpf_hz": [0.0, 2.0, 5.0],
            "corr_rate_min": [0.005, 0.01, 0.02],
            "corr_per_rad": [0.05, 0.1],
            "max_corr_rate": [0.1, 0.15],
        }
    flights = []
    if sim_seeds:
        import estimator_sim

        from onboard.config import load_config

        cfg = load_config()
        flights = [estimator_sim.fly(cfg, seed, 60.0) for seed in sim_seeds]
    print("grid: " + ", ".join(f"{k} in {v}" for k, v in space.items()))
    print(f"  (other tunables at their defaults; simulated flights: seeds {sim_seeds})")
    rows = []
    for combo in itertools.product(*space.values()):
        params = dict(zip(space, combo, strict=True))
        scores = [
            inclination_rms_deg(run_ours_direct(d, params), d["q_true"], d["movement"])
            for d in datasets.values()
        ]
        sims = [sim_tilt_rms(f, params) for f in flights]
        # score: the worse of the two trials relative to its best published peer
        worst = max(s / b for s, b in zip(scores, BEST_PEER, strict=True))
        rows.append((worst, scores, sims, params))
        print(
            f"  {params}: BROAD " + "  ".join(f"{s:.3f}" for s in scores) + "  sim "
            + "  ".join(f"{s:.2f}" for s in sims),
            flush=True,
        )  # fmt: skip
    ok = [r for r in rows if all(s < 1.0 for s in r[2])] if flights else rows
    ok.sort(key=lambda r: r[0])
    print("best 10 by worst BROAD ratio to the best published peer (sim < 1° where flown):")
    for worst, scores, sims, params in ok[:10]:
        print(
            f"  {worst:.3f}  {params}  BROAD " + "  ".join(f"{s:.3f}" for s in scores)
            + "  sim " + "  ".join(f"{s:.2f}" for s in sims)
        )  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument("data", type=Path, help="directory holding the BROAD trial CSVs")
    ap.add_argument("--grid", action="store_true", help="also run the parameter search")
    ap.add_argument(
        "--lpf", action="store_true", help="--grid over the accelerometer low-pass instead"
    )
    ap.add_argument(
        "--sim-seeds",
        type=int,
        nargs="*",
        default=[1, 2],
        help="simulated flights the --grid search also scores (default: 1 2)",
    )
    args = ap.parse_args(argv)
    datasets = {}
    for name in TRIALS:
        p = args.data / name
        if not p.is_file():
            print(f"{p}: not found", file=sys.stderr)
            return 2
        datasets[name] = load(p)

    defaults = ", ".join(f"{t.name}={t.default:g}" for t in ImuHorizon.TUNABLES)
    print(f"IMU_Horizon defaults: {defaults}")
    print(f"{'trial':40s} {'ours':>8s} {'imufusion':>10s} {'Madgwick':>9s}   published best peer")
    for name, d in datasets.items():
        t0 = time.perf_counter()
        ours = inclination_rms_deg(run_ours_cli(args.data / name), d["q_true"], d["movement"])
        t_ours = time.perf_counter() - t0
        fus = inclination_rms_deg(
            run_imufusion(d["t"], d["gyr"], d["acc"]), d["q_true"], d["movement"]
        )
        mad = inclination_rms_deg(
            run_madgwick(d["t"], d["gyr"], d["acc"]), d["q_true"], d["movement"]
        )
        pub = PUBLISHED[name]
        best = min(pub, key=lambda k: pub[k])
        print(
            f"{name:40s} {ours:7.3f}° {fus:9.3f}° {mad:8.3f}°   {best} {pub[best]:.2f}°"
            f"  (ours: {len(d['t'])} rows in {t_ours:.2f} s)"
        )
    if args.grid:
        grid(datasets, args.sim_seeds, args.lpf)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
