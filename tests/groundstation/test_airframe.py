"""The preflight's airframes and flight models (groundstation/airframe.py): the vehicle of
the flight, chosen with ``--fc`` / ``--airframe``; ``check`` and ``fly`` refuse a table
that climbs away, before anything spins (no simulator is started)."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.airframe import (
    AirframeError,
    AngleModeModel,
    QuadlinkModel,
    betaflight_sim_airframe,
    load_airframe,
    model_for,
)
from groundstation.preflight import MAX_HEIGHT_M, preflight
from groundstation.tables import load_table

from .helpers import run_gs, write_table

ROOT = Path(__file__).resolve().parents[2]
SQUARE = ROOT / "tables" / "square.csv"
FIVE_INCH = """[airframe]
name = "test 5-inch"
mass_kg = 0.65
hover_throttle = 0.36
"""


def test_the_vehicle_of_the_flight_is_chosen_by_fc_or_a_file(tmp_path: Path) -> None:
    assert isinstance(model_for("quadlink"), QuadlinkModel)
    assert isinstance(model_for(None), QuadlinkModel)
    bf = model_for("betaflight")
    assert isinstance(bf, AngleModeModel)
    assert bf.airframe.mass_kg == pytest.approx(0.65)  # quad-sim's 5-inch preset
    assert 0.35 < bf.airframe.hover_throttle < 0.37
    f = tmp_path / "a.toml"
    f.write_text(FIVE_INCH)
    frame = load_airframe(f)
    assert frame.name == "test 5-inch" and frame.hover_throttle == 0.36
    assert isinstance(model_for("quadlink", frame), AngleModeModel)
    assert frame.thrust_n(0.36) == pytest.approx(0.65 * 9.80665)


def test_a_thrust_curve_gives_the_hover_throttle(tmp_path: Path) -> None:
    f = tmp_path / "curve.toml"
    f.write_text(
        "[airframe]\nmass_kg = 1.0\nthrust_curve = [[0.0, 0.0], [0.5, 9.80665], [1.0, 30.0]]\n"
    )
    frame = load_airframe(f)
    assert frame.hover_throttle == pytest.approx(0.5)
    assert frame.thrust_n(0.75) == pytest.approx((9.80665 + 30.0) / 2)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("[airframe]\nhover_throttle = 0.4\n", "airframe.mass_kg"),
        ("[airframe]\nmass_kg = 0.5\n", "hover_throttle"),
        ("[airframe]\nmass_kg = 0.5\nhover_throttle = 0.4\nwings = 2\n", "airframe.wings"),
        ("[airframe]\nmass_kg = 0.5\nhover_throttle = 1.4\n", "airframe.hover_throttle"),
        ("mass_kg = 0.5\n", "one [airframe] table"),
        (
            "[airframe]\nmass_kg = 5.0\nthrust_curve = [[0.0, 0.0], [1.0, 20.0]]\n",
            "does not lift",
        ),
    ],
)
def test_a_bad_airframe_file_is_one_line_naming_file_and_key(
    tmp_path: Path, body: str, needle: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(body)
    with pytest.raises(AirframeError) as exc:
        load_airframe(f)
    msg = str(exc.value)
    assert "\n" not in msg and str(f) in msg and needle in msg, msg


def test_the_x525_square_climbs_away_on_the_5_inch_and_lands_on_the_x525() -> None:
    table = load_table(SQUARE)
    bf = preflight(table, 0, model_for("betaflight"))
    assert bf.climbs_away and bf.max_height_m > MAX_HEIGHT_M and not bf.ok
    problem = bf.problem()
    assert problem is not None and "climbs away" in problem
    x525 = preflight(table, 1, model_for("quadlink"))
    assert x525.ok and not x525.climbs_away


def test_a_betaflight_table_ending_in_the_air_is_landed_by_the_relay(tmp_path: Path) -> None:
    table = load_table(write_table(tmp_path / "up.csv", "42%,0,0,0,1\n30%,0,0,0,1\n36%,0,0,0,3\n"))
    r = preflight(table, 0, AngleModeModel(betaflight_sim_airframe()))
    assert r.left_ground and r.landed_by_relay and r.ends_on_ground
    assert r.touchdown_mps <= 1.0  # the relay's landing (shared.bf_descent), not a drop
    assert "landed by the relay" in r.summary()


async def test_check_and_fly_refuse_a_table_that_climbs_away(tmp_path: Path) -> None:
    res = await run_gs("check", str(SQUARE), "--sim", "--fc", "betaflight")
    assert res.rc == 1, res.out + res.err
    assert "5-inch" in res.out and "climbs away" in res.err, res.err
    res = await run_gs("check", str(SQUARE), "--sim")  # the X525 it was written for
    assert res.rc == 0, res.err
    # fly: refused by the preflight before the simulator starts (nothing spins)
    res = await run_gs(
        "fly", str(SQUARE), "--sim", "--fc", "betaflight", "--log", str(tmp_path / "f")
    )
    assert res.rc == 1, res.err
    assert "climbs away" in res.err and "not flying" in res.err, res.err
    assert "simulator:" not in res.err and not (tmp_path / "f").exists()
    res = await run_gs("check", str(SQUARE), "--fc", "betaflight")
    assert res.rc == 2 and "need --sim" in res.err, res.err
    frame = tmp_path / "a.toml"
    frame.write_text(FIVE_INCH)
    res = await run_gs("check", str(SQUARE), "--sim", "--airframe", str(frame))
    assert res.rc == 1 and "test 5-inch" in res.out, res.out + res.err
