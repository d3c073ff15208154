"""Tables played on the relay (PROTOCOL.md 8), pure, in virtual time: the row codec, the
upload (duplicated, reordered, cut, wrong hash), the player's exact schedule and its end,
supervision through the watchdog (a short silence: the table goes on; the whole hold:
FAILSAFE)."""

from __future__ import annotations

import pytest

from relay.player import END_DISARMS, Player, Upload, UploadError
from relay.watchdog import Watchdog, WatchdogConfig
from shared.ids import PlayerState, RelayState, SetpointFlag
from shared.messages import Setpoint, decode
from shared.onboard_table import (
    TableBytesError,
    TableRow,
    decode_rows,
    encode_rows,
    setpoint_row,
    table_digest,
)
from tests.relay.test_watchdog import state

ARM = int(SetpointFlag.ARM)
ROWS = (
    setpoint_row(0.3, Setpoint(0.5, 0.0, 0.0, 10.0, ARM)),
    setpoint_row(0.2, Setpoint(0.6, 5.0, 0.0, 10.0, ARM)),
)
DATA = encode_rows(ROWS)


def test_rows_round_trip_and_what_is_refused() -> None:
    assert decode_rows(DATA) == ROWS
    bad = [
        b"",
        DATA[:-1],
        encode_rows([TableRow(0, 0x10, ROWS[0].args)]),
        encode_rows([TableRow(100, 0x01, b"")]),
        encode_rows([setpoint_row(1.0, Setpoint(0.5, flags=0))]),
        encode_rows([setpoint_row(1.0, Setpoint(0.5, flags=ARM | int(SetpointFlag.FAILSAFE)))]),
        encode_rows([TableRow(100, 0x10, ROWS[0].args[:-1] + b"\x09")]),
    ]
    for data in bad:
        with pytest.raises(TableBytesError):
            decode_rows(data)


def test_upload_keeps_only_what_continues_and_checks_the_hash() -> None:
    up = Upload(len(DATA), table_digest(DATA))
    assert up.chunk(0, DATA[:10]) == 10
    assert up.chunk(0, DATA[:10]) == 10  # duplicated
    assert up.chunk(20, DATA[20:]) == 10  # ahead of what arrived
    assert up.chunk(10, DATA[10:]) == len(DATA) and up.complete and up.ignored == 2
    assert up.rows(table_digest(DATA)) == ROWS
    with pytest.raises(UploadError, match="hash mismatch"):
        up.rows(bytes(32))
    wrong = Upload(len(DATA), table_digest(DATA))
    wrong.chunk(0, DATA[:-1] + b"\x00")  # the ground station's bytes were not the hashed ones
    with pytest.raises(UploadError, match="hash mismatch"):
        wrong.rows(table_digest(DATA))
    with pytest.raises(UploadError, match="incomplete"):
        Upload(len(DATA), table_digest(DATA)).rows(table_digest(DATA))


def test_player_writes_each_row_on_its_exact_grid_then_disarms() -> None:
    p = Player(ROWS, 100.0)
    out = []
    t = 100.0
    while p.active:
        frame = p.poll(t)
        if frame is not None:
            out.append((round(t - 100.0, 3), p.row, decode(frame)))
        t = round(t + 0.01, 6)
    armed = [(at, row) for at, row, sp in out if isinstance(sp, Setpoint) and sp.armed]
    assert armed == [(0.0, 0), (0.1, 0), (0.2, 0), (0.3, 1), (0.4, 1)]
    assert [sp for _, _, sp in out[len(armed) :]] == [Setpoint(0.0)] * END_DISARMS
    assert p.state == PlayerState.DONE and p.deadline() == float("inf")


def test_a_late_poll_skips_ticks_and_never_bursts() -> None:
    p = Player(ROWS, 0.0)
    assert p.poll(0.0) is not None
    assert p.poll(0.35) is not None and p.row == 1  # tick 3, not ticks 1, 2, 3
    assert p.poll(0.36) is None and p.deadline() == pytest.approx(0.4)


def _playing_watchdog() -> Watchdog:
    wd = Watchdog(WatchdogConfig(hold_timeout_s=1.0), 0.0)
    wd.set_two_stage(True, 0.0)
    wd.setpoint(Setpoint(0.0, flags=ARM), 0.0)
    wd.start_playback(0.1)
    wd.played(Setpoint(0.5, 0.0, 0.0, 10.0, ARM))
    return wd


def test_supervision_silence_is_a_hold_then_the_table_goes_on() -> None:
    wd = _playing_watchdog()
    assert wd.poll(0.6) is None and state(wd) == RelayState.HOLD  # no hold setpoint
    assert wd.poll(0.7) is None and state(wd) == RelayState.HOLD  # the table writes
    wd.heartbeat(1.0)
    assert state(wd) == RelayState.LINKED and wd.hold_s(2.0) == pytest.approx(0.4)


def test_supervision_lost_for_the_whole_hold_is_failsafe() -> None:
    wd = _playing_watchdog()
    wd.poll(0.6)
    sp = wd.poll(1.6)
    assert state(wd) == RelayState.FAILSAFE and sp is not None and sp.failsafe
    assert sp.power == pytest.approx(0.5)  # the table's power, the controller lands itself
