"""5 deg step response on each tilt axis, in lockstep simulation, with plots.

    .venv/bin/python bench/sim_step.py [--seed 1] [--duration 3] [--est NAME=VALUE ...]
                                       [--out docs/img] [--suffix S]

Arms, climbs, hovers 2 s (hover statistics), then commands a 5 deg step on
angle_x, and in a second run on angle_y, for 3 s. Prints rise time (10-90 %),
overshoot, settling time (5 % band), steady-state error (mean of the last
second) for the controller's measured angle and for the plant's true angle
(relative to its value before the step), and the hover noise. Writes
``sim_step_x.png`` / ``sim_step_y.png`` (matplotlib, Agg) into ``--out``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from onboard.steptest import hover_stats, step_metrics, step_response


def fmt(v: float, unit: str) -> str:
    return "never" if not math.isfinite(v) else f"{v:.3f}{unit}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--amplitude", type=float, default=5.0)
    ap.add_argument(
        "--duration", type=float, default=3.0, help="seconds after the step (default 3)"
    )
    ap.add_argument("--acc-weight", type=float, default=None, help="IMU_HORIZON acc_weight")
    ap.add_argument(
        "--est",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="any IMU_HORIZON parameter for the run (repeatable)",
    )
    ap.add_argument("--out", type=Path, default=Path("docs/img"))
    ap.add_argument("--suffix", default="", help="appended to the PNG names")
    args = ap.parse_args()
    est = {} if args.acc_weight is None else {"acc_weight": args.acc_weight}
    for item in args.est:
        name, _, value = item.partition("=")
        est[name.strip()] = float(value)
    args.out.mkdir(parents=True, exist_ok=True)
    print(
        "| axis | signal | rise (s) | overshoot (%) | settling 5 % (s) | steady-state error (deg) |"
    )
    print("|---|---|---|---|---|---|")
    hover_lines = []
    for axis, name in ((0, "x"), (1, "y")):
        r = step_response(
            seed=args.seed,
            axis=axis,
            amplitude=args.amplitude,
            duration=args.duration,
            estimator=est,
        )
        for label, y in (("measured (estimate)", r.est), ("true (plant)", r.true)):
            m = step_metrics(r.t, y, r.amplitude)
            print(
                f"| angle_{name} | {label} | {fmt(m.rise_s, '')} | {m.overshoot_pct:.1f} | "
                f"{fmt(m.settling_s, '')} | {m.ss_error_deg:.3f} |"
            )
        n05 = sum(1 for ti in r.t if ti < 0.5)
        peak = (max(r.true[:n05]) - r.amplitude) / r.amplitude * 100.0
        hover_lines.append(
            f"angle_{name}: true overshoot within the first 0.5 s (the loop's own): {peak:.1f} %"
        )
        h = hover_stats(r)
        hover_lines.append(
            f"hover before the angle_{name} step: measured angle std "
            f"{h['angle_std_deg']:.3f} deg, true rate std {h['rate_std_dps']:.3f} deg/s"
        )
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        ax1.plot(r.t, [r.amplitude] * len(r.t), "k--", lw=1, label="setpoint")
        ax1.plot(r.t, r.est, label="measured (IMU_Horizon estimate)")
        ax1.plot(r.t, r.true, label="true (plant), relative to pre-step")
        ax1.axhspan(0.95 * r.amplitude, 1.05 * r.amplitude, color="g", alpha=0.1, lw=0)
        ax1.set_ylabel(f"angle_{name} (deg)")
        ax1.legend(loc="lower right")
        title = f"{r.amplitude:g} deg step on angle_{name}, seed {args.seed}"
        if est:
            title += ", " + ", ".join(f"{k} {v:g}" for k, v in est.items())
        ax1.set_title(title)
        ax2.plot(r.t, r.rate, label="true body rate")
        ax2.set_ylabel("rate (deg/s)")
        ax2.set_xlabel("time since step (s)")
        ax2.legend(loc="upper right")
        fig.tight_layout()
        path = args.out / f"sim_step_{name}{args.suffix}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        print(f"\n(plot: {path})\n" if axis == 1 else "", end="")
    for line in hover_lines:
        print(line)
    print(
        f"(steady-state error: |mean over the last second| - step, i.e. "
        f"{args.duration - 1:g}-{args.duration:g} s after the step; overshoot: peak over "
        f"the {args.duration:g} s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
