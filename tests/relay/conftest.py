from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.relay.helpers import Ground, Pty, RelayProc, make_key


@dataclass
class Rig:
    tmp: Path
    key_path: Path
    key: bytes
    pty: Pty
    relay: RelayProc
    ground: Ground

    def args(self) -> list[str]:
        return base_args(self.tmp, self.key_path)


def base_args(tmp: Path, key_path: Path, http: bool = True) -> list[str]:
    args = [
        "--serial",
        str(tmp / "fc"),
        "--listen",
        "127.0.0.1:0",
        "--key",
        str(key_path),
    ]
    if http:
        args += ["--http", "127.0.0.1:0"]
    return args


async def make_rig(tmp: Path, *extra: str, join: bool = True) -> Rig:
    """A relay on a pty and a ground station that has joined it (a session)."""
    key_path, key = make_key(tmp)
    pty = Pty(tmp / "fc")
    relay = await RelayProc.start(tmp, *base_args(tmp, key_path), *extra)
    ground = await Ground.open(key, relay.listen)
    if join:
        assert await ground.join()
    return Rig(tmp, key_path, key, pty, relay, ground)


async def close_rig(rig: Rig) -> int:
    rc = await rig.relay.stop()
    rig.ground.close()
    rig.pty.close()
    return rc


@pytest.fixture
async def rig(tmp_path: Path) -> AsyncIterator[Rig]:
    r = await make_rig(tmp_path)
    try:
        yield r
    finally:
        await close_rig(r)
