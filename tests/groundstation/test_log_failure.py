"""A flight log that stops being writable mid-flight never stops the setpoint stream.

The real ``groundstation fly`` runs against a real relay and quad-sim (SimStack, started by
the test) with a file-size limit (RLIMIT_FSIZE, which any user may lower and CI has): once
the log reaches it, every write fails with EFBIG, as on a full disk, for real, in the
kernel. Python ignores SIGXFSZ, so the process sees the OSError.
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import os
import resource
from pathlib import Path

import pytest

from groundstation.flightlog import FlightLog
from groundstation.simstack import SimStack

from .helpers import GS, write_table

LOG_LIMIT_BYTES = 24_000
"""A few seconds of a flight log (~7 kB/s): the limit is hit during the first row."""


def _limit_file_size() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LOG_LIMIT_BYTES, LOG_LIMIT_BYTES))


async def _fly(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        GS,
        *args,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        preexec_fn=_limit_file_size,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_full_log_keeps_flying_and_says_so(tmp_path: Path) -> None:
    table = write_table(tmp_path / "t.csv", "40,0,0,0,6\n")
    logs = tmp_path / "logs"
    truth = tmp_path / "truth.jsonl"
    async with SimStack() as stack:
        stack.keep_truth_log(truth)
        assert stack.relay is not None and stack.key_path is not None
        link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
        rc, _, err = await _fly("fly", str(table), *link, "--log", str(logs), "--no-plot")
        errors = await _fly("errors", *link)
    assert rc == 0, err  # the flight completed
    assert "Traceback" not in err
    assert err.count("write failed") == 1, err  # warned once ...
    assert "the flight log stopped at t=" in err  # ... and said so at the end
    (log,) = logs.glob("*-t.jsonl")
    raw = log.read_bytes()
    assert len(raw) <= LOG_LIMIT_BYTES and raw.endswith(b"\n")
    recs = [json.loads(line) for line in raw.decode().splitlines()]  # whole records only
    assert recs[0]["type"] == "start" and recs[-1]["type"] != "end"
    # The stream never stopped: the controller flew the whole table and was disarmed by
    # the ground station, its own watchdog never fired.
    assert errors[0] == 0 and "WATCHDOG_FIRED" not in errors[1], errors
    states = [json.loads(line) for line in truth.read_text().splitlines() if line]
    flying = [s["t"] for s in states if s["armed"] and s["setpoint"][0] > 0.39]
    assert flying and flying[-1] - flying[0] > 5.5
    assert not states[-1]["armed"]
    assert not any(int(s["setpoint"][4]) & 2 for s in states)  # no FAILSAFE setpoint


async def test_unwritable_log_refuses_to_arm(tmp_path: Path) -> None:
    """A log that cannot even be created: one line, nothing flown."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    table = write_table(tmp_path / "t.csv", "40,0,0,0,1\n")
    async with SimStack() as stack:
        assert stack.relay is not None and stack.key_path is not None
        link = ["--relay", str(stack.relay), "--key", str(stack.key_path)]
        rc, _, err = await _fly("fly", str(table), *link, "--log", str(blocker / "sub"))
    assert rc == 4, err
    assert "cannot create the flight log" in err and "not arming" in err
    assert "Traceback" not in err and err.count("\n") == 1, err


def _swap_fd(flog: FlightLog, fd: int) -> None:
    """Point the log at another open file (a disk that fills up under it)."""
    assert flog._fd is not None
    os.close(flog._fd)
    flog._fd = fd


def test_enospc_from_dev_full_warns_once_and_keeps_the_good_records(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    flog = FlightLog(tmp_path, "table")
    for k in range(3):
        flog.write("setpoint", k=k)
    good = flog.path.read_bytes()
    _swap_fd(flog, os.open("/dev/full", os.O_WRONLY))  # every write: ENOSPC, for real
    with caplog.at_level(logging.WARNING):
        for k in range(50):
            flog.write("setpoint", k=k)  # never raises
        flog.sync()
        flog.close()
    assert [r.levelname for r in caplog.records] == ["WARNING"]  # once
    assert flog.failure == os.strerror(errno.ENOSPC) and flog.records == 3
    assert flog.failure_text is not None and "it keeps the 3 records" in flog.failure_text
    assert flog.path.read_bytes() == good


def test_failing_fsync_is_a_failure_too_and_close_never_raises(tmp_path: Path) -> None:
    flog = FlightLog(tmp_path, "table")
    r, w = os.pipe()  # fsync on a pipe: EINVAL
    try:
        _swap_fd(flog, w)
        flog.write("event", name="x")
        flog.sync()
        assert flog.failure is not None
        flog.write("event", name="y")  # ignored, no error
        flog.close()
        flog.close()
    finally:
        os.close(r)
