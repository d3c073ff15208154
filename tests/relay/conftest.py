from __future__ import annotations

import contextlib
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


@contextlib.asynccontextmanager
async def running_rig(tmp: Path, *extra: str, join: bool = True) -> AsyncIterator[Rig]:
    """A relay (``extra`` options) on a pty and a ground station that has joined it (a
    session, unless ``join`` is False); after, the rig's relay (a test may have replaced
    it with a restarted one) is stopped and everything closed."""
    key_path, key = make_key(tmp)
    pty = Pty(tmp / "fc")
    rig: Rig | None = None
    try:
        relay = await RelayProc.start(tmp, *base_args(tmp, key_path), *extra)
        try:
            rig = Rig(tmp, key_path, key, pty, relay, await Ground.open(key, relay.listen))
        finally:
            if rig is None:
                await relay.stop()
        if join:
            assert await rig.ground.join()
        yield rig
    finally:
        if rig is not None:
            await rig.relay.stop()
            rig.ground.close()
        pty.close()


@pytest.fixture
async def rig(tmp_path: Path) -> AsyncIterator[Rig]:
    async with running_rig(tmp_path) as r:
        yield r
