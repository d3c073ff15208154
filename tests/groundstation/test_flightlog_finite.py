"""The flight log writer never writes what its reader refuses."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from groundstation.flightlog import FlightLog, read_log


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_number_is_refused_and_the_log_stays_readable(
    tmp_path: Path, bad: float, caplog: pytest.LogCaptureFixture
) -> None:
    flog = FlightLog(tmp_path, "test")
    flog.write("start", mode="test")
    flog.write("attitude", angle_x=bad, angle_y=0.0, angle_z=0.0)
    flog.write("motors", m=[0.1, 0.1, bad, 0.1])
    flog.write("attitude", angle_x=1.0, angle_y=0.0, angle_z=0.0)
    flog.close()
    recs = read_log(flog.path)
    assert [r["type"] for r in recs] == ["start", "attitude"]
    assert flog.refused == 2 and flog.records == 2
    assert len([r for r in caplog.records if "non-finite" in r.getMessage()]) == 1
