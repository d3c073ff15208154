"""The relay's settings: ONE pydantic model, filled from four layers.

Rising priority: the defaults below < the TOML ``--config`` file <
``QUADLINK_RELAY_*`` environment variables < command-line options. Every
layer goes through the same model, and a bad value becomes a one-line
:class:`ConfigError` naming the setting and where the value came from::

    relay: link_timeout: must be > 0, got -1.0 (from QUADLINK_RELAY_LINK_TIMEOUT)
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from shared import defaults
from shared.models import HostPort, parse_hostport
from shared.settings import Invalid, Layers, SettingsError, flag_name

ENV_PREFIX = "QUADLINK_RELAY_"
DEFAULT_BAUD = 115200
DEFAULT_LINK_TIMEOUT_S = defaults.LINK_TIMEOUT_S
DEFAULT_FAILSAFE_POWER = defaults.FAILSAFE_POWER
DEFAULT_FAILSAFE_DURATION_S = defaults.FAILSAFE_DURATION_S
"""The default for the project's own controller (``--fc quadlink``)."""
DEFAULT_MAX_AGE_S = defaults.MAX_AGE_S
STATE_DIR_DEPRECATED = (
    "state_dir is deprecated and ignored: protocol v2 sessions keep no replay state on disk"
)
FC_KINDS = ("quadlink", "betaflight")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


ConfigError = SettingsError
"""A setting that cannot be used; ``str()`` is the one-line message (without 'relay: ')."""


def _hostport(v: object) -> object:
    if isinstance(v, str):
        return parse_hostport(v)
    return v


class RelayConfig(BaseModel):
    """Every relay setting, validated. Field names are the TOML keys and env suffixes."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    serial: Annotated[str, Field(min_length=1)]
    """Serial device of the flight controller, e.g. /dev/quadlink-fc (may be absent at start)."""
    baud: Annotated[int, Field(gt=0, le=4_000_000)] = DEFAULT_BAUD
    listen: HostPort
    """UDP address to receive the ground station's datagrams on."""
    key: Path | None = None
    """Key file (64 hex characters, mode 0600). Required unless ``insecure``."""
    peer: HostPort | None = None
    """Dial mode: also send RELAY_STATUS here from start-up (relay behind a carrier NAT)."""
    link_timeout: Annotated[float, Field(gt=0, le=60)] = DEFAULT_LINK_TIMEOUT_S
    failsafe_power: Annotated[float, Field(ge=0, le=1)] = DEFAULT_FAILSAFE_POWER
    failsafe_duration: Annotated[float, Field(ge=0, le=600)] = DEFAULT_FAILSAFE_DURATION_S
    """The backstop of a landing with either controller (``shared.defaults``)."""
    fc: Literal["quadlink", "betaflight"] = "quadlink"
    """The flight controller behind ``serial``: this project's protocol, or Betaflight's MSP."""
    http: HostPort | None = None
    """Serve /healthz and /metrics here (off unless given)."""
    max_age: Annotated[float, Field(gt=0, le=60)] = DEFAULT_MAX_AGE_S
    """Freshness window of session datagrams, seconds (PROTOCOL.md section 5)."""
    state_dir: Path | None = None
    """Deprecated (v1's replay mark): accepted with a warning, ignored."""
    insecure: bool = False
    """Bench use only: accept and send bare frames, no envelope."""
    log_level: str = "INFO"

    _hp = field_validator("listen", "peer", "http", mode="before")(_hostport)

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        up = v.upper()
        if up not in LOG_LEVELS:
            raise ValueError(f"must be one of {', '.join(LOG_LEVELS)}")
        return up

    @model_validator(mode="after")
    def _key_needed(self) -> RelayConfig:
        if self.key is None and not self.insecure:
            raise ValueError(
                "key: required (give --key, QUADLINK_RELAY_KEY or key in --config; "
                "--insecure only for bench use)"
            )
        return self


FIELDS = tuple(RelayConfig.model_fields)


def env_name(field: str) -> str:
    return ENV_PREFIX + field.upper()


def _describe(err: Mapping[str, Any]) -> str:
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    ops = {
        "greater_than": (">", "gt"),
        "greater_than_equal": (">=", "ge"),
        "less_than": ("<", "lt"),
        "less_than_equal": ("<=", "le"),
    }
    if kind in ops:
        sym, k = ops[kind]
        bound = ctx.get(k)
        shown = f"{bound:g}" if isinstance(bound, int | float) else str(bound)
        return f"must be {sym} {shown}, got {err.get('input')}"
    if kind == "missing":
        return "required"
    if kind == "extra_forbidden":
        return "unknown setting"
    msg = str(err.get("msg", "invalid"))
    msg = msg.removeprefix("Value error, ")
    return msg[:1].lower() + msg[1:]


def load_config(
    flags: Mapping[str, object],
    env: Mapping[str, str] | None = None,
    config_file: Path | None = None,
) -> RelayConfig:
    """Merge the four layers (``shared.settings.Layers``) and validate them; raises
    :class:`ConfigError` (``FIELD: MESSAGE (from WHERE)``).

    ``flags`` holds only the options given on the command line (field -> value).
    """
    env = os.environ if env is None else env
    layers = Layers(ENV_PREFIX, FIELDS)
    if config_file is not None:
        layers.add_file(config_file)
    layers.add_env(env)
    layers.add_flags(flags)
    try:
        return layers.build(RelayConfig)
    except Invalid as exc:
        field = exc.field
        text = _describe(exc.error)
        if not field and ":" in text:
            field, _, text = text.partition(":")
            text = text.strip()
        where = layers.source.get(field)
        suffix = f" (from {where})" if where else ""
        if field in FIELDS and where is None and text == "required":
            suffix = f" (give {flag_name(field)}, {env_name(field)} or {field} in --config)"
        raise ConfigError(f"{field}: {text}{suffix}") from None
