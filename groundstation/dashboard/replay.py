"""Play a recorded flight log (JSON Lines) through a :class:`Dashboard`."""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger(__name__)

BAD_LINES_LOGGED = 5
"""Bad lines reported one by one; the rest only in the final count."""


class _Publisher(Protocol):
    def publish(self, record: Any) -> None: ...


@dataclass
class ReplayStats:
    """What the last :func:`replay` did (``replay.last_stats``-style, for callers)."""

    published: int = 0
    bad_lines: int = 0


def _records(path: Path, stats: ReplayStats) -> Iterator[tuple[float, dict[str, Any]]]:
    """Yield (t, record) per good line; count and log bad ones with file:line."""
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            problem: str | None = None
            record: Any = None
            try:
                record = json.loads(line)
            except json.JSONDecodeError as exc:
                problem = f"not JSON ({exc.msg})"
            except ValueError:
                problem = "not JSON"
            if problem is None and not isinstance(record, dict):
                problem = "not a JSON object"
            if problem is None:
                t = record.get("t")
                if not isinstance(t, int | float) or isinstance(t, bool) or not math.isfinite(t):
                    problem = "t: missing or not a number"
            if problem is not None:
                stats.bad_lines += 1
                if stats.bad_lines <= BAD_LINES_LOGGED:
                    log.warning("%s:%d: skipped: %s", path, lineno, problem)
                continue
            yield float(record["t"]), record


async def replay(log_path: Path, dashboard: _Publisher, speed: float = 1.0) -> None:
    """Publish ``log_path``'s records on their original timing, scaled by ``speed``.

    The schedule is absolute: record ``i`` is published at
    ``start + (t_i - t_0) / speed`` on the event loop's clock, so sleeps never
    accumulate drift. Records whose time went backwards are published at once.
    Bad lines are skipped with a warning naming file and line, and counted.
    Raises ``ValueError`` for a speed that is not a positive number and
    ``OSError`` when the file cannot be read.
    """
    await replay_with_stats(log_path, dashboard, speed)


async def replay_with_stats(
    log_path: Path, dashboard: _Publisher, speed: float = 1.0
) -> ReplayStats:
    """:func:`replay`, returning how many records were published and lines skipped."""
    if not isinstance(speed, int | float) or not speed > 0 or math.isnan(speed):
        raise ValueError(f"replay: speed must be a positive number, not {speed!r}")
    loop = asyncio.get_running_loop()
    stats = ReplayStats()
    start: float | None = None
    t0 = 0.0
    for t, record in _records(Path(log_path), stats):
        if start is None:
            start, t0 = loop.time(), t
        due = start + (t - t0) / speed
        delay = due - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        dashboard.publish(record)
        stats.published += 1
    if stats.bad_lines:
        log.warning("%s: %d bad line(s) skipped", log_path, stats.bad_lines)
    log.info("%s: replayed %d record(s)", log_path, stats.published)
    return stats
