"""Settings layering, one home: defaults < TOML file < environment < command-line flags.

Each program keeps its settings in one pydantic model (``groundstation/config.py``,
``relay/config.py``, ``onboard/config.py``) and fills it through :class:`Layers`::

    layers = Layers("QUADLINK_RELAY_", RelayConfig.model_fields)
    layers.add_file(path)          # PATH: k: unknown setting, PATH: cannot read: ...
    layers.add_env(os.environ)     # QUADLINK_RELAY_<FIELD>
    layers.add_flags(given)        # --link-timeout ...
    cfg = layers.build(RelayConfig)

Every value remembers where it came from, so a bad one is one line naming that file,
variable or flag and the field (:class:`Invalid`; its ``str()`` is
``WHERE: FIELD: MESSAGE``, a program may word it its own way from the parts).
pydantic-settings was weighed against this and not adopted: docs/DESIGN.md, "Settings
layering".
"""

from __future__ import annotations

import tomllib
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from shared.errors import SharedError

M = TypeVar("M", bound=BaseModel)


class SettingsError(SharedError, ValueError):
    """A setting that cannot be used; ``str()`` is one line naming the file or variable."""


class Invalid(SettingsError):
    """The model refused the layered values: the first error, and where its value came from.

    ``field`` is the top-level field ("" for a rule across fields), ``loc`` the dotted
    path, ``where`` the file, variable or flag that gave ``field`` (None: a default, or a
    rule across fields: then ``origins`` names every layer used), ``error`` pydantic's
    error dict and ``message`` its text ("Value error, " dropped)."""

    def __init__(self, error: Mapping[str, Any], where: str | None, origins: str) -> None:
        self.error = error
        loc = tuple(str(p) for p in error.get("loc") or ())
        self.field = loc[0] if loc else ""
        self.loc = ".".join(loc)
        self.where = where
        self.origins = origins
        self.message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        super().__init__(
            f"{where or origins}: {self.loc or 'settings'}: {error.get('msg', 'invalid')}"
        )


def read_toml(path: Path, error: type[Exception] = SettingsError) -> dict[str, Any]:
    """A TOML file as a dict, or ``error`` with one line naming the file."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: {exc}") from None


def flag_name(field: str) -> str:
    """The command-line option of a field: ``link_timeout`` -> ``--link-timeout``."""
    return "--" + field.replace("_", "-")


class Layers:
    """Values of one settings model gathered layer by layer, each with its source."""

    def __init__(self, env_prefix: str, fields: Iterable[str]) -> None:
        self.env_prefix = env_prefix
        self.fields = tuple(fields)
        self.values: dict[str, Any] = {}
        self.source: dict[str, str] = {}
        """field -> the file, variable or flag its value came from."""

    def env_name(self, field: str) -> str:
        return self.env_prefix + field.upper()

    def add(self, values: Mapping[str, Any], where: str | Mapping[str, str]) -> None:
        """One layer: ``values`` from ``where`` (one source, or one per field)."""
        for k, v in values.items():
            self.values[k] = v
            self.source[k] = where if isinstance(where, str) else where[k]

    def add_file(self, path: Path, check_keys: bool = True) -> dict[str, Any]:
        """The TOML file's keys (``check_keys``: each must be a field); returns them."""
        data = read_toml(path)
        if check_keys:
            for k in data:
                if k not in self.fields:
                    raise SettingsError(f"{path}: {k}: unknown setting")
        self.add(data, str(path))
        return data

    def add_env(self, env: Mapping[str, str], numbers: Collection[str] = ()) -> None:
        """``<PREFIX><FIELD>`` variables; those of ``numbers`` must parse as a float."""
        for field in self.fields:
            var = self.env_name(field)
            if var not in env:
                continue
            value: Any = env[var]
            if field in numbers:
                try:
                    value = float(value)
                except ValueError:
                    raise SettingsError(f"{var}: {value!r} is not a number") from None
            self.add({field: value}, var)

    def drop(self, fields: Iterable[str]) -> None:
        """Forget the values of ``fields`` gathered so far (a flag that replaces them)."""
        for f in fields:
            self.values.pop(f, None)
            self.source.pop(f, None)

    def add_flags(self, flags: Mapping[str, object]) -> None:
        """Options given on the command line (field -> value), named ``--field-name``."""
        self.add(flags, {k: flag_name(k) for k in flags})

    @property
    def origins(self) -> str:
        """The distinct sources of the values in effect ("defaults" when none)."""
        return " / ".join(dict.fromkeys(self.source.values())) or "defaults"

    def build(self, model: type[M]) -> M:
        """The model from the gathered values; :class:`Invalid` for the first bad one."""
        try:
            return model.model_validate(self.values)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = err.get("loc") or ()
            where = self.source.get(str(loc[0])) if loc else None
            raise Invalid(err, where, self.origins) from None
