"""Live web dashboard of the ground station (docs/DASHBOARD.md).

``Dashboard`` serves a read-only page over aiohttp and streams every flight-log
record it is given (``publish``) to the browsers over a WebSocket; ``replay``
plays a recorded flight log through it. See ``docs/DASHBOARD.md``.
"""

from __future__ import annotations

from groundstation.dashboard.replay import replay
from groundstation.dashboard.server import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    Dashboard,
    DashboardBindError,
)

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "Dashboard", "DashboardBindError", "replay"]
