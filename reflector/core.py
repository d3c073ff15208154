"""The reflector's rules: a pure state machine, clock injected (no I/O here).

Both ends of a link sit behind carrier NAT; both dial out to the reflector, which has a
public address. Each *pair* (a relay id) has two UDP ports on the reflector, one per side::

    relay                         reflector (pair "pi1")              ground station
    --peer REFLECTOR:14700  --->  [ 14700 relay | gs 14701 ]  <---  --relay REFLECTOR:14701

A datagram that arrives on one side's port goes out of the other side's port to the
address that side was last heard from, unchanged: the reflector forwards sealed
datagrams (PROTOCOL.md section 5) and holds no key, so it can neither read nor forge
them; the two ends authenticate each other as if nothing were in between.

What it does check, cheaply, before it forwards (everything it drops is counted by
:class:`Drop`):

* the size is that of a sealed datagram (:data:`shared.envelope.MIN_DATAGRAM_BYTES` ..
  :data:`~shared.envelope.MAX_DATAGRAM_BYTES`) and it starts with the frame magic;
* the other side has been heard (else there is nowhere to send it);
* the sender is the side's known address; a new address replaces it only once the known
  one has been quiet for :data:`REBIND_AFTER_S` (NAT rebinding, a restarted ground
  station). A stranger cannot take a live side over: it can only be heard while the real
  side is silent, and even then it only receives sealed datagrams it cannot use;
* a token bucket per side (:data:`RATE_HZ`, :data:`BURST`): a flood costs the reflector
  and the far end at most that.

Memory is bounded by the number of pairs (fixed at start): two addresses and two
buckets each, no table that grows with senders.
"""

from __future__ import annotations

import enum
from collections import Counter
from dataclasses import dataclass, field

from shared.envelope import MAX_DATAGRAM_BYTES, MIN_DATAGRAM_BYTES
from shared.frame import MAGIC_BYTES

REBIND_AFTER_S = 1.0
"""A side's address may move once it has been quiet this long: two of the relay's 2 Hz
RELAY_STATUS, twenty of the ground station's setpoints (both send all the time)."""
RATE_HZ = 200.0
"""Datagrams per second each side may send (the ground station's 50 Hz setpoints and
10 Hz polls, the relay's answers and status, with room to spare)."""
BURST = 100.0

Addr = tuple[str, int]


class Side(enum.Enum):
    RELAY = "relay"
    GROUND = "ground station"

    @property
    def other(self) -> Side:
        return Side.GROUND if self is Side.RELAY else Side.RELAY


class Drop(enum.StrEnum):
    NOT_SEALED = "not_sealed"
    """Wrong size or no frame magic: not a quadlink datagram."""
    NO_PEER = "no_peer"
    """The other side has not been heard yet."""
    STRANGER = "stranger"
    """From an address other than the side's, while the side is live."""
    RATE = "rate"
    """Over the side's rate limit."""


@dataclass(frozen=True, slots=True)
class PairSpec:
    """A relay id and its two ports: ``ID:RELAY_PORT:GS_PORT`` on the command line."""

    pair_id: str
    relay_port: int
    gs_port: int

    def port(self, side: Side) -> int:
        return self.relay_port if side is Side.RELAY else self.gs_port


@dataclass(slots=True)
class _End:
    addr: Addr | None = None
    heard: float = float("-inf")
    tokens: float = BURST
    refilled: float | None = None


@dataclass(slots=True)
class Pair:
    spec: PairSpec
    ends: dict[Side, _End] = field(default_factory=lambda: {s: _End() for s in Side})
    forwarded: Counter[Side] = field(default_factory=Counter)
    dropped: Counter[Drop] = field(default_factory=Counter)


@dataclass(frozen=True, slots=True)
class Verdict:
    """Where a datagram goes (``to`` on the other side's port), or why it is dropped;
    ``moved`` when it (re)set its side's address (the old one, None at first)."""

    to: Addr | None = None
    drop: Drop | None = None
    moved: tuple[Addr | None, Addr] | None = None


class Reflector:
    def __init__(
        self,
        pairs: list[PairSpec],
        *,
        rate_hz: float = RATE_HZ,
        burst: float = BURST,
        rebind_after_s: float = REBIND_AFTER_S,
    ) -> None:
        ids = [p.pair_id for p in pairs]
        ports = [p.port(s) for p in pairs for s in Side]
        if len(set(ids)) != len(ids):
            raise ValueError("pair ids must differ")
        if len(set(ports)) != len(ports):
            raise ValueError("every port belongs to one side of one pair")
        self.pairs = {p.pair_id: Pair(p) for p in pairs}
        self.rate_hz = rate_hz
        self.burst = burst
        self.rebind_after_s = rebind_after_s

    def datagram(self, pair_id: str, side: Side, src: Addr, data: bytes, now: float) -> Verdict:
        """A datagram from ``src`` on ``side``'s port of ``pair_id`` at ``now`` (s)."""
        pair = self.pairs[pair_id]
        if not MIN_DATAGRAM_BYTES <= len(data) <= MAX_DATAGRAM_BYTES or not data.startswith(
            MAGIC_BYTES
        ):
            return self._drop(pair, Drop.NOT_SEALED)
        end = pair.ends[side]
        moved: tuple[Addr | None, Addr] | None = None
        if src != end.addr:
            if end.addr is not None and now - end.heard < self.rebind_after_s:
                return self._drop(pair, Drop.STRANGER)
            moved = (end.addr, src)
            end.addr = src
            end.tokens, end.refilled = self.burst, now
        if not self._take(end, now):
            return self._drop(pair, Drop.RATE, moved)
        end.heard = now
        far = pair.ends[side.other]
        if far.addr is None:
            return self._drop(pair, Drop.NO_PEER, moved)
        pair.forwarded[side] += 1
        return Verdict(to=far.addr, moved=moved)

    def _take(self, end: _End, now: float) -> bool:
        if end.refilled is not None:
            end.tokens = min(self.burst, end.tokens + (now - end.refilled) * self.rate_hz)
        end.refilled = now
        if end.tokens < 1.0:
            return False
        end.tokens -= 1.0
        return True

    @staticmethod
    def _drop(pair: Pair, why: Drop, moved: tuple[Addr | None, Addr] | None = None) -> Verdict:
        pair.dropped[why] += 1
        return Verdict(drop=why, moved=moved)
