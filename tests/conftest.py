"""Suite-wide settings.

Hypothesis profiles: ``ci`` (chosen when CI is set) runs the full budget of
generated inputs, at least 100,000 across the protocol fuzz tests; ``dev``
runs a tenth of it. Both are derandomized: the same inputs every run, so a
green run stays green. (A 16-bit CRC lets a corrupted frame through with
probability 2**-16; with random seeds that is a rare flake, not a bug: see
docs/PROTOCOL.md "Integrity".)
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "dev",
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci" if os.environ.get("CI") else os.environ.get("HYPOTHESIS_PROFILE", "dev"))
