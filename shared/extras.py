"""Optional dependencies: import them with a one-line hint instead of a traceback."""

from __future__ import annotations

import importlib
from types import ModuleType

from shared.errors import SharedError

EXTRA_OF: dict[str, str] = {
    "pygame": "pc",
    "matplotlib": "pc",
    "imufusion": "bench",
    "ahrs": "bench",
    "numpy": "bench",
    "pymavlink": "mavlink",
}


class MissingExtra(SharedError):
    """An optional dependency is not installed; the message says what to install."""


def require(module: str, extra: str | None = None) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtra` naming the pip command."""
    try:
        return importlib.import_module(module)
    except ImportError:
        extra = extra or EXTRA_OF.get(module.partition(".")[0], "pc")
        raise MissingExtra(
            f"{module} is not installed: run  pip install 'quadlink[{extra}]'"
        ) from None
