"""What the pilot is told: holds and link figures in the report, Betaflight's estimator line,
the truth's height lined up in time with the rest of the plot."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from groundstation.plot import _aligner, truth_height
from groundstation.report import analyse


def _write(path: Path, records: list[dict[str, Any]]) -> Path:
    lines = [json.dumps({"utc": "2026-12-22T00:00:00.000Z", **r}) for r in records]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


START = {"t": 0.0, "type": "start", "mode": "table", "table": "t.csv", "sim": True}
ARMED = {"t": 0.5, "type": "event", "name": "armed"}
ARMED["detail"] = "controller confirmed (ARMED at 1000 ms)"


def _status(t: float, state: str) -> dict[str, Any]:
    return {"t": t, "type": "relay_status", "state": state, "serial_up": True}


def test_the_report_counts_link_holds_and_gives_whole_flight_rtt(tmp_path: Path) -> None:
    link = {
        "t": 20.0, "type": "link", "rtt_p50_ms": 60.0, "rtt_p95_ms": 200.0, "loss_pct": 1.5,
        "requests": 600, "responses": 591, "timeouts": 9, "longest_gap_s": 0.4,
        "all_rtt_p50_ms": 58.0, "all_rtt_p95_ms": 230.0, "all_rtt_p99_ms": 480.0,
        "all_rtt_max_ms": 910.0, "all_longest_gap_s": 1.4, "long_silences": 3,
    }  # fmt: skip
    states = [(1.0, "LINKED"), (5.0, "HOLD"), (5.5, "HOLD"), (5.7, "LINKED"), (9.0, "HOLD")]
    states += [(9.5, "LINKED"), (12.0, "HOLD"), (15.0, "FAILSAFE")]
    recs = [START, ARMED, *(_status(t, s) for t, s in states), link]
    recs.append({"t": 21.0, "type": "end", "result": "aborted", "exit_code": 1})
    rep = analyse(_write(tmp_path / "f.jsonl", recs))
    text = rep.text()
    assert "rtt p50 58.00 ms p95 230.00 ms p99 480.00 ms max 910.00 ms" in text, text
    assert "link silences: longest 1.40 s, 3 of 0.5 s or more" in text
    assert "link holds: 3, longest 3.0 s, total 4.2 s; resumed 2, landed 1" in text
    holds = rep.as_dict()["link_holds"]
    assert holds["count"] == 3 and holds["holds"][0] == {
        "t": 5.0,
        "duration_s": 0.7,
        "ended": "LINKED",
    }


def test_a_v2_flight_has_no_holds_and_an_old_log_still_reports(tmp_path: Path) -> None:
    link = {"t": 3.0, "type": "link", "rtt_p50_ms": 12.5, "rtt_p95_ms": 40.0, "loss_pct": 1.0}
    recs = [
        START,
        ARMED,
        _status(1.0, "LINKED"),
        link,
        {"t": 4.0, "type": "end", "result": "completed"},
    ]
    text = analyse(_write(tmp_path / "f.jsonl", recs)).text()
    assert "link: rtt p50 12.50 ms p95 40.00 ms, loss 1.0%" in text and "link holds: none" in text


def test_the_betaflight_report_explains_the_estimator_line(tmp_path: Path) -> None:
    log = _write(
        tmp_path / "f.jsonl", [START, ARMED, {"t": 9.0, "type": "end", "result": "completed"}]
    )
    q = [1.0, 0.0, 0.0, 0.0]
    truth = tmp_path / "f-truth.jsonl"
    rows = [
        {"t": k * 0.02, "true_q": q, "est_q": q, "pos": [0, 0, 0.1 * k], "vel": [0, 0, 0]}
        | {"fc": "betaflight"}
        for k in range(20)
    ]
    truth.write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    rep = analyse(log, truth)
    text = rep.text()
    assert "estimator error: not measured: Betaflight SITL" in text and "0.00°  max" not in text
    assert rep.as_dict()["estimator_error_mean_deg"] is None


def test_the_truth_height_is_lined_up_on_the_logs_truth_records(tmp_path: Path) -> None:
    # Betaflight: the ARMED entry counts the relay's clock (here 1.4 s off the simulator's);
    # the truth records the ground station read say where the simulator's clock is.
    armed = {**ARMED, "detail": "controller confirmed (ARMED at 2400 ms)"}  # relay: 2.4 s
    reads = [{"t": 1.0 + 0.2 * k, "type": "truth", "height": 0.0, "vz": 0.0,
              "sim_t": 11.0 + 0.2 * k - (0.05 if k % 2 else 0.15)} for k in range(40)]  # fmt: skip
    log = _write(tmp_path / "f.jsonl", [START, armed, *reads])
    align = _aligner([START, armed, *reads])
    assert align is not None
    assert align(13.0) == pytest.approx(3.05, abs=1e-6)  # the least-delayed read wins
    truth = tmp_path / "f-truth.jsonl"
    truth.write_text(json.dumps({"t": 13.0, "pos": [0, 0, 1.0], "vel": [0, 0, 0]}) + "\n")
    got = truth_height(log, [START, armed, *reads])
    assert got is not None and got[0] == [pytest.approx(3.05)]
    # without truth records (an older log): the ARMED time, as before
    old = _aligner([START, armed])
    assert old is not None and old(13.0) == pytest.approx(13.0 - (2.4 - 0.5))
