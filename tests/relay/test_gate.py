"""The relay's handshake rules as pure state (relay.sessions), in virtual time."""

from __future__ import annotations

import itertools

from relay.sessions import (
    CHALLENGE_TTL_S,
    MAX_OUTSTANDING,
    MAX_PER_SECOND,
    Challenges,
    Gate,
)

KEY = bytes(range(32))


def _gate(link_timeout_s: float = 0.5) -> Gate:
    n = itertools.count(1)
    return Gate(KEY, link_timeout_s, 1.0, clock_us=lambda: 0, nonce=lambda: next(n).to_bytes(16))


def test_challenge_is_single_use_and_bound_to_its_hello() -> None:
    c = Challenges()
    ng = bytes(16)
    nr = c.issue(ng, 0.0)
    assert nr is not None
    assert not c.consume(b"\x01" * 16, nr, 0.1)  # another nonce_g
    assert c.consume(ng, nr, 0.1)
    assert not c.consume(ng, nr, 0.2)  # used


def test_challenge_expires_after_2_s() -> None:
    c = Challenges()
    nr = c.issue(bytes(16), 10.0)
    assert nr is not None
    assert not c.consume(bytes(16), nr, 10.0 + CHALLENGE_TTL_S)
    nr = c.issue(bytes(16), 20.0)
    assert nr is not None and c.consume(bytes(16), nr, 20.0 + CHALLENGE_TTL_S - 0.01)


def test_at_most_8_outstanding_the_oldest_goes() -> None:
    c = Challenges()
    issued = [c.issue(bytes([i]) * 16, 0.01 * i) for i in range(MAX_OUTSTANDING + 1)]
    assert all(nr is not None for nr in issued)
    assert len(c) == MAX_OUTSTANDING and c.evicted == 1
    first = issued[0]
    last = issued[-1]
    assert first is not None and last is not None
    assert not c.consume(bytes([0]) * 16, first, 0.2)
    assert c.consume(bytes([MAX_OUTSTANDING]) * 16, last, 0.2)


def test_at_most_20_issued_per_second() -> None:
    c = Challenges()
    got = [c.issue(bytes(16), 5.0 + 0.001 * i) for i in range(30)]
    assert sum(nr is not None for nr in got) == MAX_PER_SECOND
    assert c.issue(bytes(16), 5.9) is None
    assert c.issue(bytes(16), 6.0) is not None  # the first ones left the window


def test_one_session_busy_until_silent_for_link_timeout() -> None:
    g = _gate(0.5)
    nr = g.hello(b"a" * 16, 0.0)
    assert nr is not None
    assert g.join(b"a" * 16, nr, ("a", 1), 0.0) is True
    first = g.current
    assert first is not None and first.number == 1
    g.heard(("a", 2), 1.0)  # its address moves with it (NAT rebinding)
    assert first.addr == ("a", 2)
    nr = g.hello(b"b" * 16, 1.2)
    assert nr is not None
    assert g.join(b"b" * 16, nr, ("b", 1), 1.2) is False  # BUSY
    assert g.current is first
    assert g.join(b"b" * 16, nr, ("b", 1), 1.6) is None  # that challenge was consumed
    nr = g.hello(b"b" * 16, 1.6)
    assert nr is not None
    assert g.join(b"b" * 16, nr, ("b", 1), 1.6) is True  # silent for 0.6 s: taken over
    assert g.current is not None and g.current.number == 2 and g.current.addr == ("b", 1)
    assert g.current.session.key != first.session.key
