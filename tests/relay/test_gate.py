"""The relay's handshake rules as pure state (relay.sessions), in virtual time."""

from __future__ import annotations

import itertools

from relay.sessions import (
    ADDR_RATE_PER_S,
    CHALLENGE_TTL_S,
    MAX_OUTSTANDING,
    MAX_OUTSTANDING_PER_ADDR,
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


def test_a_replayed_hello_gets_the_same_challenge_and_costs_no_slot() -> None:
    c = Challenges()
    ng = b"g" * 16
    first = c.issue(ng, 0.0, ("gs", 1))
    assert first is not None
    for k in range(64):  # the recording, from 64 other ports
        assert c.issue(ng, 0.01 + k * 0.001, ("attacker", k)) == first
    assert len(c) == 1 and c.repeated == 64 and c.evicted == 0
    other = c.issue(b"h" * 16, 0.2, ("gs2", 1))  # a new ground station still gets one
    assert other is not None and other != first
    assert c.consume(ng, first, 0.3)
    again = c.issue(ng, 0.4, ("attacker", 0))  # consumed: a replay after it is a new one
    assert again is not None and again != first


def test_budgets_are_per_source_address() -> None:
    c = Challenges()
    flood = [c.issue(bytes([i % 256]) * 16, 5.0 + 0.001 * i, ("x", 1)) for i in range(30)]
    assert sum(nr is not None for nr in flood) == ADDR_RATE_PER_S
    assert not c.can_issue(("x", 1), 5.5)
    assert c.can_issue(("y", 1), 5.5)  # another address has its own budget
    assert c.issue(b"y" * 16, 5.5, ("y", 1)) is not None
    assert c.issue(b"z" * 16, 6.1, ("x", 1)) is not None  # the first ones left the window


def test_an_address_holds_two_challenges_and_a_flood_evicts_its_own_first() -> None:
    c = Challenges()
    gs = c.issue(b"g" * 16, 0.0, ("gs", 1))
    assert gs is not None
    mine = [c.issue(bytes([i]) * 16, 0.01 * i, ("a", 1)) for i in range(1, 5)]
    assert len(c) == 1 + MAX_OUTSTANDING_PER_ADDR and c.evicted == 2
    assert mine[0] is not None and not c.consume(bytes([1]) * 16, mine[0], 0.1)
    # Many addresses, 20 a second each: the table is full, the heaviest lose theirs.
    t = 0.1
    for k in range(3 * MAX_OUTSTANDING):
        for j in range(5):
            t += 0.0001
            c.issue(bytes([k, j]) * 8, t, ("flood", k))
    assert len(c) == MAX_OUTSTANDING
    assert c.consume(b"g" * 16, gs, t)  # the quiet ground station kept its challenge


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
