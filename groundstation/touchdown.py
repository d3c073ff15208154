"""How a flight came down: touchdown speed, height of fall, a disarm in the air.

Pure: fed height samples (time, height above the take-off point, vertical speed, and
whether the controller was armed, when the source knows) in time order, from whichever
source the flight has, best first: the simulator's truth log (50 Hz, true position and
velocity), the flight log's ``truth`` records (``--sim``), the controller's ``vertical``
telemetry (its own estimate, 10 Hz). :meth:`Descent.result` says what happened:

* a **touchdown** is the last time the vehicle came from the air (height ≥
  :data:`AIR_M`) to the ground (height < :data:`GROUND_M`); its speed is the fastest
  downward speed in :data:`IMPACT_WINDOW_S` around it (the ground stops it at once);
* its **height of fall** is where the descent that ended in it began (the last sample
  that was not descending faster than :data:`DESCENDING_M_S`);
* a touchdown faster than :data:`HARD_LANDING_M_S` is a **hard landing**, faster than
  :data:`CRASH_M_S` a **crash**;
* a **disarm in the air**: armed -> disarmed while the height was ≥ :data:`AIR_M` (the
  truth log's ``armed``; or, from the flight log, the ground station's disarm at a height
  the samples put in the air). When the log ends during that fall (the simulator is
  stopped right after the ground station's disarm), the fall is classified by the speed
  of a free fall from that height (:attr:`Landing.expected_m_s`), and said to be that.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

AIR_M = 0.2
"""At or above this height the vehicle is in the air (a disarm there is a fall)."""
GROUND_M = 0.05
"""Below this height the vehicle is on the ground (the report's lift-off threshold)."""
HARD_LANDING_M_S = 1.5
"""A touchdown faster than this is a hard landing (the safe bar)."""
CRASH_M_S = 3.0
"""A touchdown faster than this is a crash (a fall of ~0.5 m or more)."""
IMPACT_WINDOW_S = 0.3
"""The touchdown speed is the fastest descent this long before (and after) the contact."""
DESCENDING_M_S = 0.1
G_M_S2 = 9.81


@dataclass(frozen=True, slots=True)
class Landing:
    speed_m_s: float | None
    """Downward speed at the last touchdown (None: the log has no touchdown)."""
    fall_height_m: float | None
    """Height where the descent that ended in it began."""
    at_s: float | None
    disarm_in_air_m: float | None
    """Height of a disarm in the air (the first one), None when there was none."""
    disarm_in_air_s: float | None
    hardest_m_s: float | None
    """The fastest of all touchdowns (a bounce, or an earlier landing)."""
    source: str

    @property
    def expected_m_s(self) -> float | None:
        """A disarm in the air with no touchdown in the log (the log ended during the
        fall): the speed of a free fall from that height, sqrt(2 g h)."""
        if self.speed_m_s is not None or self.disarm_in_air_m is None:
            return None
        return math.sqrt(2.0 * G_M_S2 * self.disarm_in_air_m)

    @property
    def kind(self) -> str:
        """'none', 'landing', 'hard landing' or 'crash' (for a fall that the log does
        not see end: what its free fall would be)."""
        v = self.speed_m_s if self.speed_m_s is not None else self.expected_m_s
        if v is None:
            return "none"
        if v > CRASH_M_S:
            return "crash"
        if v > HARD_LANDING_M_S:
            return "hard landing"
        return "landing"

    @property
    def gentle(self) -> bool:
        """Came down at a safe speed and was not disarmed in the air."""
        return self.kind == "landing" and self.disarm_in_air_m is None

    def words(self) -> str:
        """The touchdown in words: 'landed at 0.42 m/s', 'crashed at 4.1 m/s after a
        fall from 1.19 m', ..."""
        v, h = self.speed_m_s, self.fall_height_m
        if v is None:
            expected = self.expected_m_s
            if expected is not None and self.disarm_in_air_m is not None:
                return (
                    f"fell from {self.disarm_in_air_m:.2f} m ({self.kind}: the log ends "
                    f"before the touchdown, ~{expected:.1f} m/s in free fall)"
                )
            return "no touchdown in the log"
        fall = f" after a fall from {h:.2f} m" if h is not None and h >= AIR_M else ""
        if self.kind == "crash":
            return f"crashed: hit the ground at {v:.1f} m/s{fall}"
        if self.kind == "hard landing":
            return f"hard landing at {v:.1f} m/s{fall}"
        return f"landed at {v:.2f} m/s"


class Descent:
    """Fed samples in time order; :meth:`result` at the end."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.samples = 0
        self._recent: deque[tuple[float, float]] = deque()
        """(t, downward speed) of the last IMPACT_WINDOW_S."""
        self._in_air = False
        self._top: float | None = None
        self._pending: tuple[float, float, float | None] | None = None
        """A touchdown being measured: (t, speed so far, fall height)."""
        self._landings: list[tuple[float, float, float | None]] = []
        self._armed: bool | None = None
        self._h = 0.0
        self._disarm: tuple[float, float] | None = None

    def sample(self, t: float, height: float, vz: float, armed: bool | None = None) -> None:
        self.samples += 1
        down = max(0.0, -vz)
        self._recent.append((t, down))
        while self._recent and t - self._recent[0][0] > IMPACT_WINDOW_S:
            self._recent.popleft()
        if self._pending is not None:
            t0, v, fall = self._pending
            if t - t0 <= IMPACT_WINDOW_S:
                self._pending = (t0, max(v, down), fall)
            else:
                self._landings.append(self._pending)
                self._pending = None
        if height >= AIR_M:
            self._in_air = True
        elif height < GROUND_M and self._in_air:
            self._in_air = False
            if self._pending is not None:
                self._landings.append(self._pending)
            self._pending = (t, max(v for _, v in self._recent), self._top)
        if vz > -DESCENDING_M_S or self._top is None:
            self._top = height
        if armed is not None:
            if self._armed and not armed:
                self._disarmed(t, height)
            self._armed = armed
        self._h = height

    def disarmed(self, t: float) -> None:
        """The ground station disarmed at ``t`` (for sources without an armed flag)."""
        self._disarmed(t, self._h)

    def _disarmed(self, t: float, height: float) -> None:
        if self._disarm is None and height >= AIR_M:
            self._disarm = (t, height)

    def result(self) -> Landing:
        landings = list(self._landings)
        if self._pending is not None:
            landings.append(self._pending)
        last = landings[-1] if landings else None
        return Landing(
            speed_m_s=None if last is None else last[1],
            fall_height_m=None if last is None else last[2],
            at_s=None if last is None else last[0],
            disarm_in_air_m=None if self._disarm is None else self._disarm[1],
            disarm_in_air_s=None if self._disarm is None else self._disarm[0],
            hardest_m_s=max((x[1] for x in landings), default=None),
            source=self.source,
        )
