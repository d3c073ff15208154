"""The project's one error root.

Every error the project raises on purpose derives from :class:`QuadlinkError`, through
its package's root (``shared``: :class:`SharedError`; ``relay.errors.RelayError``;
``groundstation.errors.GroundStationError``; ``onboard.errors.OnboardError``). Its
``str()`` is the one-line message a user reads; each program's CLI turns these into that
line and an exit code in one place.
"""

from __future__ import annotations


class QuadlinkError(Exception):
    """Root of the errors the project raises on purpose; ``str()`` is one line for a user."""


class SharedError(QuadlinkError):
    """An error of the shared package (protocol, key files, settings)."""
