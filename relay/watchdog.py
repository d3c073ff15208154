"""The link-loss watchdog of PROTOCOL.md section 7, as a pure state machine.

No asyncio and no clock inside: every method takes ``now`` (seconds, any
monotonic origin), so the unit tests drive it in virtual time and the relay's
asyncio driver (:mod:`relay.daemon`) only has to call :meth:`Watchdog.poll`
at :meth:`Watchdog.deadline`.

States (:class:`~shared.ids.RelayState`)::

    WAITING --any accepted datagram--> LINKED
    LINKED  --silence for link_timeout, last SETPOINT disarmed--> WAITING   (writes nothing)
    LINKED  --no SETPOINT for link_timeout after an ARM one--> FAILSAFE
    FAILSAFE: relay writes ARM|FAILSAFE, level, last heading,
              power = the last commanded power, at 10 Hz (the controller lands
              itself at its descent_rate, never above that power)
    FAILSAFE --failsafe_duration--> LANDED: disarm (flags 0, power 0), repeated at 10 Hz
    FAILSAFE / LANDED --3 consecutive accepted SETPOINTs--> LINKED (the 3rd is forwarded)
    FAILSAFE --a SETPOINT with ARM clear--> LANDED (forwarded at once)

"Consecutive" means each one within ``link_timeout`` of the previous; a longer
gap starts the count again. While FAILSAFE or LANDED the ground station's ARM
SETPOINTs are not forwarded until the third one; a SETPOINT with ARM clear (a
disarm or kill) is forwarded at once in every state, never held back by the
hysteresis. One that arrives during FAILSAFE ends the relay's failsafe setpoints:
the vehicle is disarmed, so the relay goes to LANDED and repeats the disarm.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from shared.defaults import (
    FAILSAFE_DURATION_S,
    FAILSAFE_POWER,
    LINK_TIMEOUT_S,
    SETPOINT_PERIOD_S,
)
from shared.ids import RelayState, SetpointFlag
from shared.messages import Setpoint, failsafe_setpoint

FAILSAFE_PERIOD_S = SETPOINT_PERIOD_S
RECOVER_COUNT = 3
"""Consecutive accepted SETPOINTs that hand control back to the ground station."""


@dataclass(frozen=True, slots=True)
class WatchdogConfig:
    link_timeout_s: float = LINK_TIMEOUT_S
    failsafe_power: float = FAILSAFE_POWER
    failsafe_duration_s: float = FAILSAFE_DURATION_S
    period_s: float = FAILSAFE_PERIOD_S
    recover_count: int = RECOVER_COUNT

    def __post_init__(self) -> None:
        if not self.link_timeout_s > 0:
            raise ValueError("link_timeout_s must be > 0")
        if not 0.0 <= self.failsafe_power <= 1.0:
            raise ValueError("failsafe_power must be in 0..1")
        if not self.failsafe_duration_s >= 0:
            raise ValueError("failsafe_duration_s must be >= 0")
        if not self.period_s > 0 or self.recover_count < 1:
            raise ValueError("bad period or recover count")


@dataclass(frozen=True, slots=True)
class Transition:
    at: float
    old: RelayState
    new: RelayState
    reason: str


DISARM = Setpoint(0.0, 0.0, 0.0, 0.0, int(SetpointFlag.NONE))


class Watchdog:
    """Pure, clock-injected link-loss state machine."""

    def __init__(self, config: WatchdogConfig, now: float) -> None:
        self.cfg = config
        self.state = RelayState.WAITING
        self.failsafe_count = 0
        self.transitions: Counter[tuple[RelayState, RelayState]] = Counter()
        self.events: list[Transition] = []
        """Transitions not yet taken by the driver (it logs them and clears the list)."""
        self._last_heard = now
        self._last_sp_time: float | None = None
        self._last_sp: Setpoint | None = None
        self._streak = 0
        self._failsafe_sp = DISARM
        self._failsafe_start = 0.0
        self._landed_at = 0.0
        self._next_tick = 0.0

    # ---------------------------------------------------------------- queries

    @property
    def armed(self) -> bool:
        """True when the last SETPOINT the ground station had accepted carried ARM."""
        return self._last_sp is not None and self._last_sp.armed

    @property
    def last_setpoint(self) -> Setpoint | None:
        return self._last_sp

    @property
    def failsafe_setpoint(self) -> Setpoint:
        return self._failsafe_sp

    def deadline(self) -> float:
        """When :meth:`poll` next has something to do (may be ``inf``)."""
        if self.state == RelayState.WAITING:
            return math.inf
        if self.state == RelayState.LINKED:
            if self.armed and self._last_sp_time is not None:
                return self._last_sp_time + self.cfg.link_timeout_s
            return self._last_heard + self.cfg.link_timeout_s
        if self.state == RelayState.FAILSAFE:
            return min(self._next_tick, self._failsafe_start + self.cfg.failsafe_duration_s)
        return self._next_tick

    # ---------------------------------------------------------------- inputs

    def heard(self, now: float) -> None:
        """Any accepted datagram (SETPOINT, HELLO, a request) from the ground station."""
        self._last_heard = now
        if self.state == RelayState.WAITING:
            self._go(now, RelayState.LINKED, "ground station heard")

    def setpoint(self, sp: Setpoint, now: float) -> Setpoint | None:
        """An accepted SETPOINT from the ground station; returns it if it is to be forwarded.

        Call :meth:`heard` first (or not: this also counts as hearing).
        """
        prev = self._last_sp_time
        if prev is not None and now - prev <= self.cfg.link_timeout_s:
            self._streak += 1
        else:
            self._streak = 1
        self._last_sp_time = now
        self.heard(now)
        if self.state in (RelayState.FAILSAFE, RelayState.LANDED):
            if not sp.armed and self._streak < self.cfg.recover_count:
                if self.state == RelayState.FAILSAFE:
                    self._land(now, now, "disarm from the ground station")
                return sp  # a disarm is never held back (PROTOCOL.md section 7)
            if self._streak < self.cfg.recover_count:
                return None
            self._go(now, RelayState.LINKED, f"{self._streak} consecutive setpoints")
        self._last_sp = sp
        return sp

    def poll(self, now: float) -> Setpoint | None:
        """Advance to ``now``; returns the setpoint the relay itself must write, if any.

        If the caller was late by several periods it gets one setpoint (the
        current one) and the 10 Hz schedule stays on its absolute grid.
        """
        st = self.state
        if st == RelayState.LINKED:
            if self.armed and self._last_sp_time is not None:
                t = self._last_sp_time + self.cfg.link_timeout_s
                if now >= t:
                    return self._enter_failsafe(t, now)
            elif now >= self._last_heard + self.cfg.link_timeout_s:
                self._go(now, RelayState.WAITING, "silence while disarmed")
            return None
        if st == RelayState.FAILSAFE:
            end = self._failsafe_start + self.cfg.failsafe_duration_s
            if now >= end:
                return self._land(end, now)
            if now >= self._next_tick:
                self._advance_tick(now)
                return self._failsafe_sp
            return None
        if st == RelayState.LANDED and now >= self._next_tick:
            self._advance_tick(now)
            return DISARM
        return None

    # ---------------------------------------------------------------- internals

    def _go(self, now: float, new: RelayState, reason: str) -> None:
        old = self.state
        if old == new:
            return
        self.state = new
        self.transitions[(old, new)] += 1
        self.events.append(Transition(now, old, new, reason))

    def _advance_tick(self, now: float) -> None:
        p = self.cfg.period_s
        base = self._landed_at if self.state == RelayState.LANDED else self._failsafe_start
        k = math.floor((now - base) / p + 1e-9) + 1
        self._next_tick = base + k * p

    def _enter_failsafe(self, t: float, now: float) -> Setpoint:
        last = self._last_sp
        assert last is not None
        # power: the hover hint, the controller lands itself (PROTOCOL.md 7)
        self._failsafe_sp = failsafe_setpoint(last, last.power)
        self.failsafe_count += 1
        self._failsafe_start = t
        self._streak = 0
        self._go(now, RelayState.FAILSAFE, f"no setpoint for {self.cfg.link_timeout_s:g} s")
        if now >= t + self.cfg.failsafe_duration_s:
            return self._land(t + self.cfg.failsafe_duration_s, now)
        self._advance_tick(now)
        return self._failsafe_sp

    def _land(self, t: float, now: float, reason: str = "") -> Setpoint:
        self._landed_at = t
        self._last_sp = DISARM
        why = reason or f"failsafe for {self.cfg.failsafe_duration_s:g} s"
        self._go(now, RelayState.LANDED, why)
        self._advance_tick(now)
        return DISARM
