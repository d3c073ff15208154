"""The authenticated envelope, sessions (key, counters, freshness) and key files."""

from __future__ import annotations

import hmac
import os
import stat
from hashlib import sha256
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared.envelope import (
    ENVELOPE_OVERHEAD_BYTES,
    HANDSHAKE_COUNTER,
    Direction,
    Freshness,
    KeyFileError,
    Session,
    SessionCounter,
    datagram_counter,
    open_datagram,
    read_key_file,
    seal,
    seal_handshake,
    session_key,
    write_key_file,
)
from shared.frame import FrameError, RejectKind
from tests.fuzzing import fuzz_examples

KEY = bytes(range(32))
FRAME = m.encode(m.Setpoint(0.4, 0.0, 5.0, 0.0, 1), 42)
NG = bytes(range(16))
NR = bytes(range(16, 32))
S = session_key(KEY, NG, NR)


class Clock:
    """A virtual microsecond clock."""

    def __init__(self, us: int = 5_000_000) -> None:
        self.us = us

    def __call__(self) -> int:
        return self.us


def _pair(clock: Clock, max_age_s: float = 1.0) -> tuple[Session, Session]:
    """(ground station, relay) sides of one session, derived at the same instant."""
    gs = Session(KEY, NG, NR, Direction.DOWNLINK, max_age_s=max_age_s, clock_us=clock)
    relay = Session(KEY, NG, NR, Direction.UPLINK, max_age_s=max_age_s, clock_us=clock)
    return gs, relay


def test_session_key_is_the_spec_formula() -> None:
    want = hmac.new(KEY, b"quadlink-session-v2" + NG + NR, sha256).digest()
    assert session_key(KEY, NG, NR) == want
    assert session_key(KEY, NR, NG) != want  # order matters
    with pytest.raises(ValueError):
        session_key(KEY, NG[:15], NR)


def test_a_session_accepts_each_datagram_once() -> None:
    clock = Clock()
    gs, relay = _pair(clock)
    dg = gs.seal(FRAME)
    assert datagram_counter(dg) == 1  # the first counter of a session, never 0
    assert relay.receive(dg) == FRAME
    assert relay.receive(dg) is None
    assert relay.rejects == {RejectKind.REPLAY: 1}


@pytest.mark.parametrize(
    ("datagram", "kind"),
    [
        (seal(bytes(32), Direction.UPLINK, FRAME, 5), RejectKind.BAD_TAG),  # wrong key
        (seal(KEY, Direction.UPLINK, FRAME, 5), RejectKind.BAD_TAG),  # K, not S
        (seal(session_key(KEY, NG, NR), Direction.DOWNLINK, FRAME, 5), RejectKind.BAD_TAG),
        (seal(session_key(KEY, NG, NR), Direction.UPLINK, FRAME, 5)[:-1], RejectKind.BAD_LENGTH),
        (FRAME, RejectKind.BAD_SIZE),  # bare frame
        (b"\x00" * 60, RejectKind.BAD_MAGIC),
        (b"x" * 2000, RejectKind.BAD_SIZE),
    ],
)
def test_refusals(datagram: bytes, kind: RejectKind) -> None:
    _, relay = _pair(Clock())
    assert relay.receive(datagram) is None
    assert relay.rejects == {kind: 1}


def test_another_sessions_datagrams_never_verify() -> None:
    """A recording of an earlier session is worthless in a later one, both ways."""
    clock = Clock()
    old_gs, old_relay = _pair(clock)
    recorded_up = [old_gs.seal(FRAME) for _ in range(5)]
    recorded_down = [old_relay.seal(FRAME) for _ in range(5)]
    new_gs = Session(KEY, NG, bytes(16), Direction.DOWNLINK, clock_us=clock)
    new_relay = Session(KEY, NG, bytes(16), Direction.UPLINK, clock_us=clock)
    assert all(new_relay.receive(d) is None for d in recorded_up)
    assert all(new_gs.receive(d) is None for d in recorded_down)
    assert new_relay.rejects == new_gs.rejects == {RejectKind.BAD_TAG: 5}


def test_every_tampered_byte_is_refused() -> None:
    dg = seal(KEY, Direction.UPLINK, FRAME, 77)
    for i in range(len(dg)):
        bad = bytearray(dg)
        bad[i] ^= 0x01
        with pytest.raises(FrameError):
            open_datagram(KEY, Direction.UPLINK, bytes(bad))


def test_handshake_datagrams_use_k_and_counter_0() -> None:
    dg = seal_handshake(KEY, Direction.UPLINK, m.encode(m.Hello(NG)))
    assert datagram_counter(dg) == HANDSHAKE_COUNTER
    assert open_datagram(KEY, Direction.UPLINK, dg) == (m.encode(m.Hello(NG)), 0)
    assert datagram_counter(b"short") is None


def test_session_counter_is_microseconds_since_derivation_and_rises() -> None:
    clock = Clock(10_000_000)
    c = SessionCounter(clock)
    assert c.next() == 1  # derived just now: previous (0) + 1
    assert c.next() == 2
    clock.us += 500
    assert c.next() == 500
    clock.us -= 400  # a clock can stall; the counter never repeats
    assert c.next() == 501
    clock.us += 1_000_000
    assert c.next() == 1_000_100


def test_freshness_replay_and_stale() -> None:
    clock = Clock()
    f = Freshness(1.0, clock)
    assert f.check(0) == RejectKind.REPLAY  # the handshake's counter is never a session's
    f.accept(1_000)  # d = -1000 (the sender's clock started a little earlier)
    assert f.d_min == -1_000
    assert f.check(1_000) == RejectKind.REPLAY
    assert f.check(999) == RejectKind.REPLAY
    clock.us += 3_000_000
    # sent 1 s + 1 µs before the freshest rate allows: stale
    assert f.check(3_000_000 + 1_000 - 1_000_001) == RejectKind.STALE
    assert f.check(3_000_000 + 1_000 - 1_000_000) is None  # exactly max_age: kept
    f.accept(3_000_000)  # d = 0: d_min stays -1000
    assert f.d_min == -1_000


def test_d_min_is_over_the_last_100_accepted() -> None:
    clock = Clock()
    f = Freshness(1.0, clock, window=100)
    f.accept(10_000)  # d = -10 ms: a very fast first datagram
    for k in range(1, 100):
        clock.us += 10_000
        f.accept(10_000 * k + 5_000)  # d = -5 ms + ... each 5 ms later than the first
    assert f.d_min == -10_000
    clock.us += 10_000
    f.accept(10_000 * 100 + 5_000)  # the 101st: the first falls out of the window
    assert f.d_min == -5_000


def test_held_back_setpoint_is_stale_but_network_jitter_is_not() -> None:
    clock = Clock()
    gs, relay = _pair(clock, max_age_s=1.0)
    held = gs.seal(FRAME)  # captured and withheld by an attacker
    for _ in range(20):  # 10 Hz flight, 0..30 ms of jitter
        clock.us += 100_000
        dg = gs.seal(FRAME)
        clock.us += 30_000 * (_ % 2)
        assert relay.receive(dg) == FRAME
    clock.us += 100_000
    assert relay.receive(held) is None  # older counter: replay
    later = gs.seal(FRAME)
    clock.us += 1_200_000  # held back 1.2 s
    assert relay.receive(later) is None
    assert relay.rejects == {RejectKind.REPLAY: 1, RejectKind.STALE: 1}


def test_far_future_counter_of_another_session_locks_nobody_out() -> None:
    clock = Clock()
    gs, relay = _pair(clock)
    other = Session(KEY, bytes(16), NR, Direction.DOWNLINK, clock_us=clock)
    future = seal(other.key, Direction.UPLINK, FRAME, 3_600_000_000)  # an hour ahead
    assert relay.receive(future) is None
    assert relay.rejects == {RejectKind.BAD_TAG: 1}
    clock.us += 100_000
    assert relay.receive(gs.seal(FRAME)) == FRAME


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
            lambda c, cut, flip: _mutate(seal(S, Direction.UPLINK, FRAME, c), cut, flip),
            st.integers(0, 2**64 - 1),
            st.integers(0, 60),
            st.integers(0, 8 * 60),
        ),
    )
)
def test_envelope_fuzz_never_raises_and_never_accepts_forgeries(data: bytes) -> None:
    _, relay = _pair(Clock())
    out = relay.receive(data)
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
