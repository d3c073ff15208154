"""The ground station's error root (:mod:`shared.errors`)."""

from __future__ import annotations

from shared.errors import QuadlinkError


class GroundStationError(QuadlinkError):
    """An error of the ground station; ``str()`` is the one-line message its CLI prints."""
