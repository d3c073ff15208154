"""``groundstation fly TABLE --sim --fc betaflight``: the whole Betaflight stack for a
newcomer, with real processes (quad-sim + Betaflight SITL, relay fc-setup, relay --fc
betaflight), all stopped afterwards."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
from pathlib import Path
from typing import Any

import pytest

from groundstation.flight import EXIT_ABORTED, EXIT_LINK, EXIT_OK, EXIT_USAGE
from tests.betaflight import sitl_binary

from .helpers import GS, keyboard_gs, until_stderr
from .test_sim import leftovers, run_in, sim_env

DATA = Path(__file__).resolve().parents[1] / "data"


def _msp_port_open() -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", 5761)) == 0


async def fly_betaflight_short(
    tmp_path: Path, sitl: Path, *extra: str, timeout_s: float = 60.0
) -> tuple[int, str, str]:
    """``fly tests/data/betaflight-short.csv --sim --fc betaflight --sitl SITL``, logs in
    ``tmp_path/flights``."""
    return await run_in(
        tmp_path,
        "fly",
        str(DATA / "betaflight-short.csv"),
        "--sim",
        "--fc",
        "betaflight",
        "--sitl",
        str(sitl),
        "--log",
        str(tmp_path / "flights"),
        *extra,
        timeout_s=timeout_s,
    )


async def test_a_missing_sitl_is_one_line_naming_the_build(tmp_path: Path) -> None:
    rc, out, err = await fly_betaflight_short(tmp_path, tmp_path / "no-such-sitl")
    # the preflight's warning comes first (this table's last row lands at ~1.9 m/s on the
    # 5-inch, in the model as in SITL: docs/PERFORMANCE.md), then the one error line
    lines = [
        ln
        for ln in err.splitlines()
        if not ln.startswith(("simulator:", "groundstation: warning: preflight:"))
    ]
    assert rc == EXIT_LINK, (out, err)
    assert len(lines) == 1 and "make betaflight-sitl" in lines[0], err
    assert str(tmp_path / "no-such-sitl") in lines[0]
    assert not leftovers(tmp_path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--fc", "betaflight"), "needs --sim"),
        (("--sim", "--sitl", "x"), "--sitl needs --sim --fc betaflight"),
    ],
)
async def test_fc_and_sitl_need_sim(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    rc, _, err = await run_in(tmp_path, "fly", str(DATA / "betaflight-short.csv"), *args)
    assert rc == EXIT_USAGE and message in err, err


@pytest.mark.betaflight_sitl
@pytest.mark.timeout(400)
async def test_fly_sim_betaflight_takes_off_lands_and_stops_everything(tmp_path: Path) -> None:
    binary = sitl_binary()
    logs = tmp_path / "flights"
    # quad-sim may wait for another SITL run's machine-wide lock
    rc, out, err = await fly_betaflight_short(tmp_path, binary, "--no-plot", timeout_s=360)
    assert rc == EXIT_OK, out + err
    assert "flight report: completed" in out, out
    truth = [json.loads(ln) for p in logs.glob("*-truth.jsonl") for ln in p.open()]
    assert truth, "no truth log kept"
    assert max(r["pos"][2] for r in truth) > 0.5
    assert truth[-1]["pos"][2] < 0.05 and not truth[-1]["armed"], truth[-1]
    assert not leftovers(tmp_path)
    assert not _msp_port_open(), "the SITL is still running"


@pytest.mark.betaflight_sitl
@pytest.mark.timeout(400)
async def test_joystick_keyboard_sim_betaflight_arms_flies_and_disarms(tmp_path: Path) -> None:
    """``groundstation joystick --keyboard --sim --fc betaflight`` on a real pty: arm, a few
    seconds of stick input (power above Betaflight's 36.4 % hover, a tilt in the air),
    power to zero, disarm; through the real relay (fc-setup, --fc betaflight) to
    Betaflight SITL flying the plant."""
    binary = sitl_binary()
    logs = tmp_path / "logs"
    async with keyboard_gs(tmp_path, "--fc", "betaflight", "--sitl", str(binary)) as (
        proc,
        master,
    ):
        await until_stderr(proc, "not armed", 360)  # quad-sim may wait for the SITL lock
        os.write(master, b"t")
        await until_stderr(proc, "controller armed", 10)
        # the joystick path slews power (about 0.5 per second): 42.5 % after 0.85 s, then
        # climbing (Betaflight holds no height: open loop around its 36.4 % hover)
        os.write(master, b"w" * 17)
        await asyncio.sleep(1.6)
        os.write(master, b"s" * 3)  # 35 %: just below hover, the climb slows
        for _ in range(10):  # a right tilt held for about 1 s (a terminal's key repeat)
            os.write(master, b"l")
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.5)
        os.write(master, b"x")  # power to zero (a drop from a metre or two), then disarm
        await asyncio.sleep(2.0)
        os.write(master, b"g")
        await until_stderr(proc, "not armed", 10)
        proc.send_signal(signal.SIGINT)
        out, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == EXIT_OK, err.decode()
    assert out.decode().startswith("flight report: completed"), out.decode()
    truth = [json.loads(ln) for p in logs.glob("*-truth.jsonl") for ln in p.open()]
    assert truth, "no truth log kept"
    armed = [r["armed"] for r in truth]
    assert True in armed and not armed[-1], "armed from the keyboard, disarmed at the end"
    assert max(r["pos"][2] for r in truth) > 0.3, "never took off"
    assert max(r["true_angles"][0] for r in truth) > 2.0, "the tilt key never tilted it"
    assert truth[-1]["pos"][2] < 0.05
    assert not _msp_port_open(), "the SITL is still running"


@pytest.mark.betaflight_sitl
@pytest.mark.timeout(400)
async def test_a_height_table_is_refused_before_anything_spins(tmp_path: Path) -> None:
    """Betaflight here holds no height (docs/BETAFLIGHT.md "Vertical modes"): a table with
    height, climb or land rows is refused once the link is up, before any ARM setpoint."""
    binary = sitl_binary()
    table = tmp_path / "h.csv"
    table.write_text("power,angle_x,angle_y,angle_z,duration\n2 m,0,0,0,3\nland,0,0,0,5\n")
    logs = tmp_path / "flights"
    rc, out, err = await run_in(
        tmp_path,
        "fly",
        str(table),
        "--sim",
        "--fc",
        "betaflight",
        "--sitl",
        str(binary),
        "--log",
        str(logs),
        "--no-plot",
        timeout_s=360,  # quad-sim may wait for another SITL run's machine-wide lock
    )
    assert rc == EXIT_USAGE, out + err
    assert f"{table}:2: power: 2 m: the controller cannot hold height (no climb_max)" in err
    assert f"{table}:3: power: land: the controller does not land itself" in err
    assert "the controller cannot fly this; nothing was sent" in err
    assert not list(logs.glob("*.jsonl")), "refused before the flight log (nothing armed)"
    assert not leftovers(tmp_path)
    assert not _msp_port_open(), "the SITL is still running"


TOUCHDOWN_MAX_MPS = 1.5
DISARM_AFTER_TOUCHDOWN_S = 3.0
"""The bounds for an abort on Betaflight (docs/BETAFLIGHT.md "Abort, link loss and the
end of a table")."""


def _truth_records(tmp_path: Path) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for p in tmp_path.glob("quadlink-sim-*/truth.jsonl"):
        for ln in p.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except ValueError:
                continue  # a line being written
    return out


@pytest.mark.betaflight_sitl
@pytest.mark.timeout(500)
async def test_one_ctrl_c_in_a_hover_lands_and_disarms(tmp_path: Path) -> None:
    """``fly --sim --fc betaflight``: climb to a hover at 3-10 m, one Ctrl-C: the relay
    lands the vehicle at a controlled rate (touchdown <= 1.5 m/s on the plant's truth)
    and disarms it within 3 s of the touchdown; the report gives the touchdown speed."""
    binary = sitl_binary()
    logs = tmp_path / "flights"
    proc = await asyncio.create_subprocess_exec(
        GS,
        "fly",
        str(DATA / "betaflight-hover-high.csv"),
        "--sim",
        "--fc",
        "betaflight",
        "--sitl",
        str(binary),
        "--log",
        str(logs),
        "--no-plot",
        env=sim_env(tmp_path),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        # the hover: above 3 m for a second and no longer climbing or sinking fast
        # (quad-sim may first wait minutes for another SITL run's machine-wide lock)
        high_since: float | None = None
        at_abort: dict[str, Any] | None = None
        async with asyncio.timeout(400):
            while at_abort is None:
                await asyncio.sleep(0.2)
                assert proc.returncode is None, "the flight ended before the hover"
                truth = _truth_records(tmp_path)
                if not truth:
                    continue
                r = truth[-1]
                z, vz = r["pos"][2], r["vel"][2]
                if z >= 3.0 and high_since is None:
                    high_since = r["mono"]
                if high_since is not None and r["mono"] - high_since >= 1.0 and abs(vz) < 1.0:
                    at_abort = r
        proc.send_signal(signal.SIGINT)
        done = asyncio.ensure_future(proc.communicate())
        finished, _ = await asyncio.wait([done], timeout=90)
        if not finished:  # never disarmed: the second Ctrl-C disarms; say what it saw
            proc.send_signal(signal.SIGINT)
            out_b, err_b = await asyncio.wait_for(done, 30)
            raise AssertionError("no disarm 90 s after the Ctrl-C:\n" + (out_b + err_b).decode())
        out_b, err_b = done.result()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    out, err = out_b.decode(), err_b.decode()
    assert proc.returncode == EXIT_ABORTED, out + err
    z_abort = at_abort["pos"][2]
    assert 3.0 <= z_abort <= 10.0, at_abort
    truth = [json.loads(ln) for p in logs.glob("*-truth.jsonl") for ln in p.open()]
    after = [r for r in truth if r["mono"] >= at_abort["mono"]]
    down = next(i for i, r in enumerate(after) if r["pos"][2] <= 0.005)
    touchdown = -after[down - 1]["vel"][2]
    t_down = after[down]["mono"]
    off = next(r for r in after[down:] if not r["armed"])
    fastest = max(-r["vel"][2] for r in after[:down])
    print(
        f"abort at {z_abort:.1f} m: fastest descent {fastest:.2f} m/s, touchdown "
        f"{touchdown:.2f} m/s, disarmed {off['mono'] - t_down:.2f} s after it"
    )
    assert touchdown <= TOUCHDOWN_MAX_MPS, touchdown
    assert off["mono"] - t_down <= DISARM_AFTER_TOUCHDOWN_S, (off, after[down])
    assert all(not r["armed"] and r["pos"][2] < 0.05 for r in truth[-5:])
    assert "touchdown:" in out and "landed, disarmed on touchdown" in out, out
    assert not leftovers(tmp_path)
    assert not _msp_port_open(), "the SITL is still running"
