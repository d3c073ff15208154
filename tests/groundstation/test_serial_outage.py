"""A USB glitch between the relay and the controller, against the real programs.

``groundstation fly`` -> UDP -> the real ``relay`` -> a pty that the test owns -> the
test's "cable" -> the pty of the real ``quad-sim``. The cable can be pulled (the relay's
device vanishes, as on a USB replug: serial_up = 0) and put back, or muted (bytes towards
the controller are lost while the relay's device stays open: serial_up stays 1, the
controller runs its own watchdog and disarms itself unseen by the relay).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import tty
from pathlib import Path
from typing import Any

import pytest

from tests.relay.conftest import base_args
from tests.relay.helpers import QUAD_SIM, RelayProc, make_key
from tests.relay.test_with_quad_sim import QuadSim

from .helpers import start_gs, write_table

pytestmark = pytest.mark.skipif(not os.path.exists(QUAD_SIM), reason="quad-sim not installed")

OUTAGE_S = 3.0
"""The glitch of the report: 2.5-4 s without serial."""


class Cable:
    """Bytes both ways between the simulator's pty and a pty the relay opens by ``link``."""

    def __init__(self, sim_path: Path, link: Path) -> None:
        self.loop = asyncio.get_running_loop()
        self.link = link
        self.sim = os.open(sim_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.sim)
        self.master = self.slave = -1
        self.muted = False
        self.loop.add_reader(self.sim, self._from_sim)
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        tmp.replace(self.link)
        self.loop.add_reader(self.master, self._from_relay)

    def unplug(self) -> None:
        """The USB device vanishes: the relay's reads fail, the path is gone."""
        if self.master >= 0:
            self.loop.remove_reader(self.master)
            os.close(self.master)
            os.close(self.slave)
            self.master = self.slave = -1
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()

    def _from_sim(self) -> None:
        with contextlib.suppress(BlockingIOError):
            data = os.read(self.sim, 65536)
            if self.master >= 0 and data:
                with contextlib.suppress(BlockingIOError):
                    os.write(self.master, data)

    def _from_relay(self) -> None:
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            return
        if not self.muted:
            with contextlib.suppress(BlockingIOError):
                os.write(self.sim, data)

    def close(self) -> None:
        self.unplug()
        self.loop.remove_reader(self.sim)
        os.close(self.sim)


async def _outage_flight(
    tmp_path: Path, mode: str
) -> tuple[int, str, list[dict[str, Any]], list[dict[str, Any]]]:
    """Fly 40 % for 6 s then 3 % (a row that would re-arm a disarmed controller); 1 s into
    the first row the cable is pulled (``mode`` "unplug") or muted ("mute") for OUTAGE_S."""
    key_path, _ = make_key(tmp_path)
    cfg = tmp_path / "sim.toml"  # the controller's own failsafe lands and disarms in 1.5 s
    cfg.write_text("[controller.CONNECTION]\nfailsafe_duration = 1.5\n", encoding="utf-8")
    truth = tmp_path / "truth.jsonl"
    sim = await QuadSim.start(tmp_path / "sim", "--truth-log", str(truth), "--config", str(cfg))
    cable = Cable(tmp_path / "sim", tmp_path / "fc")
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path, http=False))
    logs = tmp_path / "logs"
    try:
        await relay.notify.wait_status("serial=up")
        table = write_table(tmp_path / "t.csv", "40,0,0,0,6\n3,0,0,0,6\n")
        host, port = relay.listen
        proc = await start_gs(
            "fly", str(table), "--relay", f"{host}:{port}", "--key", str(key_path),
            "--log", str(logs), "--no-plot", "--failsafe-duration", "3",
        )  # fmt: skip
        assert proc.stderr is not None
        async with asyncio.timeout(30):
            while b"row 1/2" not in (line := await proc.stderr.readline()):
                assert line, "ground station ended before the first row"
        await asyncio.sleep(1.0)  # the stimulus: 1 s into the row, the glitch
        if mode == "unplug":
            n = len(relay.notify.messages)
            cable.unplug()
            await relay.notify.wait_status("serial=down", since=n, within=3)
        else:
            cable.muted = True
        await asyncio.sleep(OUTAGE_S)  # the stimulus: the glitch's length
        if mode == "unplug":
            cable.plug()
        else:
            cable.muted = False
        _out, err = await asyncio.wait_for(proc.communicate(), 40)
        assert proc.returncode is not None
        rc = proc.returncode
    finally:
        await relay.stop()
        await sim.stop()  # flushes the truth log
        cable.close()
    (log,) = logs.glob("*-t.jsonl")
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    states = [json.loads(line) for line in truth.read_text().splitlines() if line]
    return rc, err.decode(), recs, states


def _checks(recs: list[dict[str, Any]], states: list[dict[str, Any]], event: str) -> None:
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert event in names and "abort" in names, names
    t_ev = next(r["t"] for r in recs if r["type"] == "event" and r["name"] == event)
    late = [r for r in recs if r["type"] == "setpoint" and r["t"] > t_ev]
    assert late and all(r["source"] in ("abort", "disarm") for r in late), "the table resumed"
    assert not [r for r in recs if r["type"] == "setpoint" and r.get("row") == 1]
    assert late[-1]["flags"] == 0
    assert recs[-1]["type"] == "end" and recs[-1]["result"] == "aborted"
    # The controller disarmed itself during the glitch and was never armed again.
    armed = [bool(s["armed"]) for s in states]
    first_off = armed.index(False, armed.index(True))
    assert not any(armed[first_off:]), "re-armed after the glitch"


async def test_serial_outage_while_armed_aborts_the_table_for_good(tmp_path: Path) -> None:
    rc, err, recs, states = await _outage_flight(tmp_path, "unplug")
    assert rc == 1, err
    _checks(recs, states, "serial_down")
    names = [r["name"] for r in recs if r["type"] == "event"]
    assert "serial_back" in names
    assert "Traceback" not in err
    assert "SERIAL DOWN" in err  # the progress line
    assert "flight aborted (relay reported the serial link to the controller down)" in err


async def test_controller_that_disarmed_itself_aborts_the_table(tmp_path: Path) -> None:
    """The relay never sees the glitch (serial stays up): LIST_CHECKER tells."""
    rc, err, recs, states = await _outage_flight(tmp_path, "mute")
    assert rc == 1, err
    assert not [r for r in recs if r["type"] == "relay_status" and not r["serial_up"]]
    _checks(recs, states, "controller_disarmed")
    ev = {r["name"]: r["detail"] for r in recs if r["type"] == "event"}
    # Its watchdog landed it (LANDED_DISARMED on touchdown) or ran out (WATCHDOG_DISARMED).
    assert re.search(r"\b(WATCHDOG|LANDED)_DISARMED\b", ev["controller_disarmed"]), ev
    assert "Traceback" not in err
    assert "flight aborted (controller" in err, err
