"""MAVLink parameter names for the controller's parameters: one stable name each, pure.

MAVLink names a parameter with at most 16 characters and no module; the controller's
Connection protocol names it by module and parameter (LIST_SUPPORTED, LIST_PARAM). The
one mapping between the two is here:

* the name is ``PREFIX_NAME``: the module's prefix (:data:`MODULE_PREFIX`) and the
  parameter's own name in capitals (``ATTITUDE_CTRL angle_kp`` -> ``ATC_ANGLE_KP``);
* a name that does not fit in 16 characters has its spelling in :data:`SHORT_NAMES`
  (``CONNECTION failsafe_duration`` -> ``CON_FS_DURATION``): every parameter of the
  project's controller and of the relay's Betaflight backend is covered (tested);
* a parameter this table has never heard of (another controller) still gets a stable
  name: the first 13 characters and two hex digits of a CRC of the whole name.

A name depends only on (module, parameter), never on the order or the other parameters,
so a GCS's saved parameter files stay valid. docs/OPERATOR.md "With QGroundControl or
MAVProxy" has the table (:func:`doc_rows`; ``tests/groundstation/test_mavlink_unit.py``
checks the document against it).
"""

from __future__ import annotations

import binascii
from collections.abc import Iterable
from dataclasses import dataclass

from shared.messages import ParamInfo

MAX_NAME_LEN = 16
"""MAVLink's param_id: 16 characters, no terminator when all are used."""

MODULE_PREFIX: dict[str, str] = {
    "MPU6050": "MPU",
    "IMU_HORIZON": "IMU",
    "ATTITUDE_CTRL": "ATC",
    "PWM_OUT": "PWM",
    "CONNECTION": "CON",
}
"""Module name (LIST_SUPPORTED, any case) -> the prefix of its parameters' MAVLink names."""

SHORT_NAMES: dict[tuple[str, str], str] = {
    ("IMU_HORIZON", "corr_rate_min"): "IMU_CORR_RT_MIN",
    ("IMU_HORIZON", "max_corr_rate"): "IMU_MAX_CORR_RT",
    ("IMU_HORIZON", "bias_rate_cutoff"): "IMU_BIAS_RT_CUT",
    ("IMU_HORIZON", "startup_weight"): "IMU_STARTUP_WGT",
    ("IMU_HORIZON", "flight_corr_scale"): "IMU_FLT_CORR_SCL",
    ("IMU_HORIZON", "flight_bias_scale"): "IMU_FLT_BIAS_SCL",
    ("IMU_HORIZON", "flight_drag_tau_s"): "IMU_FLT_DRAG_TAU",
    ("IMU_HORIZON", "flight_acc_lpf_hz"): "IMU_FLT_ACC_LPF",
    ("IMU_HORIZON", "rest_bias_tau_s"): "IMU_RST_BIAS_TAU",
    ("ATTITUDE_CTRL", "angle_i_limit"): "ATC_ANG_I_LIMIT",
    ("ATTITUDE_CTRL", "rate_d_lpf_hz"): "ATC_RATE_D_LPF",
    ("ATTITUDE_CTRL", "tilt_out_limit"): "ATC_TILT_OUT_LIM",
    ("ATTITUDE_CTRL", "yaw_rate_limit"): "ATC_YAW_RATE_LIM",
    ("ATTITUDE_CTRL", "yaw_out_limit"): "ATC_YAW_OUT_LIM",
    ("ATTITUDE_CTRL", "angle_strength"): "ATC_ANG_STRENGTH",  # Betaflight (relay --fc betaflight)
    ("ATTITUDE_CTRL", "pitch_rc_rate"): "ATC_PITCH_RC_RT",  # Betaflight
    ("CONNECTION", "watchdog_timeout"): "CON_WDOG_TIMEOUT",
    ("CONNECTION", "failsafe_power"): "CON_FS_POWER",
    ("CONNECTION", "failsafe_duration"): "CON_FS_DURATION",
}
"""(module, parameter) -> its MAVLink name, for the names ``PREFIX_NAME`` does not fit."""


def module_prefix(module: str, module_id: int) -> str:
    return MODULE_PREFIX.get(module.upper(), f"M{module_id}")


def mavlink_name(module: str, param: str, module_id: int = 0) -> str:
    """The MAVLink name (at most 16 characters) of ``module``'s parameter ``param``."""
    short = SHORT_NAMES.get((module.upper(), param))
    if short is not None:
        return short
    full = f"{module_prefix(module, module_id)}_{param.upper()}"
    if len(full) <= MAX_NAME_LEN:
        return full
    crc = binascii.crc32(f"{module.upper()}.{param}".encode()) & 0xFF
    return f"{full[:13]}_{crc:02X}"


@dataclass(frozen=True, slots=True)
class MavParam:
    """One controller parameter as MAVLink sees it: its name and index, and where it lives."""

    name: str
    index: int
    module_id: int
    module: str
    info: ParamInfo

    @property
    def value(self) -> float:
        return float(self.info.value)


class ParamTable:
    """The controller's parameters in a stable order (module id, then parameter id)."""

    def __init__(self, modules: Iterable[tuple[int, str, Iterable[ParamInfo]]]) -> None:
        rows: list[MavParam] = []
        for mid, mname, params in sorted(modules, key=lambda m: m[0]):
            for p in sorted(params, key=lambda p: p.param):
                rows.append(MavParam(mavlink_name(mname, p.name, mid), len(rows), mid, mname, p))
        self.rows = rows
        self._by_name = {r.name: r for r in rows}

    def __len__(self) -> int:
        return len(self.rows)

    def by_name(self, name: str) -> MavParam | None:
        return self._by_name.get(name.strip().upper())

    def by_index(self, index: int) -> MavParam | None:
        return self.rows[index] if 0 <= index < len(self.rows) else None

    def updated(self, row: MavParam, info: ParamInfo) -> MavParam:
        """``row`` with its value as the controller now reports it (the table keeps it)."""
        new = MavParam(row.name, row.index, row.module_id, row.module, info)
        self.rows[row.index] = new
        self._by_name[new.name] = new
        return new


def doc_rows(known: Iterable[tuple[str, str]]) -> list[str]:
    """The document's table rows ``| MAVLINK_NAME | MODULE | param |`` for ``known``."""
    return [f"| `{mavlink_name(m, p)}` | {m} | `{p}` |" for m, p in known]
