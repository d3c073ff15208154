"""Examples for ``quad-sim --help`` and ``quad-sim estimate --help`` (:mod:`shared.helptext`).

One table for both parsers that show them: the ``quad-sim`` tree (:func:`onboard.cli._parser`)
and ``quad-sim estimate``'s own (:func:`onboard.estimate._parser`).
"""

from __future__ import annotations

from shared.helptext import HelpTables

ESTIMATE_HELP = "run the attitude estimator alone over a recorded IMU CSV log"

TABLES = HelpTables(
    examples={
        "": [
            "quad-sim --pty-link /tmp/ttyQUAD   # then: relay --serial /tmp/ttyQUAD ...",
            "quad-sim --pty-link /tmp/ttyQUAD --seed 7 --truth-log truth.jsonl",
            "quad-sim --pty-link /tmp/ttyQUAD --config my-quad.toml",
            'quad-sim --fc betaflight --sitl "$(make -s betaflight-sitl)"',
            "quad-sim estimate imu.csv -o attitude.csv",
        ],
        "estimate": [
            "quad-sim estimate imu.csv > attitude.csv",
            "quad-sim estimate imu.csv -o attitude.csv --gyro-cal 2",
            "quad-sim estimate imu.csv -o attitude.csv --param acc_tau_s=0 --param bias_gain=0",
        ],
    }
)
