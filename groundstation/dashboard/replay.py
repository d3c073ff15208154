"""Play a recorded flight log (JSON Lines) through a :class:`Dashboard`."""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from groundstation.logreader import read_log

log = logging.getLogger(__name__)


class _Publisher(Protocol):
    def publish(self, record: Any) -> None: ...


@dataclass
class ReplayStats:
    """What the last :func:`replay` did (``replay.last_stats``-style, for callers)."""

    published: int = 0


async def replay(log_path: Path, dashboard: _Publisher, speed: float = 1.0) -> None:
    """Publish ``log_path``'s records on their original timing, scaled by ``speed``.

    The schedule is absolute: record ``i`` is published at
    ``start + (t_i - t_0) / speed`` on the event loop's clock, so sleeps never
    accumulate drift. Records whose time went backwards are published at once.
    The whole log is validated first (:mod:`groundstation.logreader`): anything
    that is not a flight log raises :class:`~groundstation.logreader.LogInvalid`
    (``LOG:LINE: message``) before a record is published. Raises ``ValueError`` for a
    speed that is not a positive number.
    """
    await replay_with_stats(log_path, dashboard, speed)


async def replay_with_stats(
    log_path: Path, dashboard: _Publisher, speed: float = 1.0
) -> ReplayStats:
    """:func:`replay`, returning how many records were published."""
    _check_speed(speed)
    return await replay_records(read_log(Path(log_path)), dashboard, speed, log_path)


def _check_speed(speed: float) -> None:
    if not isinstance(speed, int | float) or not speed > 0 or math.isnan(speed):
        raise ValueError(f"replay: speed must be a positive number, not {speed!r}")


async def replay_records(
    records: list[dict[str, Any]], dashboard: _Publisher, speed: float, name: object = "log"
) -> ReplayStats:
    """Publish already validated records on their timing (see :func:`replay`)."""
    _check_speed(speed)
    loop = asyncio.get_running_loop()
    stats = ReplayStats()
    start: float | None = None
    t0 = 0.0
    for record in records:
        t = float(record["t"])
        if start is None:
            start, t0 = loop.time(), t
        due = start + (t - t0) / speed
        delay = due - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        dashboard.publish(record)
        stats.published += 1
    log.info("%s: replayed %d record(s)", name, stats.published)
    return stats
