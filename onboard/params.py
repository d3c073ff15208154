"""Tunable parameter descriptions shared by the firmware modules and ConfigParam.

Each module lists its tunables as :class:`Tunable` rows; ConfigParam gives
them ids in the order listed (per module) and serves them through LIST_PARAM
and SET_CONFIG, type- and range-checked.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from shared.ids import ParamType


@dataclass(frozen=True, slots=True)
class Tunable:
    """One named, typed, range-checked parameter of a firmware module."""

    name: str
    """snake_case, ASCII, at most 32 characters; the attribute it sets."""
    default: float
    lo: float
    hi: float
    unit: str = ""
    doc: str = ""
    type: ParamType = ParamType.F32

    def check(self, value: float) -> bool:
        """True when ``value`` is allowed (within lo..hi, integral for I32)."""
        if self.type == ParamType.I32 and value != int(value):
            return False
        return self.lo <= value <= self.hi


def set_defaults(obj: object, tunables: Iterable[Tunable]) -> None:
    """Set the attribute of each tunable on ``obj`` to its default."""
    for t in tunables:
        setattr(obj, t.name, t.default)
