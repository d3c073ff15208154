"""The relay's error root (:mod:`shared.errors`)."""

from __future__ import annotations

from shared.errors import QuadlinkError


class RelayError(QuadlinkError):
    """An error of the relay; ``str()`` is the one-line message its CLI prints."""
