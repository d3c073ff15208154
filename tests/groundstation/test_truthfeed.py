"""TruthFeed: the simulator's truth log, read as it grows, into ``truth`` records."""

from __future__ import annotations

import json
from pathlib import Path

from groundstation.flightlog import FlightLog
from groundstation.truthfeed import TruthFeed


def line(t: float, z: float, vz: float) -> str:
    return json.dumps({"t": t, "pos": [0.0, 0.0, z], "vel": [0.0, 0.0, vz]}) + "\n"


def truth_records(flog: FlightLog) -> list[dict[str, object]]:
    flog.sync()
    recs = [json.loads(x) for x in flog.path.read_text().splitlines()]
    return [r for r in recs if r["type"] == "truth"]


def test_newest_complete_line_becomes_a_truth_record(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    flog = FlightLog(tmp_path / "logs", "table")
    feed = TruthFeed(truth, flog)
    assert feed.poll() and feed.records == 0  # no file yet: nothing, no error
    truth.write_text(line(1.0, 0.5, 1.0) + line(1.02, 0.52, 1.0) + '{"t": 1.04, "pos"')
    assert feed.poll()
    with truth.open("a") as f:
        f.write(': [0, 0, 0.54], "vel": [0, 0, 0.9]}\n')  # the partial line completed
        f.write("not json\n")
    feed.poll()
    feed.poll()  # nothing new: nothing written
    recs = truth_records(flog)
    flog.close()
    assert [(r["height"], r["vz"], r["sim_t"]) for r in recs] == [
        (0.52, 1.0, 1.02),
        (0.54, 0.9, 1.04),  # the newest valid line of that poll
    ]
