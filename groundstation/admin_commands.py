"""The admin commands (``modules``, ``param list/get/set``, ``errors``, ``reset``) as a table.

:data:`ADMIN_COMMANDS` maps the command (``Options.admin_command``) to its handler; each
handler asks the controller through :mod:`groundstation.admin` and prints the answer as a
table or, with ``--json``, as one JSON document. :func:`run_admin` opens the link once.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from groundstation import admin
from groundstation.client import LinkClient
from groundstation.flight import EXIT_OK
from groundstation.options import Options
from groundstation.session import open_link
from shared.ids import Module
from shared.messages import ParamInfo


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    out = []
    for n, r in enumerate(cells):
        out.append("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
        if n == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def _fmt_value(v: float | int) -> str:
    return str(v) if isinstance(v, int) else f"{v:.6g}"


def _param_json(module: str, p: ParamInfo) -> dict[str, Any]:
    """One parameter for ``param list/get --json``."""
    return {
        "module": module,
        "id": p.param,
        "name": p.name,
        "type": p.type.name.lower(),
        "value": p.value,
    }


def _module_name(mid: int) -> str:
    return Module(mid).name if mid in Module._value2member_map_ else str(mid)


async def _modules(c: LinkClient, args: Options) -> None:
    rows = await admin.modules(c)
    if args.json:
        print(json.dumps([{"module": r.module, "name": r.name, "active": r.active} for r in rows]))
    else:
        print(
            _table(
                ["id", "module", "active"],
                [[r.module, r.name, "yes" if r.active else "no"] for r in rows],
            )
        )


async def _param_list(c: LinkClient, args: Options) -> None:
    mid, mname = await admin.resolve_module(c, args.module)
    params = await admin.list_params(c, mid)
    if args.json:
        print(json.dumps([_param_json(mname, p) for p in params]))
    else:
        print(f"{mname} ({mid}): {len(params)} parameters")
        print(
            _table(
                ["id", "name", "type", "value"],
                [[p.param, p.name, p.type.name.lower(), _fmt_value(p.value)] for p in params],
            )
        )


async def _param_get(c: LinkClient, args: Options) -> None:
    mid, mname = await admin.resolve_module(c, args.module)
    p = await admin.get_param(c, mid, args.name)
    if args.json:
        print(json.dumps(_param_json(mname, p)))
    else:
        print(f"{mname}.{p.name} = {_fmt_value(p.value)} ({p.type.name.lower()})")


async def _param_set(c: LinkClient, args: Options) -> None:
    mid, mname = await admin.resolve_module(c, args.module)
    old, new = await admin.set_param(c, mid, args.name, args.value)
    if args.json:
        print(
            json.dumps(
                {
                    "module": mname,
                    "name": new.name,
                    "type": new.type.name.lower(),
                    "old": old.value,
                    "new": new.value,
                }
            )
        )
    else:
        print(f"{mname}.{new.name}: {_fmt_value(old.value)} -> {_fmt_value(new.value)}")


async def _errors(c: LinkClient, args: Options) -> None:
    entries = await admin.errors(c)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "time_ms": e.time_ms,
                        "module": _module_name(e.module),
                        "code": e.code,
                        "event": admin.checker_event_name(e.code),
                    }
                    for e in entries
                ]
            )
        )
    elif not entries:
        print("no entries in the controller's checker log")
    else:
        print(
            _table(
                ["time (s)", "module", "code", "event"],
                [
                    [
                        f"{e.time_ms / 1000:.3f}",
                        _module_name(e.module),
                        e.code,
                        admin.checker_event_name(e.code),
                    ]
                    for e in entries
                ],
            )
        )


async def _reset(c: LinkClient, args: Options) -> None:
    await admin.reset(c)
    print(json.dumps({"reset": "ok"}) if args.json else "controller reset: ok")


AdminHandler = Callable[[LinkClient, Options], Awaitable[None]]

ADMIN_COMMANDS: dict[str, AdminHandler] = {
    "modules": _modules,
    "param list": _param_list,
    "param get": _param_get,
    "param set": _param_set,
    "errors": _errors,
    "reset": _reset,
}
"""The admin command (``Options.admin_command``) -> its handler."""


async def run_admin(args: Options, key: bytes | None) -> int:
    """Open the link, run the one admin command, close the link."""
    handler = ADMIN_COMMANDS[args.admin_command]  # the parser allows no other
    async with open_link(args.need_link(), key) as link:
        await handler(link.client, args)
    return EXIT_OK
