"""The peer estimators the benchmarks compare IMU_Horizon with (the `bench` extra only).

All take t [s], gyro [rad/s] and accel [g] arrays (N x 3) and return (N x 4)
quaternions (w, x, y, z), body -> world, Z up, as ours.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def run_imufusion(ts: Array, gyr: Array, acc: Array) -> Array:
    """imufusion.Ahrs with the BROAD README's settings: gain 0.5, acceleration
    rejection 10°, 6-axis, NWU (Z up). The sample period follows the time stamps."""
    import imufusion

    dt = float(np.median(np.diff(ts)))
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(
        imufusion.AhrsSettings(
            sample_rate=1.0 / dt,
            convention=imufusion.CONVENTION_NWU,
            gain=0.5,
            gyroscope_range=2000.0,
            acceleration_rejection=10.0,
            magnetic_rejection=10.0,
            rejection_timeout=5.0,
        )
    )
    gyr_dps = np.degrees(gyr)
    out = np.empty((len(ts), 4))
    prev = ts[0]
    for i in range(len(ts)):
        ahrs.set_sample_period(float(ts[i] - prev) if i else dt)
        prev = ts[i]
        ahrs.update_no_magnetometer(gyr_dps[i], acc[i])
        out[i] = ahrs.get_quaternion()
    return out


def run_madgwick(ts: Array, gyr: Array, acc: Array) -> Array:
    """The `ahrs` package's Madgwick, default gain (0.033), at the median sample rate.

    ahrs: q = (w, x, y, z), Hamilton, body -> world (q̇ = ½ q ⊗ ω), as ours; it
    normalises the accelerometer, so g units are fine.
    """
    from ahrs.filters import Madgwick

    dt = float(np.median(np.diff(ts)))
    return np.asarray(Madgwick(gyr=gyr, acc=acc, frequency=1.0 / dt).Q, dtype=np.float64)


def run_mahony(ts: Array, gyr: Array, acc: Array) -> Array:
    """The `ahrs` package's Mahony, default gains (k_P 1, k_I 0.3), at the median rate."""
    from ahrs.filters import Mahony

    dt = float(np.median(np.diff(ts)))
    return np.asarray(Mahony(gyr=gyr, acc=acc, frequency=1.0 / dt).Q, dtype=np.float64)


STANDARD_GRAVITY = 9.80665
"""m/s² per g (VQF takes the accelerometer in m/s²: its rest threshold is in those units)."""


def run_vqf(ts: Array, gyr: Array, acc: Array) -> Array:
    """VQF 2.x (Laidig and Seel 2023) online, 6-axis, default parameters: the causal
    real-time filter (``VQF.updateBatch``), at the median sample period. Its ``quat6D``
    rotates sensor vectors into an east-north-up frame, (w, x, y, z), as ours."""
    from vqf import VQF

    dt = float(np.median(np.diff(ts)))
    est = VQF(dt)
    out = est.updateBatch(
        np.ascontiguousarray(gyr, dtype=np.float64),
        np.ascontiguousarray(acc * STANDARD_GRAVITY, dtype=np.float64),
    )
    return np.asarray(out["quat6D"], dtype=np.float64)
