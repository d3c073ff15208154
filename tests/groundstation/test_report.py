"""The flight report: what happened first, in words; tracking only for a vehicle that flew."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from groundstation.cli import main as gs_main
from groundstation.cli import print_flight_report
from groundstation.flightlog import FlightLog, log_name
from groundstation.report import analyse


def _flight(
    tmp_path: Path,
    *,
    armed: bool = True,
    power: float = 0.6,
    height: float | None = None,
    result: str = "completed",
    events: tuple[tuple[str, str], ...] = (),
    sim: bool = True,
    name: str = "square",
) -> Path:
    flog = FlightLog(tmp_path, name)
    flog.write("start", mode="table", table=f"{name}.csv", relay="127.0.0.1:1", sim=sim)
    sp: dict[str, Any] = {
        "angle_x": 0.0,
        "angle_y": 0.0,
        "angle_z": 0.0,
        "source": "arm",
        "row": None,
    }
    flog.write("setpoint", seq=1, power=0.0, flags=1, **sp)
    if armed:
        flog.event("armed", "controller confirmed (ARMED at 1000 ms)")
    else:
        flog.write("error", message="controller refused to arm (ARM_REFUSED)")
        flog.event("arm_failed", "controller refused to arm (ARM_REFUSED)")
    for k in range(5):
        flog.write("setpoint", seq=2 + k, power=power, flags=1, **{**sp, "source": "table"})
        flog.write("attitude", angle_x=1.0, angle_y=0.0, angle_z=0.0, rate_x=0, rate_y=0, rate_z=0)
        if height is not None:
            flog.write("height", height_m=height * k / 4)
    for n, d in events:
        flog.event(n, d)
    flog.write("link", rtt_p50_ms=12.5, rtt_p95_ms=40.0, loss_pct=1.0, requests=100, responses=99)
    flog.write("end", result=result, exit_code=0 if result == "completed" else 1)
    flog.close()
    return flog.path


def _truth(log: Path, top: float, end: float = 0.0) -> Path:
    """A truth log that climbs to ``top`` and comes back down to ``end`` (0.1 s apart,
    gently: the descent takes 5 s)."""
    truth = log.with_name(log.stem + "-truth.jsonl")
    q = [1.0, 0.0, 0.0, 0.0]
    zs = [top * i / 9 for i in range(10)] + [end + (top - end) * (49 - i) / 50 for i in range(50)]
    rows = [{"t": i / 10, "true_q": q, "est_q": q, "position": [0, 0, z]} for i, z in enumerate(zs)]
    truth.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return truth


def test_a_flight_that_never_armed_gets_one_line(tmp_path: Path) -> None:
    log = _flight(tmp_path, armed=False, result="error")
    text = analyse(log).text()
    assert text == f"flight report: {log}: never armed: controller refused to arm (ARM_REFUSED)"


def test_a_grounded_vehicle_gets_no_tracking_and_the_reason_first(tmp_path: Path) -> None:
    log = _flight(tmp_path, power=0.4)
    rep = analyse(log, _truth(log, 0.0))
    first, *rest = rep.text().splitlines()
    assert first.startswith("flight report: completed (exit 0): armed but never left the ground")
    assert "highest power 40 %" in first and "hover" in first
    assert "  tracking: not shown (the vehicle did not fly)" in rest
    assert not any("rms" in line for line in rest)


def test_a_flight_that_took_off_says_how_high_and_shows_tracking(tmp_path: Path) -> None:
    log = _flight(tmp_path)
    text = analyse(log, _truth(log, 1.25)).text()
    first = text.splitlines()[0]
    assert first == (
        "flight report: completed (exit 0): took off, max height 1.25 m, landed at 0.25 m/s; "
        "completed the table and disarmed"
    )
    assert "angle_x  rms 1.00°  max 1.00°  n=5" in text
    assert "link: rtt p50 12.50 ms p95 40.00 ms, loss 1.0% (99/100 answered)" in text


def test_height_from_the_flight_log_itself(tmp_path: Path) -> None:
    # a real vehicle: no truth log; height telemetry in the flight log is used when present
    text = analyse(_flight(tmp_path, height=2.0, sim=False)).text()
    assert "took off, max height 2.00 m" in text and "(telemetry)" in text


def test_a_real_flight_without_height_data_says_so(tmp_path: Path) -> None:
    text = analyse(_flight(tmp_path, sim=False)).text()
    assert "armed, highest power 60 % (height not in the log)" in text
    assert "rms" in text  # it may have flown: the tracking is shown


def test_an_aborted_flight_says_why(tmp_path: Path) -> None:
    events = (("failsafe", "relay failsafe #1"), ("abort", "relay FAILSAFE"))
    log = _flight(tmp_path, result="aborted", events=events)
    first, *rest = analyse(log, _truth(log, 0.8)).text().splitlines()
    want = (
        "took off, max height 0.80 m, landed at 0.16 m/s; aborted (relay FAILSAFE): "
        "levelled, descended, disarmed"
    )
    assert want in first
    assert any("relay failsafes 1" in line for line in rest)


def test_an_abort_on_the_ground_says_so_and_not_the_abort_power(tmp_path: Path) -> None:
    # Ctrl-C while a 30 % row held the vehicle on the ground: the abort's FAILSAFE setpoints
    # carry hover + 10 % (55 %), the controller disarmed at once (nothing to land)
    sp = {"angle_x": 0.0, "angle_y": 0.0, "angle_z": 0.0, "row": None, "source": "abort"}
    events = (("abort", "Ctrl-C"),)
    log = _flight(tmp_path, power=0.3, result="aborted", events=events)
    lines = log.read_text().splitlines()
    abort_sp = json.dumps({"t": 9.0, "utc": "x", "type": "setpoint", "seq": 99, "power": 0.55,
                           "flags": 3, **sp})  # fmt: skip
    log.write_text("\n".join([*lines[:-2], abort_sp, *lines[-2:]]) + "\n")
    first = analyse(log, _truth(log, 0.0)).text().splitlines()[0]
    assert "armed but never left the ground (highest power 30 %, below the" in first, first
    assert first.endswith("; aborted (Ctrl-C): on the ground, disarmed"), first


def test_report_command_prints_any_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _flight(tmp_path)
    _truth(log, 1.0)  # found beside the log, as `fly --sim` keeps it
    assert gs_main(["report", str(log)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("flight report: completed (exit 0): took off, max height 1.00 m")
    assert gs_main(["report", str(log), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["left_ground"] is True and d["armed"] is True and d["summary"].startswith("took off")


@pytest.mark.parametrize(
    ("label", "want"),
    [
        ("square", "square"),
        ("joystick", "joystick"),
        ("my table (v2)", "my_table_v2"),
        ("..", "flight"),
    ],
)
def test_logs_are_named_after_their_table_or_mode(tmp_path: Path, label: str, want: str) -> None:
    flog = FlightLog(tmp_path, label)
    again = FlightLog(tmp_path, label)  # the same second: -2
    flog.close()
    again.close()
    assert flog.path.name.endswith(f"-{want}.jsonl") and len(flog.path.name) == 16 + len(want) + 6
    if again.path.name[:15] == flog.path.name[:15]:  # the same second (almost always)
        assert again.path.name == flog.path.name.removesuffix(".jsonl") + "-2.jsonl"
    assert log_name(label, 0.0) == f"19700101-000000-{want}.jsonl"


def test_a_damaged_log_after_a_flight_is_one_line_not_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _flight(tmp_path)
    lines = log.read_text().splitlines()
    lines.insert(3, '{"t": 1.0, "utc": "x", "ty')  # a line torn mid-flight (disk full, then not)
    log.write_text("\n".join(lines) + "\n")
    print_flight_report(log, None, no_plot=True)  # returns: the flight's exit code stands
    out, err = capsys.readouterr()
    assert out == ""
    assert err.startswith(f"groundstation: no flight report: {log}:4: not JSON")
    assert len(err.splitlines()) == 1


def test_a_table_that_ends_in_the_air_says_so(tmp_path: Path) -> None:
    log = _flight(tmp_path)
    first = analyse(log, _truth(log, 2.0, end=1.5)).text().splitlines()[0]
    assert "took off, max height 2.00 m, still 1.50 m up when the log ended;" in first


def test_terminal_control_sequences_from_the_log_are_escaped(tmp_path: Path) -> None:
    events = (("abort", "Ctrl-C\x1b[8m hidden\x07\u202e"),)
    log = _flight(tmp_path, result="aborted", events=events)
    text = analyse(log, _truth(log, 0.8)).text()
    assert "\x1b" not in text and "\x07" not in text and "\u202e" not in text
    assert "Ctrl-C\\x1b[8m hidden\\x07\\u202e" in text
