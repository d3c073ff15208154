"""The progress line tells the truth about a table flight: armed? on the ground? airborne?"""

from __future__ import annotations

import io
import re
from types import SimpleNamespace
from typing import Any

from groundstation.flight import DISARM, Phase
from groundstation.linkstats import LinkSnapshot
from groundstation.progress import Progress
from groundstation.table_pilot import TablePilot
from groundstation.tables import parse_table


def _table_session(**state: Any) -> tuple[TablePilot, Any]:
    table, errors = parse_table("power,angle_x,angle_y,angle_z,duration\n40,0,0,0,2\n")
    assert table is not None and not errors
    pilot = TablePilot(table)
    snap = LinkSnapshot(rtt_p50_ms=2.0, rtt_p95_ms=3.0, loss_pct=0.0, requests=1, responses=1,
                        timeouts=0, longest_gap_s=0.4)  # fmt: skip
    client = SimpleNamespace(
        status=None, link_up=False, stats=SimpleNamespace(snapshot=lambda: snap)
    )
    session = SimpleNamespace(
        pilot=pilot, t=0.0, phase=Phase.FLYING, client=client, controller_armed=False,
        airborne=None, last_sp=None, vertical=None, hover=None,
    )  # fmt: skip
    for k, v in state.items():
        setattr(session, k, v)
    return pilot, session


def test_the_table_word_is_the_controllers_truth_not_flying() -> None:
    pilot, session = _table_session()
    assert pilot.status_word(session) == "not armed yet"
    session.controller_armed = True
    assert pilot.status_word(session) == "armed"  # no land detector reported (Betaflight)
    session.airborne = False
    assert pilot.status_word(session) == "on the ground"
    session.airborne = True
    assert pilot.status_word(session) == "airborne"


def test_the_plain_progress_line_writes_a_line_on_every_change_of_word() -> None:
    out = io.StringIO()
    progress = Progress(out, tty=False)
    _, session = _table_session()
    progress.update(session)
    session.controller_armed, session.airborne = True, False
    progress.update(session)
    progress.update(session)  # nothing changed: no line
    session.airborne = True
    progress.update(session)
    session.phase = Phase.DISARM
    progress.update(session)
    lines = out.getvalue().splitlines()  # "t=   0.0 s  arming  not armed yet  relay ..."
    words = [re.split(r"\s{2,}", line)[3] for line in lines]
    assert words == ["not armed yet", "on the ground", "airborne", "disarm"]


def test_the_terminal_line_counts_down_a_table_but_not_a_manual_flight() -> None:
    _, session = _table_session(controller_armed=True, airborne=False, last_sp=DISARM)
    out = io.StringIO()
    Progress(out, tty=True).update(session)
    assert out.getvalue().startswith(
        "\r[------------------------] arming on the ground   3.0 s left"
    )
    session.pilot = SimpleNamespace(status_word=lambda s: "waiting for a device")
    out = io.StringIO()
    Progress(out, tty=True).update(session)
    assert out.getvalue().startswith(
        "\rmanual waiting for a device  h - vz - hover -  P   0% X  +0.0"
    ), out.getvalue()


def test_a_manual_flight_shows_height_vz_hover_and_the_links_quality() -> None:
    _, session = _table_session(controller_armed=True, airborne=True, last_sp=DISARM)
    session.pilot = SimpleNamespace(status_word=lambda s: "airborne")
    session.vertical, session.hover = (4.83, 0.21), 0.5
    out = io.StringIO()
    progress = Progress(out, tty=True)
    progress.update(session)
    line = out.getvalue()
    assert "h   4.8 m vz +0.2 m/s hover 50%" in line, line
    assert "rtt 2/3 ms loss 0% gap 0.4 s" in line, line
    progress.truth = lambda: (5.0, -0.1)
    progress.say("joystick: arming")  # a message clears the drawn line first
    progress.update(session)
    text = out.getvalue()
    assert "\r\x1b[Kjoystick: arming\n" in text
    assert "h   5.0 m vz -0.1 m/s (truth)" in text.rsplit("\n", 1)[1]


def test_a_link_hold_is_shown_plainly() -> None:
    from groundstation.progress import link_text
    from shared.ids import RelayState
    from shared.messages import RelayStatus, StatusV3

    _, session = _table_session()
    session.client.link_up = True
    session.client.status = RelayStatus(RelayState.HOLD, True, hold=StatusV3(1, 700, 3000))
    assert "relay HOLD 0.7 s (link hold: level, height held)" in link_text(session)
