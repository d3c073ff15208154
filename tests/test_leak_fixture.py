"""The suite's leak check (tests/conftest.py) fails a test that leaves a task or timer behind."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

LEAKY = """
import asyncio

async def test_leaves_a_task() -> None:
    asyncio.get_running_loop().create_task(asyncio.sleep(3600), name="forgotten")

async def test_leaves_a_timer() -> None:
    asyncio.get_running_loop().call_later(3600, print, "late")

async def test_cleans_up() -> None:
    task = asyncio.get_running_loop().create_task(asyncio.sleep(3600))
    task.cancel()

def test_sync_tests_are_fine() -> None:
    assert True
"""


def test_a_leaking_test_fails_and_a_clean_one_passes(tmp_path: Path) -> None:
    (tmp_path / "conftest.py").write_text((REPO / "tests" / "conftest.py").read_text())
    (tmp_path / "test_leaky.py").write_text(LEAKY)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "-o",
            "asyncio_mode=auto",
            "-o",
            "asyncio_default_fixture_loop_scope=function",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        check=False,
    )
    out = r.stdout
    assert r.returncode == 1, out
    assert "4 passed, 2 errors" in out, out  # the leaks fail at teardown
    assert "left running after the test: task forgotten" in out
    assert "left running after the test: timer <TimerHandle" in out
