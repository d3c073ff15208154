"""IMU_Horizon on real data: an excerpt of one BROAD trial (tests/data/broad/README.md).

Generous bounds only; the full 24-trial comparison is bench/estimator_broad.py.
"""

from __future__ import annotations

import gzip
import io
import math
from pathlib import Path

from onboard.estimate import run
from onboard.imu_horizon import ImuHorizon
from shared import quaternion as Q

EXCERPT = (
    Path(__file__).parent / "data" / "broad" / "15_undisturbed_fast_translation_A_30-60s.csv.gz"
)
MADGWICK_DEG = 1.12
"""ahrs Madgwick (default gain) on the excerpt (tests/data/broad/README.md)."""


def inclination_rms_deg(est: ImuHorizon) -> float:
    """Run ``est`` over the excerpt through ``quad-sim estimate``'s reader and writer;
    the BROAD score: RMS over movement rows of 2·acos(sqrt(e_w² + e_z²)), e = q ⊗ q_true⁻¹."""
    out = io.StringIO()
    with gzip.open(EXCERPT, "rt", newline="") as f:
        summary = run(est, str(EXCERPT), f, out)
    assert summary.rows == 8571
    with gzip.open(EXCERPT, "rt", newline="") as f:
        truth = [line.split(",") for line in f.read().splitlines()[1:]]
    sq = 0.0
    n = 0
    for est_row, row in zip(out.getvalue().splitlines()[1:], truth, strict=True):
        if row[11] != "1" or "nan" in row[7:11]:
            continue
        q = tuple(float(v) for v in est_row.split(",")[1:5])
        qt = (float(row[7]), -float(row[8]), -float(row[9]), -float(row[10]))
        e = Q.mul((q[0], q[1], q[2], q[3]), qt)
        c = min(1.0, math.sqrt((e[0] ** 2 + e[3] ** 2) / (Q.norm(e) ** 2)))
        sq += math.degrees(2.0 * math.acos(c)) ** 2
        n += 1
    assert n > 5000  # the movement rows
    return math.sqrt(sq / n)


def test_defaults_beat_madgwick_clearly_on_fast_translation() -> None:
    ours = inclination_rms_deg(ImuHorizon())
    assert ours < MADGWICK_DEG / 2.0  # measured 0.29°


def test_the_at_rest_filter_is_what_makes_the_difference() -> None:
    seed = ImuHorizon()
    seed.acc_tau_s = 0.0  # the seed's filter (as in flight) also at rest
    # measured 1.35° against 0.29°: the seed's filter follows the motion's acceleration
    assert inclination_rms_deg(seed) > 3.0 * inclination_rms_deg(ImuHorizon())
