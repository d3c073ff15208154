"""Estimator on real data: IMU_Horizon vs imufusion, Madgwick, Mahony and VQF on BROAD.

    .venv/bin/python bench/estimator_broad.py BROAD_DIR/*.csv.gz  # BROAD_DIR: not in the repo
    .venv/bin/python bench/estimator_broad.py --grid BROAD_DIR/*.csv.gz

Every path argument is one trial (gzip CSV, read directly, or plain CSV; a directory
stands for the trials in it). Ours runs in-process with its default parameters (the
at-rest filter, ``flying`` False, as ``quad-sim estimate`` runs it); the peers (the
``bench`` extra) run on the same rows: imufusion (gain 0.5, rejection 10°), ahrs
Madgwick and Mahony (defaults), VQF online (``VQF.updateBatch``, defaults: the causal
real-time filter). Scoring is the BROAD paper's, as the data's README says: e = q_est ⊗
q_true⁻¹, inclination error 2·acos(sqrt(e_w² + e_z²)), RMS over rows with movement = 1
and a finite reference, in degrees, the lower of the two conjugate conventions. Heading
is unobservable and the inclination error ignores it, so no alignment of the world
frames (ours: Z up, arbitrary heading; BROAD: ENU) is needed.

Each trial is marked T (in the tuning subset, :data:`TUNING`: the defaults were chosen
on those only) or C (check: never looked at while tuning). ``--grid`` runs the
parameter search of docs/ESTIMATOR.md over the tuning trials among the arguments.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import itertools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
from peers import run_imufusion, run_madgwick, run_mahony, run_vqf

from onboard.imu_horizon import ImuHorizon

Array = npt.NDArray[np.float64]

TUNING = (
    "01_undisturbed_slow_rotation_A",
    "03_undisturbed_slow_rotation_C",
    "04_undisturbed_slow_rotation_with_breaks_A",
    "07_undisturbed_fast_rotation_B",
    "10_undisturbed_slow_translation_A",
    "12_undisturbed_slow_translation_C",
    "15_undisturbed_fast_translation_A",
    "24_disturbed_tapping_A",
    "26_disturbed_phone_vibration_A",
    "28_disturbed_stationary_magnet_A",
    "31_disturbed_stationary_magnet_D",
    "33_disturbed_attached_magnet_2cm",
)
"""The tuning subset: 12 of the 24 trials, at least one of each motion type (slow and
fast rotation, with and without breaks, slow and fast translation, tapping, vibration,
magnets); the other 12 are the check subset."""

PEERS: dict[str, Callable[[Array, Array, Array], Array]] = {
    "imufusion": run_imufusion,
    "Madgwick": run_madgwick,
    "Mahony": run_mahony,
    "VQF": run_vqf,
}
CLASSICAL = ("imufusion", "Madgwick", "Mahony")


def trial_name(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".csv"):
        name = name.removesuffix(suffix)
    return name


def load(path: Path) -> dict[str, Array]:
    opener = gzip.open if path.name.endswith(".gz") else open
    with opener(path, "rt", newline="") as f:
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
    """RMS of 2·acos(sqrt(e_w² + e_z²)), e = q_est ⊗ q_true⁻¹, over scored rows; the
    lower of q_est and its conjugate (an estimator of the other convention)."""
    ok = (movement == 1) & np.all(np.isfinite(q_true), axis=1)
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    b = q_true[ok] * conj
    best = np.inf
    for a in (q_est[ok], q_est[ok] * conj):
        aw, ax, ay, az = a.T
        bw, bx, by, bz = b.T
        ew = aw * bw - ax * bx - ay * by - az * bz
        ez = aw * bz + ax * by - ay * bx + az * bw
        norm2 = np.sum(a * a, axis=1) * np.sum(b * b, axis=1)
        c = np.sqrt(np.clip((ew * ew + ez * ez) / norm2, 0.0, 1.0))
        err = np.degrees(2.0 * np.arccos(c))
        best = min(best, float(np.sqrt(np.mean(err * err))))
    return best


def run_ours(d: dict[str, Array], params: dict[str, float] | None = None) -> Array:
    """IMU_Horizon over the rows, as ``quad-sim estimate`` feeds it (dt 0 on the first)."""
    est = ImuHorizon()
    for k, v in (params or {}).items():
        setattr(est, k, v)
    t = d["t"].tolist()
    dts = [0.0] + [b - a for a, b in itertools.pairwise(t)]
    gyr = [(r[0], r[1], r[2]) for r in d["gyr"].tolist()]
    acc = [(r[0], r[1], r[2]) for r in d["acc"].tolist()]
    update = est.update
    return np.array([update(g, a, dt) for dt, g, a in zip(dts, gyr, acc, strict=True)])


GRID: dict[str, list[float]] = {
    "acc_tau_s": [2.0, 2.5, 3.0, 4.0],
    "rest_bias_tau_s": [0.3, 1.0, 3.0],
}
"""The last search (docs/ESTIMATOR.md "How the defaults were chosen")."""


def grid(datasets: dict[str, dict[str, Array]], peers: dict[str, dict[str, float]]) -> None:
    tune = {n: d for n, d in datasets.items() if n in TUNING}
    print(
        f"grid over the {len(tune)} tuning trials: {', '.join(f'{k} {v}' for k, v in GRID.items())}"
    )
    rows = []
    for combo in itertools.product(*GRID.values()):
        params = dict(zip(GRID, combo, strict=True))
        s = {
            n: inclination_rms_deg(run_ours(d, params), d["q_true"], d["movement"])
            for n, d in tune.items()
        }
        worst_cl = max(s[n] / min(peers[n][p] for p in CLASSICAL) for n in s)
        worst_vqf = max(s[n] / peers[n]["VQF"] for n in s)
        rows.append(
            (
                max(worst_cl, worst_vqf / 1.5),
                worst_cl,
                worst_vqf,
                float(np.mean(list(s.values()))),
                params,
            )
        )
        print(
            f"  {params}: worst/classical {worst_cl:.2f}  worst/VQF {worst_vqf:.2f}"
            f"  mean {rows[-1][3]:.3f}",
            flush=True,
        )
    rows.sort(key=lambda r: r[0])
    print("best 5 (by the worse of worst/classical and worst/VQF / 1.5):")
    for _key, wc, wv, mean, params in rows[:5]:
        print(f"  {wc:.2f} {wv:.2f} {mean:.3f}  {params}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    ap.add_argument(
        "trials", type=Path, nargs="+", help="BROAD trial files (.csv.gz or .csv) or directories"
    )
    ap.add_argument(
        "--grid", action="store_true", help="also run the parameter search on the tuning trials"
    )
    args = ap.parse_args(argv)
    paths: list[Path] = []
    for p in args.trials:
        if p.is_dir():
            paths += sorted(q for q in p.iterdir() if q.name.endswith((".csv.gz", ".csv")))
        elif p.is_file():
            paths.append(p)
        else:
            print(f"{p}: not found", file=sys.stderr)
            return 2
    defaults = ", ".join(f"{t.name}={t.default:g}" for t in ImuHorizon.TUNABLES)
    print(f"IMU_Horizon defaults: {defaults}")
    cols = ["ours", *PEERS]
    print(
        f"{'trial':44s} {'set':3s} "
        + " ".join(f"{c:>9s}" for c in cols)
        + "  ours/best classical  ours/VQF"
    )
    datasets: dict[str, dict[str, Array]] = {}
    scores: dict[str, dict[str, float]] = {}
    t_ours = 0.0
    rows = 0
    for path in paths:
        name = trial_name(path)
        d = datasets[name] = load(path)
        t0 = time.perf_counter()
        q = run_ours(d)
        t_ours += time.perf_counter() - t0
        rows += len(q)
        s = {"ours": inclination_rms_deg(q, d["q_true"], d["movement"])}
        for peer, fn in PEERS.items():
            s[peer] = inclination_rms_deg(
                fn(d["t"], d["gyr"], d["acc"]), d["q_true"], d["movement"]
            )
        scores[name] = s
        best = min(s[p] for p in CLASSICAL)
        mark = "T" if name in TUNING else "C"
        print(
            f"{name:44s} {mark:3s} " + " ".join(f"{s[c]:8.2f}°" for c in cols)
            + f"  {s['ours'] / best:19.2f}  {s['ours'] / s['VQF']:8.2f}",
            flush=True,
        )  # fmt: skip
    for label, names in (
        ("mean, all", list(scores)),
        ("mean, tuning (T)", [n for n in scores if n in TUNING]),
        ("mean, check (C)", [n for n in scores if n not in TUNING]),
    ):
        if not names:
            continue
        means = {c: float(np.mean([scores[n][c] for n in names])) for c in cols}
        worst_cl = max(scores[n]["ours"] / min(scores[n][p] for p in CLASSICAL) for n in names)
        worst_vqf = max(scores[n]["ours"] / scores[n]["VQF"] for n in names)
        print(
            f"{label:48s} " + " ".join(f"{means[c]:8.2f}°" for c in cols)
            + f"  worst {worst_cl:13.2f}  worst {worst_vqf:.2f}"
        )  # fmt: skip
    print(f"ours: {rows} rows in {t_ours:.1f} s ({1e6 * t_ours / max(rows, 1):.1f} µs per update)")
    if args.grid:
        grid(datasets, scores)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
