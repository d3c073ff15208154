"""The one validating flight-log reader, and every command that reads logs through it.

Regression tests for the crashes found: ``"t": 10**400`` and deeply nested JSON gave
tracebacks, ``"t": 1e300`` made a replay wait forever, and ``plot`` drew an empty
picture titled "(?)" for anything (its own truth log, a CSV table, an empty file,
binary junk). Each now answers ``LOG:LINE: message`` with exit 2.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.cli import main as gs_main
from groundstation.dashboard.replay import replay_with_stats
from groundstation.flightlog import FlightLog
from groundstation.logreader import (
    MAX_DEPTH,
    LogInvalid,
    iter_log,
    parse_record,
    read_log,
)
from tests.fuzzing import fuzz_examples
from tests.groundstation.helpers import TABLES, run_module

START = '{"t":0.0,"utc":"2026-12-16T17:15:34.000Z","type":"start","mode":"table","table":"x.csv"}'
END = '{"t":2.0,"utc":"2026-12-16T17:15:36.000Z","type":"end","result":"completed","exit_code":0}'


def _log(tmp_path: Path, *lines: str, name: str = "f.jsonl", newline: bool = True) -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + ("\n" if newline else ""), encoding="utf-8")
    return p


def _bad(path: Path) -> str:
    with pytest.raises(LogInvalid) as exc:
        read_log(path)
    return str(exc.value)


def test_a_log_written_by_flightlog_reads_back(tmp_path: Path) -> None:
    flog = FlightLog(tmp_path, "square")
    flog.write("start", mode="table", table="square.csv", relay="127.0.0.1:1", sim=True)
    flog.write("setpoint", seq=1, power=0.5, angle_x=0, angle_y=1.5, angle_z=0, flags=1)
    flog.write("motors", m=[0.1, 0.2, 0.3, 0.4])
    flog.write("link", rtt_p50_ms=None, rtt_p95_ms=None, loss_pct=0.0, requests=0)
    flog.write("future_type", anything={"goes": [1, 2]})  # forward compatible
    flog.event("armed", "controller confirmed")
    flog.write("end", result="completed", exit_code=0)
    flog.close()
    recs = read_log(flog.path)
    assert [r["type"] for r in recs][:3] == ["start", "setpoint", "motors"]
    assert all(isinstance(r["t"], float) for r in recs)


@pytest.mark.parametrize(
    ("line", "needle"),
    [
        ('{"t": 1' + "0" * 400 + ', "utc": "x", "type": "event", "name": "a"}', "t: "),
        ('{"t": 1e300, "utc": "x", "type": "event", "name": "a"}', "t: input should be less"),
        ('{"t": 1e999, "utc": "x", "type": "event", "name": "a"}', "t: "),
        ('{"t": NaN, "utc": "x", "type": "event", "name": "a"}', "NaN is not valid JSON"),
        ('{"t": -1, "utc": "x", "type": "event", "name": "a"}', "t: "),
        ('{"t": true, "utc": "x", "type": "event", "name": "a"}', "t: "),
        ('{"t": "1", "utc": "x", "type": "event", "name": "a"}', "t: "),
        ("[" * 100_000 + "]" * 100_000, "longer than"),
        ("[" * 5000 + "]" * 5000, f"nested deeper than {MAX_DEPTH}"),
        ('{"t": 1, "utc": "x", "type": "e", "a": ' + "[" * 50 + "]" * 50 + "}", "nested"),
        ('{"t": 1, "utc": "x", "type": "setpoint", "power": 0.5}', "angle_x: missing"),
        ('{"t": 1, "utc": "x", "type": "motors", "m": [1, 2, "3", 4]}', "m.2: "),
        ('{"t": 1, "utc": "x", "type": "attitude", "angle_x": {}}', "angle_x: "),
        ('{"t": 1, "type": "event", "name": "a"}', "utc: missing"),
        ("[1, 2, 3]", "not a JSON object"),
        ("{not json", "not JSON"),
    ],
)
def test_bad_records_name_the_line(tmp_path: Path, line: str, needle: str) -> None:
    log = _log(tmp_path, START, line, END)
    msg = _bad(log)
    assert msg.startswith(f"{log}:2: "), msg
    assert needle in msg, msg
    assert "\n" not in msg


def test_not_flight_logs_are_refused(tmp_path: Path) -> None:
    truth = _log(tmp_path, '{"t": 0.0, "true_q": [1, 0, 0, 0], "est_q": [1, 0, 0, 0]}')
    truth = truth.rename(truth.with_name("20261216-171534-square-truth.jsonl"))
    assert _bad(truth) == (
        f"{truth}:1: type: missing: not a flight log (a simulator truth log, quad-sim "
        "--truth-log; its flight log is 20261216-171534-square.jsonl)"
    )
    csv = tmp_path / "square.csv"
    csv.write_bytes((TABLES / "square.csv").read_bytes())
    assert _bad(csv).startswith(f"{csv}:1: not JSON")
    assert _bad(csv).endswith("(a CSV file: a setpoint table is for groundstation check and fly)")
    empty = _log(tmp_path, name="empty.jsonl", newline=False)
    assert _bad(empty) == f"{empty}: empty: not a flight log"
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    assert _bad(junk) == f"{junk}:1: not UTF-8 text: not a flight log"
    headless = _log(tmp_path, END, name="headless.jsonl")
    assert "first record is 'end', not 'start'" in _bad(headless)
    assert _bad(tmp_path / "missing.jsonl").endswith(": no such log file")
    assert _bad(tmp_path).endswith(": not a file")


def test_a_torn_last_line_is_skipped_but_a_torn_middle_is_not(tmp_path: Path) -> None:
    torn = _log(tmp_path, START, END, '{"t": 3.0, "ut', newline=False)
    assert [r["type"] for r in read_log(torn)] == ["start", "end"]
    middle = _log(tmp_path, START, '{"t": 3.0, "ut', END, name="m.jsonl")
    assert _bad(middle).startswith(f"{middle}:2: not JSON")


def test_line_numbers_count_only_newlines(tmp_path: Path) -> None:
    # a \u2028 inside a string is not a line break (str.splitlines would say it is)
    ev = '{"t":1.0,"utc":"x","type":"event","name":"a\u2028b","detail":"c\\u2028d"}'
    log = _log(tmp_path, START, ev, '{"t": "late"}')
    assert _bad(log).startswith(f"{log}:3: ")


@pytest.mark.parametrize("command", ["plot", "report", "replay"])
@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"\x00\xff\xfe junk \x89",
        b"power,angle_x,angle_y,angle_z,duration\n40,0,0,0,1\n",
        b'{"t": 0.0, "true_q": [1, 0, 0, 0], "est_q": [1, 0, 0, 0]}\n',
        (START + "\n" + '{"t": 1' + "0" * 400 + ', "utc": "x", "type": "end"}\n').encode(),
        (START + "\n" + '{"t": 1e300, "utc": "x", "type": "end", "result": "x"}\n').encode(),
        (START + "\n" + "[" * 100_000 + "\n").encode(),
    ],
    ids=["empty", "binary", "csv", "truth", "t-10e400", "t-1e300", "nested"],
)
def test_commands_refuse_what_is_not_a_flight_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, content: bytes
) -> None:
    log = tmp_path / "x.jsonl"
    log.write_bytes(content)
    extra = ["--dashboard", "127.0.0.1:0", "--linger", "0"] if command == "replay" else []
    rc = gs_main([command, str(log), *extra])
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert err.startswith(f"{log}:"), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.png").exists()  # plot draws nothing


async def test_replay_of_1e300_is_refused_at_once(tmp_path: Path) -> None:
    log = _log(tmp_path, START, '{"t": 1e300, "utc": "x", "type": "event", "name": "a"}')

    class Sink:
        def publish(self, record: Any) -> None:
            raise AssertionError("nothing is published from an invalid log")

    async with asyncio.timeout(5):
        with pytest.raises(LogInvalid, match=":2: t: "):
            await replay_with_stats(log, Sink())


async def test_dashboard_module_replay_refuses_a_bad_log(tmp_path: Path) -> None:
    log = _log(tmp_path, START, '{"t": 1e300, "utc": "x", "type": "event", "name": "a"}')
    r = await run_module(
        "groundstation.dashboard", "replay", str(log), "--dashboard", "127.0.0.1:0", timeout_s=30
    )
    assert r.rc == 2, r.err
    want = f"error: {log}:2: t: input should be less than or equal to 604800"
    assert r.err.strip() == want
    assert "dashboard:" not in r.out


@settings(max_examples=fuzz_examples(20_000))
@given(st.text(max_size=300))
def test_fuzz_parse_record_text(line: str) -> None:
    try:
        rec = parse_record(line)
    except ValueError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert isinstance(rec["t"], float) and isinstance(rec["type"], str)


_json = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False)
    | st.text(max_size=10)
    | st.sampled_from([10**400, -(10**400), 1e300, "start", "setpoint", "event"]),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=8,
)
_records = st.fixed_dictionaries(
    {},
    optional={
        "t": _json,
        "utc": _json,
        "type": st.sampled_from(["start", "setpoint", "attitude", "motors", "link", "end", "x"]),
        "power": _json,
        "angle_x": _json,
        "m": _json,
        "flags": _json,
        "name": _json,
        "result": _json,
    },
)


@settings(max_examples=fuzz_examples(5_000))
@given(_records)
def test_fuzz_parse_record_structured(rec: dict[str, Any]) -> None:
    try:
        text = json.dumps(rec)
    except ValueError:
        return
    try:
        out = parse_record(text)
    except ValueError as exc:
        assert str(exc) and "\n" not in str(exc)
    else:
        assert 0.0 <= out["t"] <= 7 * 24 * 3600


@settings(max_examples=fuzz_examples(5_000))
@given(st.binary(max_size=400))
def test_fuzz_whole_files(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("fz") / "f.jsonl"
    path.write_bytes(START.encode() + b"\n" + data)
    try:
        for _, rec in iter_log(path):
            assert isinstance(rec, dict)
    except LogInvalid as exc:
        assert str(exc).startswith(f"{path}") and "\n" not in str(exc)
