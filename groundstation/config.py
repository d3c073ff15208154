"""Ground station settings: defaults < TOML file < ``QUADLINK_GS_*`` environment < options.

The file is given with ``--config FILE`` (or ``QUADLINK_GS_CONFIG``); every key is
optional::

    relay = "203.0.113.7:14650"       # or, for a relay in dial mode (relay --peer):
    # listen = "0.0.0.0:14651"
    # listen_timeout = 30.0
    key = "~/.config/quadlink/relay.key"
    log = "~/flights"
    max_tilt = 15.0
    failsafe_power = 0.35
    failsafe_duration = 120.0
    hello_timeout = 3.0
    dashboard = "127.0.0.1:8765"
    mapping = "~/.config/quadlink/my-pad.toml"

Environment variables use the same names, upper case: ``QUADLINK_GS_RELAY``,
``QUADLINK_GS_MAX_TILT`` ... With ``--sim`` a configured relay and key are ignored.
The layering itself is ``shared.settings.Layers`` (one home for the three programs).
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from groundstation.client import LISTEN_TIMEOUT_S
from groundstation.flight import DEFAULT_FAILSAFE_DURATION_S, DEFAULT_FAILSAFE_POWER
from shared.models import DEFAULT_MAX_TILT_DEG, HostPort, parse_hostport
from shared.settings import Layers, SettingsError

ENV_PREFIX = "QUADLINK_GS_"
CONFIG_ENV = ENV_PREFIX + "CONFIG"
DEFAULT_HELLO_TIMEOUT_S = 3.0


ConfigError = SettingsError
"""A bad setting; one line naming the file or variable and the field."""


class GroundConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    relay: HostPort | None = None
    listen: HostPort | None = None
    listen_timeout: Annotated[float, Field(gt=0.0)] = LISTEN_TIMEOUT_S
    key: Path | None = None
    log: Path = Path("flights")
    max_tilt: Annotated[float, Field(gt=0.0, le=90.0)] = DEFAULT_MAX_TILT_DEG
    failsafe_power: Annotated[float, Field(ge=0.0, le=1.0)] = DEFAULT_FAILSAFE_POWER
    failsafe_duration: Annotated[float, Field(gt=0.0)] = DEFAULT_FAILSAFE_DURATION_S
    hello_timeout: Annotated[float, Field(gt=0.0)] = DEFAULT_HELLO_TIMEOUT_S
    dashboard: HostPort | None = None
    mapping: Path | None = None

    @field_validator("relay", "listen", "dashboard", mode="before")
    @classmethod
    def _hostport(cls, v: Any) -> Any:
        return parse_hostport(v) if isinstance(v, str) else v

    @model_validator(mode="after")
    def _one_link(self) -> GroundConfig:
        if self.relay is not None and self.listen is not None:
            raise ValueError("relay and listen exclude each other: set one of them")
        return self

    @field_validator("key", "log", "mapping", mode="before")
    @classmethod
    def _path(cls, v: Any) -> Any:
        return Path(v).expanduser() if isinstance(v, str) else v


FIELDS = tuple(GroundConfig.model_fields)
FLOAT_FIELDS = (
    "max_tilt",
    "failsafe_power",
    "failsafe_duration",
    "hello_timeout",
    "listen_timeout",
)


def load_config(
    path: Path | None,
    env: Mapping[str, str] | None = None,
    flags: Mapping[str, object] | None = None,
    replace: Collection[str] = (),
) -> GroundConfig:
    """Defaults, then the TOML file (if any), then the environment, then ``flags`` (the
    options given on the command line). ``replace``: fields whose file and environment
    values are dropped before the flags (the CLI's link-choice rule,
    ``groundstation.cli.apply_config``). The file alone, and file + environment, are
    checked before the flags: a bad file or variable is an error even where a flag
    replaces it."""
    env = os.environ if env is None else env
    layers = Layers(ENV_PREFIX, FIELDS)
    if path is None and env.get(CONFIG_ENV):
        path = Path(env[CONFIG_ENV]).expanduser()
    if path is not None:
        layers.add_file(path)
        layers.build(GroundConfig)  # the file's own errors name the file
    layers.add_env(env, FLOAT_FIELDS)
    cfg = layers.build(GroundConfig)
    if not flags and not replace:
        return cfg
    layers.drop(replace)
    layers.add_flags(flags or {})
    return layers.build(GroundConfig)


__all__ = [
    "CONFIG_ENV",
    "ENV_PREFIX",
    "FIELDS",
    "FLOAT_FIELDS",
    "ConfigError",
    "GroundConfig",
    "load_config",
]
