"""The ground station's setpoint rate; the schedule itself is :mod:`shared.schedule`."""

from __future__ import annotations

from shared.schedule import JITTER_SAMPLES, Periodic, ScheduleStats, TickFn

__all__ = [
    "JITTER_SAMPLES",
    "SETPOINT_PERIOD_S",
    "SETPOINT_RATE_HZ",
    "Periodic",
    "ScheduleStats",
    "TickFn",
]

SETPOINT_RATE_HZ = 10.0
SETPOINT_PERIOD_S = 1.0 / SETPOINT_RATE_HZ
