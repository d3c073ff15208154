"""quad-sim configuration: plant, MPU6050 and barometer models, loop rates and controller defaults.

Loaded from the TOML shipped in the package (``onboard/default.toml``) or from
the file given to ``quad-sim --config``, which replaces it (keys it leaves out
keep the built-in defaults). Every value is range checked by pydantic; a bad one
raises :class:`ConfigError` with a one-line message naming the key. No environment layer
(quad-sim is a simulator, configured by its file and flags); the file reading and the
error lines are ``shared.settings``'s, as for the ground station and the relay.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.settings import Invalid, Layers, SettingsError, read_toml

_STRICT = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

Pos = Annotated[float, Field(gt=0.0)]
NonNeg = Annotated[float, Field(ge=0.0)]


ConfigError = SettingsError
"""A configuration that cannot be used; ``str()`` is one line naming file and key."""


class RatesConfig(BaseModel):
    model_config = _STRICT
    control_hz: Annotated[int, Field(ge=50, le=2000)] = 500
    plant_hz: Annotated[int, Field(ge=100, le=20000)] = 1000

    @model_validator(mode="after")
    def _multiple(self) -> RatesConfig:
        if self.plant_hz % self.control_hz:
            raise ValueError("plant_hz must be a whole multiple of control_hz")
        return self


class PlantConfig(BaseModel):
    model_config = _STRICT
    mass_kg: Annotated[float, Field(gt=0.05, le=50.0)] = 1.0
    arm_m: Annotated[float, Field(gt=0.01, le=5.0)] = 0.30
    ixx: Pos = 0.017
    iyy: Pos = 0.017
    izz: Pos = 0.032
    k_t: Pos = 5.8e-6
    k_q_over_k_t: NonNeg = 0.016
    motor_tau_s: Annotated[float, Field(gt=0.0, le=1.0)] = 0.030
    omega_max_rad_s: Pos = 1300.6
    gravity: Pos = 9.80665
    linear_drag: NonNeg = 0.1
    rotor_drag: NonNeg = 0.4
    angular_drag: NonNeg = 0.002
    start_heading_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = 0.0
    contact_s: Annotated[float, Field(gt=0.0, le=1.0)] = 0.05

    @property
    def hover_command(self) -> float:
        """The motor command (0..1) at which four rotors carry the weight."""
        omega = math.sqrt(self.mass_kg * self.gravity / (4.0 * self.k_t))
        return omega / self.omega_max_rad_s


class SensorConfig(BaseModel):
    model_config = _STRICT
    gyro_range_dps: Annotated[float, Field(gt=0.0, le=10000.0)] = 2000.0
    accel_range_g: Annotated[float, Field(gt=0.0, le=64.0)] = 8.0
    gyro_noise_dps_rthz: NonNeg = 0.005
    accel_noise_ug_rthz: NonNeg = 400.0
    gyro_bias_dps: NonNeg = 2.0
    gyro_drift_dps_per_min: NonNeg = 0.0
    accel_bias_mg: NonNeg = 8.0
    dlpf_hz: NonNeg = 42.0
    adc_bits: Annotated[int, Field(ge=0, le=32)] = 16
    vib_accel_g: NonNeg = 0.4
    vib_gyro_dps: NonNeg = 3.0


class BaroConfig(BaseModel):
    """The barometer model (onboard/baro.py; docs/ONBOARD.md "The barometer model")."""

    model_config = _STRICT
    rate_hz: Annotated[float, Field(ge=0.0, le=200.0)] = 50.0
    """Output data rate; 0 = no barometer on the vehicle."""
    noise_pa: NonNeg = 1.2
    lag_s: Annotated[float, Field(ge=0.0, le=2.0)] = 0.03
    quant_pa: NonNeg = 0.16
    offset_pa: NonNeg = 50.0
    drift_pa_per_min: NonNeg = 1.0


class SimConfig(BaseModel):
    model_config = _STRICT
    rates: RatesConfig = RatesConfig()
    plant: PlantConfig = PlantConfig()
    sensor: SensorConfig = SensorConfig()
    baro: BaroConfig = BaroConfig()
    controller: dict[str, dict[str, float]] = {}
    """Overrides of firmware tunables: ``{MODULE_NAME: {param_name: value}}``."""


def parse_config(data: dict[str, object], source: str = "config") -> SimConfig:
    """Validate a TOML table; raises ConfigError naming the first bad key."""
    layers = Layers("", ())  # no environment layer: one file, all of it from ``source``
    layers.add(data, source)
    try:
        return layers.build(SimConfig)
    except Invalid as exc:
        raise ConfigError(f"{source}: {exc.loc or '(top level)'}: {exc.error['msg']}") from None


def load_config(path: str | Path | None = None) -> SimConfig:
    """The default configuration, or the one in ``path`` (which replaces it)."""
    if path is None:
        text = resources.files("onboard").joinpath("default.toml").read_text("utf-8")
        return parse_config(tomllib.loads(text), "onboard/default.toml")
    return parse_config(read_toml(Path(path)), str(path))
