"""The peer estimators the benchmarks compare IMU_Horizon with (the `bench` extra only).

Both take t [s], gyro [rad/s] and accel [g] arrays (N x 3) and return (N x 4)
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
