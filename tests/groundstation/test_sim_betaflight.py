"""``groundstation fly TABLE --sim --fc betaflight``: the whole Betaflight stack for a
newcomer, with real processes (quad-sim + Betaflight SITL, relay fc-setup, relay --fc
betaflight), all stopped afterwards."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from groundstation.flight import EXIT_LINK, EXIT_OK, EXIT_USAGE
from tests.betaflight import sitl_binary

from .test_sim import leftovers, run_in

DATA = Path(__file__).resolve().parents[1] / "data"


def _msp_port_open() -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", 5761)) == 0


async def test_a_missing_sitl_is_one_line_naming_the_build(tmp_path: Path) -> None:
    rc, out, err = await run_in(
        tmp_path,
        "fly",
        str(DATA / "betaflight-short.csv"),
        "--sim",
        "--fc",
        "betaflight",
        "--sitl",
        str(tmp_path / "no-such-sitl"),
        "--log",
        str(tmp_path / "flights"),
    )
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
    rc, out, err = await run_in(
        tmp_path,
        "fly",
        str(DATA / "betaflight-short.csv"),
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
    assert rc == EXIT_OK, out + err
    assert "flight report: completed" in out, out
    truth = [json.loads(ln) for p in logs.glob("*-truth.jsonl") for ln in p.open()]
    assert truth, "no truth log kept"
    assert max(r["pos"][2] for r in truth) > 0.5
    assert truth[-1]["pos"][2] < 0.05 and not truth[-1]["armed"], truth[-1]
    assert not leftovers(tmp_path)
    assert not _msp_port_open(), "the SITL is still running"
