"""Bit-exactness guard for the lockstep simulator's speed work (docs/PERFORMANCE.md).

A fixed lockstep scenario (seed 1: gyro calibration on the ground, arming, tilt and
heading steps at 10 Hz, a link loss long enough for the watchdog's failsafe descent,
the link back, disarm) and the digest of every :class:`SimRecord` it yields. Speed
optimisations of ``onboard/`` must not change a single simulated number.

Two digests:

* ``exact``: sha256 over ``repr`` of every value (all 17 significant digits). This is
  the one the optimisations were checked against, on this machine; run
  ``.venv/bin/python -m tests.onboard.test_sim_bitexact`` before and after a change.
* ``rounded``: every float to 9 significant digits, what the test compares (CPython's
  float arithmetic is IEEE and deterministic, but ``sin``/``cos``/``exp`` come from the
  platform's libm and may differ in the last bit on another machine; 9 digits leave 7
  digits of room for that).

The reference changed once on purpose (engineer "landdet", 2026-12-22): the land
detector counts a collective at LAND_THRUST_FRACTION of the hover thrust as airborne,
so this scenario's step to 0.55 is airborne at t = 1.2 s instead of at the estimated
speed's liftoff (the true liftoff is at 1.27 s): the attitude integrators and the
estimator's in-flight weighting start 70 ms earlier. With that one rule switched off the
old digest is reproduced exactly (docs/PERFORMANCE.md "Lockstep speed").
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

from onboard.sim import Simulation
from shared.ids import SetpointFlag
from shared.messages import Setpoint

ARM = int(SetpointFlag.ARM)
ROUNDED_DIGEST = "b41593efb3259485791d52734f84c030ee4ab0e49d095af9506a1b2ea18f1763"


def setpoint(t: float) -> Setpoint | None:
    """The scenario's ground station at 10 Hz; None = nothing sent (link loss)."""
    if t < 1.2:
        return Setpoint(0.0, 0.0, 0.0, 0.0, ARM)  # arm once the calibration is over
    if t < 3.0:
        k = int(t * 10.0 + 1e-9)
        ax = 4.0 if (k // 5) % 2 else -4.0
        ay = 2.0 if (k // 3) % 2 else -3.0
        return Setpoint(0.55, ax, ay, 20.0 if t > 2.0 else 0.0, ARM)
    if t < 5.5:
        return None  # link loss: watchdog after 1 s, failsafe descent
    if t < 6.5:
        return Setpoint(0.5, 2.0, 0.0, 20.0, ARM)  # link back: failsafe cleared
    return Setpoint(0.0, 0.0, 0.0, 20.0, 0)  # disarm


def records() -> Iterable[tuple[object, ...]]:
    sim = Simulation(seed=1)
    sim.step_until(1.0)  # arming is refused during the 1 s gyro calibration
    for rec in sim.run(6.0, setpoint):
        yield tuple(rec)
    yield (sim.fc.armed, sim.fc.failsafe, sim.fc.imu.bias, sim.world.touchdown_speed)


def _flat(v: object, fmt: str) -> str:
    if isinstance(v, tuple):
        return "(" + ",".join(_flat(x, fmt) for x in v) + ")"
    if isinstance(v, float):
        return format(v, fmt) if fmt else repr(v)
    return repr(v)


def digests() -> tuple[str, str, int]:
    exact = hashlib.sha256()
    rounded = hashlib.sha256()
    n = 0
    for rec in records():
        exact.update(_flat(rec, "").encode())
        rounded.update(_flat(rec, ".9g").encode())
        n += 1
    return exact.hexdigest(), rounded.hexdigest(), n


def test_lockstep_sequence_unchanged() -> None:
    _, rounded, n = digests()
    assert n == 3001
    assert rounded == ROUNDED_DIGEST


if __name__ == "__main__":
    e, r, count = digests()
    print(f"records {count}\nexact   {e}\nrounded {r}")
