"""``groundstation sim``: quad-sim and a real relay kept up between commands until Ctrl-C.

Also the flight report against a real relay (not ``--sim``): ``fly --relay --key``
prints it from the log, and a one-shot ``--sim`` admin command says nothing persists.
"""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

from .helpers import GS, run_gs, write_table

START_TIMEOUT_S = 30.0


def _leftovers(tmp_path: Path) -> list[Path]:
    return list(tmp_path.glob("quadlink-sim-*"))


async def test_sim_keeps_params_between_commands_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    key = tmp_path / "sim.key"
    proc = await asyncio.create_subprocess_exec(
        GS,
        "sim",
        "--key",
        str(key),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=dict(os.environ, TMPDIR=str(tmp_path)),
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(START_TIMEOUT_S):
            lines = [(await proc.stdout.readline()).decode() for _ in range(2)]
        assert lines[0].startswith("groundstation sim: quad-sim and a relay are running on")
        assert lines[1].startswith("give every other command:  --relay 127.0.0.1:")
        link = lines[1].split(":  ", 1)[1].split()
        assert link[2:] == ["--key", str(key)] and oct(key.stat().st_mode & 0o777) == "0o600"

        r = await run_gs("param", "set", "CONNECTION", "failsafe_power", "0.35", *link)
        assert r.rc == 0, r.err
        r = await run_gs("param", "get", "CONNECTION", "failsafe_power", *link)
        assert r.rc == 0 and "= 0.35" in r.out, (r.out, r.err)  # it persisted

        table = write_table(tmp_path / "hop.csv", "30,0,0,0,0.5\n")
        r = await run_gs("fly", str(table), *link, "--log", str(tmp_path / "logs"), "--no-plot")
        assert r.rc == 0, r.err
        # the report against a real relay, from the log: what happened first
        preflight, report = r.out.split("\n", 1)  # the preflight's line comes first
        assert preflight.startswith("preflight ok: "), r.out
        assert report.startswith(
            "flight report: completed (exit 0): armed but never left the ground"
            " (highest power 30 %)"
        ), r.out
        assert "link: rtt p50" in r.out and "relay failsafes 0" in r.out
        (log,) = (tmp_path / "logs").glob("*-hop.jsonl")
        r = await run_gs("report", str(log))
        assert r.rc == 0 and r.out.startswith("flight report: completed (exit 0)"), r.err
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
        _out, err = await asyncio.wait_for(proc.communicate(), 20)
    assert proc.returncode == 0, err.decode()
    assert "stopping quad-sim and the relay" in err.decode()
    assert not _leftovers(tmp_path), "its private folder is removed"


async def test_one_shot_sim_admin_says_nothing_persists(tmp_path: Path) -> None:
    r = await run_gs("errors", "--sim")
    assert r.rc == 0, r.err
    (line,) = [x for x in r.err.splitlines() if "nothing persists" in x]
    assert "groundstation sim" in line


async def test_sim_refuses_a_bad_key_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    bad.chmod(0o600)
    r = await run_gs("sim", "--key", str(bad))
    assert r.rc == 3 and len(r.err.strip().splitlines()) == 1, r.err
    assert str(bad) in r.err and "Traceback" not in r.err
