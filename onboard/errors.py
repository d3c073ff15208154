"""The onboard controller's and simulator's error root (:mod:`shared.errors`)."""

from __future__ import annotations

from shared.errors import QuadlinkError


class OnboardError(QuadlinkError):
    """An error of the controller or simulator; ``str()`` is the one-line message."""
