"""The controller's admin commands (the seed's Connection module), by name not by id.

Module names come from LIST_SUPPORTED and parameter ids/names/types from LIST_PARAM,
discovered at run time: nothing here hard-codes a parameter id. Reads are retried
(idempotent); writes (SET_CONFIG, RESET) are sent once.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import TypeVar

from groundstation.client import LinkClient, UnexpectedResponse
from groundstation.errors import GroundStationError
from groundstation.tables import VerticalAbility
from shared.ids import PROTOCOL_V3, CheckerEvent, Module, ParamType
from shared.messages import (
    Ack,
    CheckerEntry,
    ListActive,
    ListActiveResponse,
    ListChecker,
    ListCheckerResponse,
    ListParam,
    ListParamResponse,
    ListSupported,
    ListSupportedResponse,
    Message,
    ParamInfo,
    Reset,
    SetConfig,
)

T = TypeVar("T", bound=Message)

ADMIN_TIMEOUT_S = 1.0
READ_RETRIES = 2
I32_MIN, I32_MAX = -(2**31), 2**31 - 1
F32_MAX = 3.4028234663852886e38


@dataclass(frozen=True, slots=True)
class KnownRange:
    lo: float
    hi: float
    unit: str


def known_ranges() -> dict[tuple[str, str], KnownRange]:
    """Ranges of the reference firmware's parameters, by (MODULE_NAME, param name).

    The protocol does not carry ranges; when the reference firmware (the ``onboard``
    package of this distribution, which ``quad-sim`` runs) is importable, its
    ranges are checked client-side too. The controller checks again and has the
    last word (OUT_OF_RANGE). Anything unusual here just means "unknown".
    """
    out: dict[tuple[str, str], KnownRange] = {}
    try:
        import importlib

        for modname in ("onboard.attitude", "onboard.imu_horizon", "onboard.firmware"):
            mod = importlib.import_module(modname)
            for attr, obj in vars(mod).items():
                rows = getattr(obj, "TUNABLES", None)
                if not isinstance(obj, type) or not isinstance(rows, tuple):
                    continue
                snake = "".join("_" + c if c.isupper() else c for c in attr).lstrip("_").upper()
                snake = snake.replace("_CFG", "").replace("_DRIVER", "")
                for t in rows:
                    out[(snake, str(t.name))] = KnownRange(float(t.lo), float(t.hi), str(t.unit))
    except Exception:  # the reference firmware is optional knowledge
        return out
    return out


def checker_event_name(code: int) -> str:
    """The reference firmware's name for a LIST_CHECKER code, ``BF_<flag>`` for a Betaflight
    arming-disable flag that the relay passed on (``shared.bf_arming``), or the number."""
    try:
        return CheckerEvent(code).name
    except ValueError:
        from shared.bf_arming import event_name

        return event_name(code) or str(code)


class AdminError(GroundStationError):
    """A bad name or value, or an unexpected answer; one line for the user."""


@dataclass(frozen=True, slots=True)
class ModuleRow:
    module: int
    name: str
    active: bool


async def _ask(client: LinkClient, msg: Message, cls: type[T], retries: int = 0) -> T:
    """``msg``'s answer, of its declared response class (``shared.messages.RESPONSE_TYPES``)."""
    try:
        return await client.ask(msg, cls, ADMIN_TIMEOUT_S, retries=retries)
    except UnexpectedResponse as exc:
        raise AdminError(str(exc)) from None


async def _read(client: LinkClient, msg: Message, cls: type[T]) -> T:
    """An idempotent read (retried)."""
    return await _ask(client, msg, cls, READ_RETRIES)


async def modules(client: LinkClient) -> list[ModuleRow]:
    sup = await _read(client, ListSupported(), ListSupportedResponse)
    act = await _read(client, ListActive(), ListActiveResponse)
    active = set(act.modules)
    return [ModuleRow(m.module, m.name, m.module in active) for m in sup.modules]


def _canon(name: str) -> str:
    return name.strip().lower().replace("-", "_").replace(" ", "_")


async def resolve_module(client: LinkClient, name: str) -> tuple[int, str]:
    """Module id and name for ``name`` (a LIST_SUPPORTED name, a protocol name, or an id)."""
    rows = await modules(client)
    want = _canon(name)
    for r in rows:
        if _canon(r.name) == want or _canon(r.name).replace("_", "") == want.replace("_", ""):
            return r.module, r.name
    for m in Module:
        if m.name.lower() == want:
            return int(m), next((r.name for r in rows if r.module == m), m.name)
    if want.isdigit():
        mid = int(want)
        for r in rows:
            if r.module == mid:
                return mid, r.name
    known = ", ".join(r.name for r in rows)
    raise AdminError(f"unknown module {name!r} (the controller has: {known})")


async def list_params(client: LinkClient, module: int) -> list[ParamInfo]:
    """Every parameter of ``module``, paging LIST_PARAM until an empty answer."""
    out: list[ParamInfo] = []
    first = 0
    while first <= 255:
        resp = await _read(client, ListParam(module, first), ListParamResponse)
        if not resp.params:
            break
        out.extend(resp.params)
        nxt = resp.params[-1].param + 1
        if nxt <= first:
            raise AdminError("LIST_PARAM answered parameters out of order")
        first = nxt
    return out


async def get_param(client: LinkClient, module: int, name: str) -> ParamInfo:
    params = await list_params(client, module)
    want = _canon(name)
    for p in params:
        if _canon(p.name) == want:
            return p
    known = ", ".join(p.name for p in params) or "none"
    raise AdminError(f"unknown parameter {name!r} (this module has: {known})")


def parse_value(p: ParamInfo, text: str) -> float | int:
    """``text`` as a value of ``p``'s type, checked client-side before anything is sent."""
    s = text.strip()
    if p.type == ParamType.I32:
        try:
            v = int(s, 0)
        except ValueError:
            try:
                f = float(s)
            except ValueError:
                raise AdminError(f"{p.name}: {text!r} is not an integer") from None
            if not f.is_integer():
                raise AdminError(f"{p.name}: {text!r} is not an integer (type i32)") from None
            v = int(f)
        if not I32_MIN <= v <= I32_MAX:
            raise AdminError(f"{p.name}: {v} does not fit in i32")
        return v
    try:
        fv = float(s)
    except ValueError:
        raise AdminError(f"{p.name}: {text!r} is not a number") from None
    if not math.isfinite(fv) or abs(fv) > F32_MAX:
        raise AdminError(f"{p.name}: {text!r} is not a finite f32")
    return float(struct.unpack("<f", struct.pack("<f", fv))[0])


async def set_param(
    client: LinkClient, module: int, name: str, text: str
) -> tuple[ParamInfo, ParamInfo]:
    """Set by name; returns (old, new) as the controller reports them before/after."""
    old = await get_param(client, module, name)
    value = parse_value(old, text)
    mname = Module(module).name if module in Module._value2member_map_ else str(module)
    rng = known_ranges().get((mname, old.name))
    if rng is not None and not rng.lo <= value <= rng.hi:
        unit = f" {rng.unit}" if rng.unit else ""
        raise AdminError(
            f"{mname}.{old.name}: {text} outside {rng.lo:g} .. {rng.hi:g}{unit}; nothing was sent"
        )
    msg = (
        SetConfig.i32(module, old.param, int(value))
        if old.type == ParamType.I32
        else SetConfig.f32(module, old.param, float(value))
    )
    await _ask(client, msg, Ack)
    new = await get_param(client, module, old.name)
    return old, new


FAILSAFE_PARAMS = ("failsafe_power", "failsafe_duration")
"""The controller's CONNECTION parameters that the ground station's abort settings mirror."""


def _same(a: float, b: float) -> bool:
    """Equal up to f32 rounding (the controller stores f32)."""
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


async def controller_failsafe(client: LinkClient) -> dict[str, float]:
    """The controller's CONNECTION failsafe parameters (one LIST_PARAM read), by name."""
    params = await list_params(client, int(Module.CONNECTION))
    return {p.name: float(p.value) for p in params if p.name in FAILSAFE_PARAMS}


async def controller_vertical(client: LinkClient) -> VerticalAbility:
    """What the controller flies besides powers, from its ATTITUDE_CTRL parameters
    (docs/PROTOCOL.md section 8): ``climb_max``/``sink_max`` listed = climb and height
    setpoints; ``descent_rate`` > 0 = it lands itself (the ``land`` row)."""
    params = {p.name: float(p.value) for p in await list_params(client, int(Module.ATTITUDE_CTRL))}
    lands = params.get("descent_rate", 0.0) > 0.0
    if (client.version or 0) < PROTOCOL_V3:  # SETPOINT_V is a v3 command (a v2 relay drops it)
        why = "climb and height need a protocol v3 session " + (
            "(this relay's is v2)" if client.version else "(none: --insecure)"
        )
        return VerticalAbility(lands=lands, why_not=why)
    if "climb_max" in params and "sink_max" in params:
        return VerticalAbility(params["climb_max"], params["sink_max"], lands)
    return VerticalAbility(lands=lands, why_not="the controller cannot hold height (no climb_max)")


def failsafe_differences(
    have: dict[str, float], power: float, duration: float
) -> list[tuple[str, float | None, float]]:
    """(name, controller's value or None if missing, ground station's) for each that differs."""
    out: list[tuple[str, float | None, float]] = []
    for name, want in zip(FAILSAFE_PARAMS, (power, duration), strict=True):
        got = have.get(name)
        if got is None or not _same(got, want):
            out.append((name, got, want))
    return out


async def match_failsafe(
    client: LinkClient, power: float, duration: float
) -> list[tuple[ParamInfo, ParamInfo]]:
    """Set the controller's failsafe parameters to ``power`` / ``duration`` (by name).

    Only what differs is written (SET_CONFIG, read back); returns the (old, new) pairs.
    """
    have = await controller_failsafe(client)
    return [
        await set_param(client, int(Module.CONNECTION), name, repr(want))
        for name, _, want in failsafe_differences(have, power, duration)
    ]


async def errors(client: LinkClient) -> list[CheckerEntry]:
    return list((await _read(client, ListChecker(), ListCheckerResponse)).entries)


async def reset(client: LinkClient) -> None:
    await _ask(client, Reset(), Ack)
