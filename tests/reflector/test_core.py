"""The reflector's rules (reflector/core.py), in virtual time: pure, no sockets."""

from __future__ import annotations

import pytest

from reflector.core import BURST, RATE_HZ, REBIND_AFTER_S, Drop, PairSpec, Reflector, Side
from shared.envelope import MAX_DATAGRAM_BYTES, MIN_DATAGRAM_BYTES
from shared.frame import MAGIC_BYTES

PAIR = PairSpec("pi1", 14700, 14701)
RELAY = ("198.51.100.7", 40001)
GS = ("203.0.113.9", 50002)
DATA = MAGIC_BYTES + bytes(MIN_DATAGRAM_BYTES - len(MAGIC_BYTES))


def test_both_sides_dial_in_then_every_datagram_crosses_unchanged_in_address() -> None:
    r = Reflector([PAIR])
    v = r.datagram("pi1", Side.RELAY, RELAY, DATA, 0.0)
    assert v.drop is Drop.NO_PEER and v.moved == (None, RELAY)  # nowhere to go yet
    v = r.datagram("pi1", Side.GROUND, GS, DATA, 0.1)
    assert v.to == RELAY and v.moved == (None, GS)
    assert r.datagram("pi1", Side.RELAY, RELAY, DATA, 0.2).to == GS
    assert r.pairs["pi1"].forwarded == {Side.GROUND: 1, Side.RELAY: 1}


def test_a_stranger_cannot_take_a_live_side_but_a_quiet_one_moves() -> None:
    r = Reflector([PAIR])
    r.datagram("pi1", Side.RELAY, RELAY, DATA, 0.0)
    r.datagram("pi1", Side.GROUND, GS, DATA, 0.0)
    stranger = ("192.0.2.66", 1234)
    v = r.datagram("pi1", Side.GROUND, stranger, DATA, REBIND_AFTER_S / 2)
    assert v.drop is Drop.STRANGER and v.to is None
    assert r.datagram("pi1", Side.RELAY, RELAY, DATA, REBIND_AFTER_S / 2).to == GS
    # the ground station's NAT rebinds: once its old address is quiet, the new one is it
    moved = ("203.0.113.9", 50999)
    v = r.datagram("pi1", Side.GROUND, moved, DATA, REBIND_AFTER_S + 0.01)
    assert v.to == RELAY and v.moved == (GS, moved)
    assert r.datagram("pi1", Side.RELAY, RELAY, DATA, REBIND_AFTER_S + 0.02).to == moved


@pytest.mark.parametrize(
    "data",
    [
        b"",
        DATA[: MIN_DATAGRAM_BYTES - 1],
        b"\x00" * MIN_DATAGRAM_BYTES,  # no frame magic
        MAGIC_BYTES + bytes(MAX_DATAGRAM_BYTES),  # too long
    ],
)
def test_what_cannot_be_a_sealed_datagram_is_dropped_and_moves_nothing(data: bytes) -> None:
    r = Reflector([PAIR])
    v = r.datagram("pi1", Side.RELAY, RELAY, data, 0.0)
    assert v.drop is Drop.NOT_SEALED and v.moved is None
    assert r.pairs["pi1"].ends[Side.RELAY].addr is None


def test_a_flood_is_cut_to_the_rate_limit_and_the_bucket_refills() -> None:
    r = Reflector([PAIR])
    r.datagram("pi1", Side.GROUND, GS, DATA, 0.0)
    sent = [r.datagram("pi1", Side.RELAY, RELAY, DATA, 0.001) for _ in range(1000)]
    passed = sum(v.to is not None for v in sent)
    assert passed == int(BURST)
    assert r.pairs["pi1"].dropped[Drop.RATE] == 1000 - passed
    # one second later the side may send RATE_HZ more (the bucket caps at BURST)
    later = [r.datagram("pi1", Side.RELAY, RELAY, DATA, 1.001) for _ in range(1000)]
    assert sum(v.to is not None for v in later) == int(min(BURST, RATE_HZ))
    # the other side has its own bucket
    assert r.datagram("pi1", Side.GROUND, GS, DATA, 1.002).to == RELAY


def test_pairs_are_apart_and_their_ports_distinct() -> None:
    other = PairSpec("pi2", 14702, 14703)
    r = Reflector([PAIR, other])
    r.datagram("pi1", Side.RELAY, RELAY, DATA, 0.0)
    assert r.datagram("pi2", Side.GROUND, GS, DATA, 0.0).drop is Drop.NO_PEER
    with pytest.raises(ValueError, match="port"):
        Reflector([PAIR, PairSpec("pi2", 14701, 14709)])
    with pytest.raises(ValueError, match="ids"):
        Reflector([PAIR, PairSpec("pi1", 14702, 14703)])
