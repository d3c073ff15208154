"""The barometer: the ISA pressure of a height, and the sensor model on the plant side.

The vehicle carries a barometer beside the MPU6050, as real flight controllers do (a
BMP280 or MS5611 on the same I2C bus). :class:`Barometer` is its model, sampled by
:class:`onboard.world.World` from the plant's TRUE height; the firmware
(:meth:`onboard.firmware.FlightController.on_baro`) turns the pressure back into a
height with :func:`altitude_m` and fuses it into the vertical estimate
(:mod:`onboard.vertical`). Betaflight SITL gets the same reading in its FDM packet
(:mod:`onboard.betaflight_sitl`).

Per output sample (``rate_hz``, 50 Hz by default; docs/ONBOARD.md "The barometer model"):

* the ISA static pressure of the true height above a sea-level field, :func:`pressure_pa`;
* a first-order lag ``lag_s`` (the sensor's response and its IIR filter);
* an offset: per run ``N(0, offset_pa)`` (absolute accuracy, which the firmware zeroes
  on the ground) plus a linear drift ``drift_pa_per_min`` with a random sign (the
  sensor warming in flight);
* white noise of ``noise_pa`` RMS (the output's, after the sensor's filter), then the
  output quantised to ``quant_pa``.

Its random numbers come from its own generator (seeded from the simulation's without
drawing from it), so the plant's and the MPU6050's random sequences are the same with
and without a barometer.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable

from onboard.config import BaroConfig

STANDARD_PRESSURE_PA = 101325.0
"""ISA sea-level pressure (Pa)."""
_ISA_K = 2.25577e-5
"""ISA troposphere: ``p = p0 (1 - _ISA_K h)^_ISA_N`` (h in m)."""
_ISA_N = 5.25588
_BARO_SALT = 0xBA20_5EED
"""Mixed into the seed of the barometer's generator (forked from the simulation's)."""

BaroFault = Callable[[float], float]
"""A fault injected into the model: the healthy reading (Pa) -> what the sensor outputs."""


def pressure_pa(height_m: float) -> float:
    """ISA static pressure at ``height_m`` above a sea-level field."""
    return STANDARD_PRESSURE_PA * math.pow(1.0 - _ISA_K * height_m, _ISA_N)


def altitude_m(pressure: float) -> float:
    """The ISA height of a static pressure (the inverse of :func:`pressure_pa`)."""
    return (1.0 - math.pow(pressure / STANDARD_PRESSURE_PA, 1.0 / _ISA_N)) / _ISA_K


def fork_rng(rng: random.Random) -> random.Random:
    """A generator for the barometer, seeded from ``rng``'s state without drawing from it."""
    copy = random.Random()
    copy.setstate(rng.getstate())
    return random.Random(copy.getrandbits(64) ^ _BARO_SALT)


class Barometer:
    """The sensor model. :meth:`sample` once per output period with the true height."""

    def __init__(self, config: BaroConfig, rng: random.Random) -> None:
        self.config = config
        self.rng = rng
        self.period_s = 1.0 / config.rate_hz if config.rate_hz > 0.0 else math.inf
        self._lag = 1.0 - math.exp(-self.period_s / config.lag_s) if config.lag_s > 0.0 else 1.0
        self.offset_pa = rng.gauss(0.0, config.offset_pa) if config.offset_pa > 0.0 else 0.0
        """The per-run offset (Pa)."""
        dr = config.drift_pa_per_min / 60.0
        self.drift_pa_per_s = dr if rng.random() < 0.5 else -dr
        """The offset's drift (Pa/s)."""
        self._p: float | None = None
        self.pa = STANDARD_PRESSURE_PA
        """The latest output (Pa)."""
        self.fault: BaroFault | None = None
        """A failure to simulate (tests, benches): maps the healthy output to the faulty one."""

    def sample(self, t: float, height_m: float) -> float:
        """The output at time ``t`` (s) with the vehicle at true ``height_m``."""
        c = self.config
        p_true = pressure_pa(height_m)
        p = p_true if self._p is None else self._p + (p_true - self._p) * self._lag
        self._p = p
        out = p + self.offset_pa + self.drift_pa_per_s * t
        if c.noise_pa > 0.0:
            out += self.rng.gauss(0.0, c.noise_pa)
        q = c.quant_pa
        if q > 0.0:
            out = round(out / q) * q
        if self.fault is not None:
            out = self.fault(out)
        self.pa = out
        return out
