"""The touchdown analysis of the reports (groundstation.touchdown), on sampled heights."""

from __future__ import annotations

import math

from groundstation.touchdown import Descent


def _fly(d: Descent, top: float, descent_m_s: float, armed_until: float | None = None) -> None:
    """Climb to ``top`` at 0.5 m/s, then come down at ``descent_m_s`` (or fall freely
    once disarmed at ``armed_until`` s); 50 Hz."""
    t, h, vz = 0.0, 0.0, 0.5
    while h < top:
        d.sample(t, h, vz, True)
        t, h = t + 0.02, h + 0.01
    vz = -descent_m_s
    while h > 0.0:
        armed = armed_until is None or t < armed_until
        if not armed:
            vz -= 9.81 * 0.02
        d.sample(t, h, vz, armed)
        t, h = t + 0.02, h + vz * 0.02
    d.sample(t, 0.0, 0.0, False)
    d.sample(t + 0.5, 0.0, 0.0, False)


def test_a_gentle_landing_gives_its_speed() -> None:
    d = Descent("test")
    _fly(d, 1.2, 0.6)
    ld = d.result()
    assert ld.kind == "landing" and ld.gentle
    assert math.isclose(ld.speed_m_s or 0.0, 0.6, abs_tol=0.01)
    assert ld.disarm_in_air_m is None
    assert ld.words() == "landed at 0.60 m/s"


def test_a_disarm_in_the_air_is_a_fall_and_a_crash() -> None:
    d = Descent("test")
    _fly(d, 1.2, 0.0, armed_until=2.5)
    ld = d.result()
    assert ld.disarm_in_air_m is not None and ld.disarm_in_air_m > 1.1
    assert ld.kind == "crash" and (ld.speed_m_s or 0.0) > 4.5
    assert ld.fall_height_m is not None and ld.fall_height_m > 1.1
    assert ld.words().startswith("crashed: hit the ground at 4.")


def test_a_log_that_ends_during_the_fall_says_what_the_fall_would_be() -> None:
    d = Descent("test")
    t, h = 0.0, 0.0
    while h < 1.2:
        d.sample(t, h, 0.5, True)
        t, h = t + 0.02, h + 0.01
    d.sample(t, 1.2, 0.0, False)  # disarmed at 1.2 m ...
    d.sample(t + 0.2, 1.0, -2.0, False)  # ... and the log ends in the fall
    ld = d.result()
    assert ld.speed_m_s is None and ld.kind == "crash"
    assert math.isclose(ld.expected_m_s or 0.0, math.sqrt(2 * 9.81 * 1.2), rel_tol=1e-6)
    assert "fell from 1.20 m (crash" in ld.words()
