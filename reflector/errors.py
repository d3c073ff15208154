"""The reflector's error root (``shared.errors`` explains the hierarchy)."""

from __future__ import annotations

from shared.errors import QuadlinkError


class ReflectorError(QuadlinkError):
    """An error of the reflector (a bad ``--pair``, a port it cannot bind)."""
