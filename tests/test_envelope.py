"""The authenticated envelope, the replay guard and key files."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared.envelope import (
    ENVELOPE_OVERHEAD_BYTES,
    CounterSource,
    Direction,
    KeyFileError,
    Receiver,
    ReplayGuard,
    Sender,
    open_datagram,
    read_key_file,
    seal,
    write_key_file,
)
from shared.frame import FrameError, RejectKind
from tests.fuzzing import fuzz_examples

KEY = bytes(range(32))
FRAME = m.encode(m.Setpoint(0.4, 0.0, 5.0, 0.0, 1), 42)


def _receiver(guard: ReplayGuard | None = None) -> Receiver:
    return Receiver(KEY, Direction.UPLINK, guard or ReplayGuard())


def test_accepts_a_good_datagram_once() -> None:
    rx = _receiver()
    dg = seal(KEY, Direction.UPLINK, FRAME, 1000)
    assert rx.open(dg) == FRAME
    assert rx.open(dg) is None
    assert rx.rejects[RejectKind.REPLAY] == 1


@pytest.mark.parametrize(
    ("datagram", "kind"),
    [
        (seal(bytes(32), Direction.UPLINK, FRAME, 5), RejectKind.BAD_TAG),  # wrong key
        (seal(KEY, Direction.DOWNLINK, FRAME, 5), RejectKind.BAD_TAG),  # reflected
        (seal(KEY, Direction.UPLINK, FRAME, 5)[:-1], RejectKind.BAD_LENGTH),  # truncated
        (FRAME, RejectKind.BAD_SIZE),  # bare frame
        (b"\x00" * 60, RejectKind.BAD_MAGIC),
        (b"x" * 2000, RejectKind.BAD_SIZE),
    ],
)
def test_refusals(datagram: bytes, kind: RejectKind) -> None:
    rx = _receiver()
    assert rx.open(datagram) is None
    assert rx.rejects == {kind: 1}


def test_every_tampered_byte_is_refused() -> None:
    dg = seal(KEY, Direction.UPLINK, FRAME, 77)
    for i in range(len(dg)):
        bad = bytearray(dg)
        bad[i] ^= 0x01
        with pytest.raises(FrameError):
            open_datagram(KEY, Direction.UPLINK, bytes(bad))


def test_older_and_equal_counters_are_refused() -> None:
    rx = _receiver()
    assert rx.open(seal(KEY, Direction.UPLINK, FRAME, 500)) == FRAME
    assert rx.open(seal(KEY, Direction.UPLINK, FRAME, 499)) is None
    assert rx.open(seal(KEY, Direction.UPLINK, FRAME, 500)) is None
    assert rx.open(seal(KEY, Direction.UPLINK, FRAME, 501)) == FRAME
    assert rx.rejects[RejectKind.REPLAY] == 2
    assert rx.accepted == 2


def test_counter_source_rises_with_the_clock_and_never_repeats() -> None:
    now = [1_000]
    src = CounterSource(lambda: now[0])
    assert src.next() == 1_000
    assert src.next() == 1_001  # clock did not move
    now[0] = 500  # clock stepped back
    assert src.next() == 1_002
    now[0] = 5_000
    assert src.next() == 5_000


def test_sender_and_receiver_pair() -> None:
    tx = Sender(KEY, Direction.DOWNLINK, CounterSource())
    rx = Receiver(KEY, Direction.DOWNLINK, ReplayGuard())
    for _ in range(100):
        assert rx.open(tx.seal(FRAME)) == FRAME


def test_high_water_mark_survives_restart(tmp_path: Path) -> None:
    path = tmp_path / "replay.hwm"
    first = _receiver(ReplayGuard(path))
    captured = [seal(KEY, Direction.UPLINK, FRAME, c) for c in (10, 20, 30)]
    for dg in captured:
        assert first.open(dg) == FRAME
    assert first.guard.dirty
    first.guard.persist()
    assert not first.guard.dirty
    assert path.read_text() == "30\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    # "Restart": a new receiver from the same file refuses every captured datagram.
    second = _receiver(ReplayGuard(path))
    assert second.guard.high_water == 30
    assert all(second.open(dg) is None for dg in captured)
    assert second.open(seal(KEY, Direction.UPLINK, FRAME, 31)) == FRAME


def test_corrupt_high_water_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "replay.hwm"
    path.write_text("not a number\n")
    with pytest.raises(ValueError, match=r"replay\.hwm"):
        ReplayGuard(path)


def test_key_file_round_trip_and_mode(tmp_path: Path) -> None:
    path = tmp_path / "link.key"
    old = os.umask(0)
    try:
        key = write_key_file(path)
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text() == key.hex() + "\n"
    assert read_key_file(path) == key


def test_key_file_refuses_overwrite_without_force(tmp_path: Path) -> None:
    path = tmp_path / "link.key"
    first = write_key_file(path)
    with pytest.raises(KeyFileError, match="already exists"):
        write_key_file(path)
    assert read_key_file(path) == first
    second = write_key_file(path, force=True)
    assert read_key_file(path) == second != first


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644])
def test_key_file_readable_by_others_is_refused(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "link.key"
    write_key_file(path)
    path.chmod(mode)
    with pytest.raises(KeyFileError, match="chmod 600"):
        read_key_file(path)


@pytest.mark.parametrize(
    ("content", "match"),
    [("abc\n", "64 hex"), ("zz" * 32 + "\n", "not a hex digit"), ("", "64 hex")],
)
def test_bad_key_files(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "link.key"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match=match):
        read_key_file(path)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(KeyFileError, match="not found"):
        read_key_file(tmp_path / "nope.key")


@settings(max_examples=fuzz_examples(10_000))
@given(
    data=st.one_of(
        st.binary(max_size=600),
        st.builds(
            lambda c, cut, flip: _mutate(seal(KEY, Direction.UPLINK, FRAME, c), cut, flip),
            st.integers(0, 2**64 - 1),
            st.integers(0, 60),
            st.integers(0, 8 * 60),
        ),
    )
)
def test_envelope_fuzz_never_raises_and_never_accepts_forgeries(data: bytes) -> None:
    rx = _receiver()
    out = rx.open(data)
    if out is not None:
        # Only an untouched sealed datagram can pass.
        assert out == FRAME
        assert data[: len(FRAME)] == FRAME
        assert len(data) == len(FRAME) + ENVELOPE_OVERHEAD_BYTES


def _mutate(dg: bytes, cut: int, flip: int) -> bytes:
    b = bytearray(dg[: len(dg) - cut] if cut else dg)
    if flip < 8 * len(b) and flip % 3 == 0:
        b[flip // 8] ^= 1 << (flip % 8)
    return bytes(b)
