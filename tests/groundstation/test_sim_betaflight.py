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

import pytest

from groundstation.flight import EXIT_LINK, EXIT_OK, EXIT_USAGE
from tests.betaflight import sitl_binary

from .helpers import keyboard_gs, until_stderr
from .test_sim import leftovers, run_in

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
    lines = [ln for ln in err.splitlines() if not ln.startswith("simulator:")]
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
