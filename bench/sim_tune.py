"""Gain search for ATTITUDE_CTRL in lockstep simulation (one command).

    .venv/bin/python bench/sim_tune.py [--seeds 1 2] [--est NAME=VALUE ...] [--quick]

(the documented search: ``--seeds 1 2 --est acc_weight=0 --est bias_gain=0``)

A grid over the tilt gains (angle_kp, rate_kp, rate_kd, rate_ki); each set flies
the 5 deg step of onboard.steptest on the X and Y axes for every seed. A set is
admissible when, on every run, the measured angle overshoots < 8 %, its
steady-state error is < 0.2 deg, the true body rate in hover has a std
< 1 deg/s and the true angle overshoots < 10 % within the first 0.5 s (later
the truth drifts with the estimator's in-flight error, see docs/ONBOARD.md
"Estimator in flight"; ``--est`` sets the estimator for the search). Among the
admissible sets the one with the smallest worst-case settling time (5 % band)
wins; ties go to the smaller rise time. Prints a table of the best ten.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time

from onboard.steptest import hover_stats, step_metrics, step_response


def evaluate(gains: dict[str, float], seeds: list[int], est: dict[str, float]) -> dict[str, float]:
    worst = {"settle": 0.0, "rise": 0.0, "over": 0.0, "ss": 0.0, "true_over": 0.0, "hover": 0.0}
    for seed in seeds:
        for axis in (0, 1):
            r = step_response(
                seed=seed, axis=axis, duration=3.0, hover_s=1.0, gains=gains, estimator=est
            )
            m = step_metrics(r.t, r.est, r.amplitude)
            n1 = sum(1 for ti in r.t if ti < 0.5)
            mt = step_metrics(r.t[:n1], r.true[:n1], r.amplitude)
            h = hover_stats(r)
            worst["settle"] = max(worst["settle"], m.settling_s)
            worst["rise"] = max(worst["rise"], m.rise_s)
            worst["over"] = max(worst["over"], m.overshoot_pct)
            worst["ss"] = max(worst["ss"], m.ss_error_deg)
            worst["true_over"] = max(worst["true_over"], mt.overshoot_pct)
            worst["hover"] = max(worst["hover"], h["rate_std_dps"])
    return worst


def admissible(w: dict[str, float]) -> bool:
    return w["over"] < 8.0 and w["ss"] < 0.2 and w["hover"] < 1.0 and w["true_over"] < 10.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--quick", action="store_true", help="a small grid (smoke test)")
    ap.add_argument(
        "--est",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="IMU_HORIZON parameter for the search (repeatable; default: its defaults)",
    )
    args = ap.parse_args()
    if args.quick:
        grid = {
            "angle_kp": [6.0, 10.0],
            "rate_kp": [0.0012],
            "rate_kd": [0.0],
            "rate_ki": [0.01],
        }
    else:
        grid = {
            "angle_kp": [6.0, 8.0, 10.0, 12.0, 15.0, 18.0],
            "rate_kp": [0.0012, 0.0016, 0.002, 0.0025, 0.003],
            "rate_kd": [0.0, 1e-5, 2e-5],
            "rate_ki": [0.005, 0.02],
        }
    est = {}
    for item in args.est:
        name, _, value = item.partition("=")
        est[name.strip()] = float(value)
    names = list(grid)
    rows = []
    t0 = time.perf_counter()
    for values in itertools.product(*(grid[n] for n in names)):
        gains = dict(zip(names, values, strict=True))
        w = evaluate(gains, args.seeds, est)
        rows.append((gains, w))
    wall = time.perf_counter() - t0
    ok = [r for r in rows if admissible(r[1])]
    ok.sort(key=lambda r: (r[1]["settle"], r[1]["rise"]))
    print(
        f"{len(rows)} gain sets x {len(args.seeds)} seeds x 2 axes in {wall:.0f} s; "
        f"{len(ok)} admissible"
    )
    hdr = " ".join(f"{n:>9}" for n in names)
    print(f"{hdr} | settle_s   rise_s  over_%   ss_deg  true_over_%  hover_dps")
    for gains, w in (ok or sorted(rows, key=lambda r: r[1]["settle"]))[:10]:
        vals = " ".join(f"{gains[n]:9.4g}" for n in names)
        print(
            f"{vals} | {w['settle']:8.3f} {w['rise']:8.3f} {w['over']:7.2f} {w['ss']:8.3f}"
            f" {w['true_over']:12.2f} {w['hover']:10.3f}"
        )
    if not ok:
        print("no admissible set", file=sys.stderr)
        return 1
    best = ok[0][0]
    print("best:", ", ".join(f"{k} = {v:g}" for k, v in best.items()))
    return 0 if math.isfinite(ok[0][1]["settle"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
