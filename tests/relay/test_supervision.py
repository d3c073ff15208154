"""Task supervision of the relay: every task is a child of Relay.serve()'s TaskGroup."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

import pytest

from relay.config import RelayConfig
from relay.daemon import Relay
from relay.notify import Notifier
from shared.envelope import write_key_file


class ReadyNotifier(Notifier):
    """sd_notify captured in-process: ``ready`` is set by READY=1."""

    def __init__(self) -> None:
        super().__init__({})
        self.ready = asyncio.Event()

    def send(self, *lines: str) -> bool:
        if "READY=1" in lines:
            self.ready.set()
        return True


def _relay(tmp_path: Path) -> Relay:
    key_path = tmp_path / "k"
    key = write_key_file(key_path)
    cfg = RelayConfig(
        serial=str(tmp_path / "absent"),
        listen="127.0.0.1:0",  # type: ignore[arg-type]
        key=key_path,
    )
    return Relay(cfg, key, ReadyNotifier())


async def test_a_crashed_task_stops_the_relay_and_names_the_task(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    relay = _relay(tmp_path)

    async def failing_status_loop() -> None:
        await asyncio.sleep(0.05)
        raise RuntimeError("boom")

    relay._status_loop = failing_status_loop  # type: ignore[method-assign]
    with caplog.at_level(logging.ERROR, logger="relay"):
        await asyncio.wait_for(relay.serve(), 5.0)
    assert relay.failed
    assert "task status failed; shutting down" in caplog.text
    assert "RuntimeError: boom" in caplog.text
    assert relay.udp is None  # shut down: socket closed, nothing left running


async def test_stop_cancels_every_task(tmp_path: Path) -> None:
    relay = _relay(tmp_path)
    serving = asyncio.create_task(relay.serve())
    assert isinstance(relay.notifier, ReadyNotifier)
    await asyncio.wait_for(relay.notifier.ready.wait(), 5.0)  # bound, tasks started
    tasks = list(relay._tasks)
    assert {t.get_name() for t in tasks} >= {"serial", "status"}
    relay.stop.set()
    await asyncio.wait_for(serving, 5.0)
    assert all(t.done() for t in tasks) and not relay.failed
