"""ConfigParam: every module's tunables as named, typed, range-checked parameters.

A module object exposes ``TUNABLES`` (a tuple of :class:`~onboard.params.Tunable`)
and one attribute per tunable of the same name. Parameter ids are the
positions in that tuple (per module, from 0). Setting a parameter assigns the
attribute and then calls the object's ``params_changed()`` if it has one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from onboard.errors import OnboardError
from onboard.params import Tunable
from shared.ids import Module, ParamType, Status
from shared.messages import ParamInfo


class ParamError(OnboardError, ValueError):
    def __init__(self, status: Status, message: str) -> None:
        super().__init__(message)
        self.status = status


class ConfigParam:
    """The parameter table of the whole controller: module id -> tunable object."""

    def __init__(self, modules: Mapping[Module, object]) -> None:
        self._objs: dict[int, object] = {}
        self._rows: dict[int, tuple[Tunable, ...]] = {}
        for mod, obj in modules.items():
            self._objs[int(mod)] = obj
            self._rows[int(mod)] = tuple(getattr(obj, "TUNABLES", ()))
        self.defaults: dict[int, dict[str, float]] = {
            m: {t.name: t.default for t in rows} for m, rows in self._rows.items()
        }

    def tunables(self, module: int) -> tuple[Tunable, ...]:
        return self._rows.get(module, ())

    def find(self, module: int, name: str) -> tuple[int, Tunable]:
        for i, t in enumerate(self._rows.get(module, ())):
            if t.name == name:
                return i, t
        raise ParamError(Status.UNKNOWN_PARAM, f"no parameter {name!r}")

    def get(self, module: int, param: int) -> float:
        t = self._row(module, param)
        return float(getattr(self._objs[module], t.name))

    def _row(self, module: int, param: int) -> Tunable:
        if module not in self._rows:
            raise ParamError(Status.UNKNOWN_MODULE, f"no module {module}")
        rows = self._rows[module]
        if not 0 <= param < len(rows):
            raise ParamError(Status.UNKNOWN_PARAM, f"module {module} has no parameter {param}")
        return rows[param]

    def param_type(self, module: int, param: int) -> ParamType:
        return self._row(module, param).type

    def set(self, module: int, param: int, value: float) -> Tunable:
        """Range-check and apply; raises ParamError (UNKNOWN_MODULE/PARAM, OUT_OF_RANGE)."""
        t = self._row(module, param)
        if not math.isfinite(value) or not t.check(value):
            raise ParamError(
                Status.OUT_OF_RANGE, f"{t.name}={value} outside {t.lo}..{t.hi} ({t.type.name})"
            )
        obj = self._objs[module]
        setattr(obj, t.name, int(value) if t.type == ParamType.I32 else float(value))
        hook = getattr(obj, "params_changed", None)
        if callable(hook):
            hook()
        return t

    def set_by_name(self, module: int, name: str, value: float) -> None:
        i, _ = self.find(module, name)
        self.set(module, i, value)

    def set_defaults(self, module: int, values: Mapping[str, float]) -> None:
        """Make ``values`` this module's defaults (from the TOML) and apply them."""
        for name, v in values.items():
            self.set_by_name(module, name, v)
            self.defaults[module][name] = v

    def restore_defaults(self) -> None:
        for m, vals in self.defaults.items():
            for name, v in vals.items():
                self.set_by_name(m, name, v)

    def infos(self, module: int, first: int = 0) -> list[ParamInfo]:
        if module not in self._rows:
            raise ParamError(Status.UNKNOWN_MODULE, f"no module {module}")
        out: list[ParamInfo] = []
        obj = self._objs[module]
        for i, t in enumerate(self._rows[module]):
            if i < first:
                continue
            v = getattr(obj, t.name)
            out.append(
                ParamInfo(i, t.type, int(v) if t.type == ParamType.I32 else float(v), t.name)
            )
        return out
