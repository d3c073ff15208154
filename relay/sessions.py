"""The relay's side of the handshake (PROTOCOL.md sections 5 and 8), as pure state objects.

No asyncio, no sockets, no clock inside: every method takes ``now`` (seconds, any
monotonic origin), so the rules are tested in virtual time and the daemon only
feeds it datagrams.

* :class:`Challenges`: challenges are single-use, expire after
  :data:`CHALLENGE_TTL_S`, at most :data:`MAX_OUTSTANDING` are outstanding (a new
  one evicts the oldest, so a flood of replayed HELLOs cannot lock a ground
  station out of the table for 2 s) and at most :data:`MAX_PER_SECOND` are issued
  in any second (a replayed HELLO costs one HMAC and one reply, nothing else;
  beyond the rate, not even the HMAC: :meth:`Challenges.can_issue` is checked first).
* Version (PROTOCOL.md 8): a challenge remembers the version its HELLO negotiated
  (:meth:`shared.messages.Hello.session_version`), and the session its JOIN starts has
  that version (:attr:`RelaySession.version`; v3: the ``-v3`` session key label).
* :class:`Gate`: at most one session. A JOIN is answered OK when there is no
  session or the current one had no accepted datagram for ``link_timeout``;
  otherwise BUSY.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from shared.envelope import Direction, Session, monotonic_us, new_nonce
from shared.ids import PROTOCOL_V2

CHALLENGE_TTL_S = 2.0
MAX_OUTSTANDING = 8
MAX_PER_SECOND = 20
RATE_WINDOW_S = 1.0

Addr = tuple[Any, ...]


class Challenges:
    """Outstanding challenges: nonce_r -> (nonce_g, issued at, session version)."""

    def __init__(self, nonce: Callable[[], bytes] = new_nonce) -> None:
        self._nonce = nonce
        self._out: OrderedDict[bytes, tuple[bytes, float, int]] = OrderedDict()
        self._issued: deque[float] = deque()
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._out)

    def _expire(self, now: float) -> None:
        while self._out:
            nonce_r, (_, at, _v) = next(iter(self._out.items()))
            if now - at < CHALLENGE_TTL_S:
                break
            del self._out[nonce_r]
        while self._issued and now - self._issued[0] >= RATE_WINDOW_S:
            self._issued.popleft()

    def can_issue(self, now: float) -> bool:
        """False while :data:`MAX_PER_SECOND` challenges were issued in the last second."""
        self._expire(now)
        return len(self._issued) < MAX_PER_SECOND

    def issue(self, nonce_g: bytes, now: float, version: int = PROTOCOL_V2) -> bytes | None:
        """A fresh nonce_r for ``nonce_g`` (a session of ``version``), or None when the
        rate limit is reached."""
        self._expire(now)
        if len(self._issued) >= MAX_PER_SECOND:
            return None
        if len(self._out) >= MAX_OUTSTANDING:
            self._out.popitem(last=False)
            self.evicted += 1
        nonce_r = self._nonce()
        self._out[nonce_r] = (nonce_g, now, version)
        self._issued.append(now)
        return nonce_r

    def consume(self, nonce_g: bytes, nonce_r: bytes, now: float) -> int | None:
        """The challenge's session version (and the challenge is gone) when ``nonce_r`` is
        outstanding for ``nonce_g``; None when it is not."""
        self._expire(now)
        entry = self._out.get(nonce_r)
        if entry is None or entry[0] != nonce_g:
            return None
        del self._out[nonce_r]
        return entry[2]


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

    @property
    def version(self) -> int:
        """The session's protocol version (2 or 3), negotiated in its HELLO."""
        return self.session.version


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

    def hello(self, nonce_g: bytes, now: float, version: int = PROTOCOL_V2) -> bytes | None:
        """The nonce_r to answer a HELLO with (its session of ``version``), or None (rate
        limit)."""
        return self.challenges.issue(nonce_g, now, version)

    def join(self, nonce_g: bytes, nonce_r: bytes, addr: Addr, now: float) -> bool | None:
        """None: not an outstanding challenge (drop); True: a new session started
        (it replaced any earlier one); False: BUSY."""
        version = self.challenges.consume(nonce_g, nonce_r, now)
        if version is None:
            return None
        cur = self.current
        if cur is not None and now - cur.last_accepted < self.link_timeout_s:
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
                version=version,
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
