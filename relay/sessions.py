"""The relay's side of the v2 handshake (PROTOCOL.md section 5), as pure state objects.

No asyncio, no sockets, no clock inside: every method takes ``now`` (seconds, any
monotonic origin), so the rules are tested in virtual time and the daemon only
feeds it datagrams.

* :class:`Challenges`: challenges are single-use, expire after
  :data:`CHALLENGE_TTL_S`; a replayed HELLO (a nonce_g with an outstanding
  challenge) gets that challenge again and costs nothing new; budgets are per source
  address (answers a second, challenges outstanding), so a flood from some addresses
  leaves a ground station at another one its share; beyond a budget not even the
  HMAC is spent (:meth:`Challenges.can_issue` is checked first).
* :class:`Gate`: at most one session. A JOIN is answered OK when there is no
  session or the current one had no accepted datagram for ``link_timeout``, or
  never sent a setpoint while the vehicle is armed; otherwise BUSY.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from shared.envelope import Direction, Session, monotonic_us, new_nonce

CHALLENGE_TTL_S = 2.0
MAX_OUTSTANDING = 32
"""Challenges outstanding at most; when full, the heaviest source address loses its oldest."""
MAX_OUTSTANDING_PER_ADDR = 2
"""A source address holds at most this many; a new one evicts its own oldest."""
ADDR_RATE_PER_S = 20
"""HELLOs with a valid tag answered per source address in any second (a ground station
retrying a BUSY JOIN sends 10 a second); beyond, dropped before the HMAC."""
GLOBAL_RATE_PER_S = 2000
"""HELLOs answered in any second from all addresses together (the CPU's ceiling)."""
MAX_ADDRS = 256
"""Source addresses whose budget is tracked (the least recently heard is forgotten)."""
RATE_WINDOW_S = 1.0

Addr = tuple[Any, ...]


@dataclass(slots=True)
class _Challenge:
    nonce_g: bytes
    at: float
    addr: Addr


class Challenges:
    """Outstanding challenges, and what answering HELLOs may cost.

    * A HELLO whose nonce_g has an outstanding challenge gets **that** challenge again
      (same nonce_r): a replayed HELLO takes no slot and issues nothing new.
    * Budgets are per source address (:data:`ADDR_RATE_PER_S` answers a second,
      :data:`MAX_OUTSTANDING_PER_ADDR` challenges), so a flood from some addresses
      cannot use up what a ground station at another address needs; the table of
      :data:`MAX_OUTSTANDING` evicts from the address that was answered most in the
      last second. :data:`GLOBAL_RATE_PER_S` caps the CPU a flood can cost.
    """

    def __init__(self, nonce: Callable[[], bytes] = new_nonce) -> None:
        self._nonce = nonce
        self._out: OrderedDict[bytes, _Challenge] = OrderedDict()
        self._by_g: dict[bytes, bytes] = {}
        self._addrs: OrderedDict[Addr, deque[float]] = OrderedDict()
        self._answered: deque[float] = deque()
        self.evicted = 0
        self.repeated = 0
        """HELLOs answered with an outstanding challenge (replays, or a retransmission)."""

    def __len__(self) -> int:
        return len(self._out)

    def _drop(self, nonce_r: bytes) -> None:
        ch = self._out.pop(nonce_r)
        if self._by_g.get(ch.nonce_g) == nonce_r:
            del self._by_g[ch.nonce_g]

    def _expire(self, now: float) -> None:
        while self._out:
            nonce_r, ch = next(iter(self._out.items()))
            if now - ch.at < CHALLENGE_TTL_S:
                break
            self._drop(nonce_r)
        while self._answered and now - self._answered[0] >= RATE_WINDOW_S:
            self._answered.popleft()

    def _window(self, addr: Addr, now: float) -> deque[float] | None:
        times = self._addrs.get(addr)
        if times is not None:
            while times and now - times[0] >= RATE_WINDOW_S:
                times.popleft()
        return times

    def can_issue(self, addr: Addr, now: float) -> bool:
        """False while ``addr`` (or everybody together) used up the last second's budget:
        checked before the HELLO's tag, so a flood beyond it costs no HMAC."""
        self._expire(now)
        if len(self._answered) >= GLOBAL_RATE_PER_S:
            return False
        times = self._window(addr, now)
        return times is None or len(times) < ADDR_RATE_PER_S

    def issue(self, nonce_g: bytes, now: float, addr: Addr = ()) -> bytes | None:
        """The nonce_r to answer a HELLO from ``addr`` with: the outstanding one for
        ``nonce_g``, else a fresh one; None when a budget is used up."""
        if not self.can_issue(addr, now):
            return None
        times = self._window(addr, now)
        if times is None:
            times = self._addrs[addr] = deque()
            if len(self._addrs) > MAX_ADDRS:
                self._addrs.popitem(last=False)
        self._addrs.move_to_end(addr)
        times.append(now)
        self._answered.append(now)
        known = self._by_g.get(nonce_g)
        if known is not None:
            self.repeated += 1
            return known
        mine = [r for r, ch in self._out.items() if ch.addr == addr]
        if len(mine) >= MAX_OUTSTANDING_PER_ADDR:
            self._drop(mine[0])
            self.evicted += 1
        elif len(self._out) >= MAX_OUTSTANDING:
            self._drop(self._heaviest_oldest(now))
            self.evicted += 1
        nonce_r = self._nonce()
        self._out[nonce_r] = _Challenge(nonce_g, now, addr)
        self._by_g[nonce_g] = nonce_r
        return nonce_r

    def _heaviest_oldest(self, now: float) -> bytes:
        """The oldest challenge of the address answered most in the last second."""

        def load(ch: _Challenge) -> int:
            times = self._window(ch.addr, now)
            return 0 if times is None else len(times)

        heaviest = max(self._out.values(), key=load)
        return next(r for r, ch in self._out.items() if ch.addr == heaviest.addr)

    def consume(self, nonce_g: bytes, nonce_r: bytes, now: float) -> bool:
        """True (and the challenge is gone) when ``nonce_r`` is outstanding for ``nonce_g``."""
        self._expire(now)
        entry = self._out.get(nonce_r)
        if entry is None or entry.nonce_g != nonce_g:
            return False
        self._drop(nonce_r)
        return True


@dataclass
class RelaySession:
    """The current session: its keys and counters, where its ground station was last
    heard from, and when a datagram of it was last accepted."""

    session: Session
    addr: Addr
    last_accepted: float
    started: float
    number: int
    outstanding: dict[tuple[int, int], float] = field(default_factory=dict)
    """Requests forwarded to serial in this session, (response cmd, seq) -> when;
    a controller response goes back only when it answers one of them."""
    setpoints: int = 0
    """Accepted SETPOINTs of this session: one that never sent any does not hold the
    relay against a JOIN while the vehicle is armed (:meth:`Gate.join`)."""


class Gate:
    """At most one session; who may join, and when the current one may be replaced."""

    def __init__(
        self,
        key: bytes,
        link_timeout_s: float,
        max_age_s: float,
        clock_us: Callable[[], int] = monotonic_us,
        nonce: Callable[[], bytes] = new_nonce,
    ) -> None:
        self.key = key
        self.link_timeout_s = link_timeout_s
        self.max_age_s = max_age_s
        self._clock_us = clock_us
        self.challenges = Challenges(nonce)
        self.current: RelaySession | None = None
        self.sessions = 0
        """Sessions started so far (1 for the first)."""

    def hello(self, nonce_g: bytes, now: float, addr: Addr = ()) -> bytes | None:
        """The nonce_r to answer a HELLO from ``addr`` with, or None (a budget is used up)."""
        return self.challenges.issue(nonce_g, now, addr)

    def holds(self, now: float, vehicle_armed: bool) -> bool:
        """True when the current session keeps the relay against a JOIN (BUSY): it had
        an accepted datagram within ``link_timeout``, and it flies (sent setpoints) or
        the vehicle is not armed. While the vehicle is armed (flying, or in the relay's
        FAILSAFE) a session that never sent a setpoint (requests only) holds nothing:
        it cannot keep the pilot who was flying from rejoining."""
        cur = self.current
        if cur is None or now - cur.last_accepted >= self.link_timeout_s:
            return False
        return cur.setpoints > 0 or not vehicle_armed

    def join(
        self,
        nonce_g: bytes,
        nonce_r: bytes,
        addr: Addr,
        now: float,
        vehicle_armed: bool = False,
    ) -> bool | None:
        """None: not an outstanding challenge (drop); True: a new session started
        (it replaced any earlier one); False: BUSY (:meth:`holds`)."""
        if not self.challenges.consume(nonce_g, nonce_r, now):
            return None
        if self.holds(now, vehicle_armed):
            return False
        self.sessions += 1
        self.current = RelaySession(
            Session(
                self.key,
                nonce_g,
                nonce_r,
                Direction.UPLINK,
                max_age_s=self.max_age_s,
                clock_us=self._clock_us,
            ),
            addr,
            now,
            now,
            self.sessions,
        )
        return True

    def heard(self, addr: Addr, now: float) -> None:
        """A datagram of the current session was accepted from ``addr``."""
        cur = self.current
        assert cur is not None
        cur.addr = addr
        cur.last_accepted = now
