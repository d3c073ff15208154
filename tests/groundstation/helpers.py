"""Shared helpers: run the real ``groundstation`` console script as a subprocess."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

GS = str(Path(sys.executable).parent / "groundstation")
REPO = Path(__file__).resolve().parents[2]
TABLES = REPO / "tables"


@dataclass
class Result:
    rc: int
    out: str
    err: str


async def start_gs(*args: str, cwd: Path | None = None) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        GS,
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        cwd=cwd,
    )


async def run_gs(*args: str, timeout_s: float = 60.0, cwd: Path | None = None) -> Result:
    proc = await start_gs(*args, cwd=cwd)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    assert proc.returncode is not None
    return Result(proc.returncode, out.decode(), err.decode())


async def run_module(module: str, *args: str, timeout_s: float = 20.0) -> Result:
    """``python -m MODULE ARGS`` to its end (killed after ``timeout_s``)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        module,
        *args,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout_s)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    assert proc.returncode is not None
    return Result(proc.returncode, out.decode(), err.decode())


def write_table(path: Path, body: str) -> Path:
    path.write_text("power,angle_x,angle_y,angle_z,duration\n" + body, encoding="utf-8")
    return path


async def until_stderr(proc: asyncio.subprocess.Process, needle: str, timeout_s: float = 30) -> str:
    """Read the process's stderr line by line until one contains ``needle``; returns all
    lines read. Fails when the process exits first or ``timeout_s`` passes."""
    assert proc.stderr is not None
    seen: list[str] = []
    async with asyncio.timeout(timeout_s):
        while True:
            line = (await proc.stderr.readline()).decode()
            assert line, f"exited before {needle!r}: {''.join(seen)}"
            seen.append(line)
            if needle in line:
                return "".join(seen)


@contextlib.asynccontextmanager
async def keyboard_gs(
    tmp_path: Path, *extra: str
) -> AsyncIterator[tuple[asyncio.subprocess.Process, int]]:
    """``groundstation joystick --keyboard --sim EXTRA`` with its stdin on a real pty, its
    log under ``tmp_path/logs``; yields the process and the pty's master (write keys to it).
    After: the pty closed, the process killed if it still runs."""
    master, slave = os.openpty()
    try:
        proc = await asyncio.create_subprocess_exec(
            GS,
            "joystick",
            "--keyboard",
            "--sim",
            *extra,
            "--log",
            str(tmp_path / "logs"),
            "--no-plot",
            stdin=slave,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            env=dict(os.environ, TMPDIR=str(tmp_path)),
        )
    finally:
        os.close(slave)
    try:
        yield proc, master
    finally:
        os.close(master)
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
