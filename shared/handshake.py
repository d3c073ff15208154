"""The ground station's side of the handshake (PROTOCOL.md sections 5 and 8), a pure object.

The counterpart of :mod:`relay.sessions`: no asyncio, no sockets, no clock inside
(every method takes ``now``, seconds on any monotonic origin), so the rules are tested
in virtual time, and every client (``groundstation.client.LinkClient``, the relay
bench, the test rigs, the image smoke test) feeds it the datagrams it receives and
sends what it returns::

    hs = ClientHandshake(key)              # speaks up to PROTOCOL_VERSION (3)
    sock.send(hs.hello(now))               # a round: HELLO(nonce_g [, version]) sealed with K
    step = hs.answer(msg, now)             # a CHALLENGE or JOIN answer, opened with K
      Reply(datagram)  -> send it (the JOIN)
      Joined(session)  -> the session starts (S derived now, version negotiated)
      Busy()           -> another ground station's session holds the relay
      None             -> not an answer to our step: count it (unexpected_handshake)
    hs.waited(now)                         # how long the last step has been unanswered

Negotiation (PROTOCOL.md 8): a HELLO carries our version byte. A version-2 relay drops
such a HELLO (``long_args``), so after :data:`FALLBACK_AFTER` HELLOs in a row without a
CHALLENGE, while the relay's version is unknown, the next round asks with a v2 HELLO
(16 bytes), then v3 again, and so on. Once the relay has answered a v3 HELLO it is
known to speak v3 and the client never falls back; once a v2 HELLO is answered after
unanswered v3 ones, the relay is taken to speak v2 only (:attr:`ClientHandshake.fell_back`)
and every later round (a rejoin) is v2.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from shared.defaults import MAX_AGE_S
from shared.envelope import Direction, Session, monotonic_us, new_nonce, seal_handshake
from shared.ids import PROTOCOL_V2, PROTOCOL_V3, PROTOCOL_VERSION
from shared.messages import Challenge, Hello, Join, JoinResponse, Message, encode

FALLBACK_AFTER = 2
"""Version-3 HELLOs in a row without a CHALLENGE before a round asks with a v2 HELLO."""


@dataclass(frozen=True, slots=True)
class Reply:
    """Send ``datagram`` (the JOIN, sealed with K and counter 0)."""

    datagram: bytes


@dataclass(frozen=True, slots=True)
class Joined:
    """The relay answered JOIN OK: ``session`` (with S, its counters, its version) starts."""

    session: Session


@dataclass(frozen=True, slots=True)
class Busy:
    """The relay answered JOIN BUSY: another ground station's session holds it."""


Step = Reply | Joined | Busy


class ClientHandshake:
    """HELLO -> CHALLENGE -> JOIN -> OK / BUSY, one round at a time, for one relay.

    ``version``: the highest protocol version to ask for (2: behave as a v2 ground
    station, no version byte at all).
    """

    def __init__(
        self,
        key: bytes,
        *,
        version: int = PROTOCOL_VERSION,
        max_age_s: float = MAX_AGE_S,
        nonce: Callable[[], bytes] = new_nonce,
        clock_us: Callable[[], int] = monotonic_us,
    ) -> None:
        if version not in (PROTOCOL_V2, PROTOCOL_V3):
            raise ValueError(f"protocol version {version} is not spoken here")
        self._key = key
        self.version = version
        self.max_age_s = max_age_s
        self._nonce = nonce
        self._clock_us = clock_us
        self._hello: Hello | None = None
        """The HELLO of the round in progress (None: no round)."""
        self._join: Join | None = None
        """The JOIN of the round, once its CHALLENGE came (None: waiting on the CHALLENGE)."""
        self._asked = PROTOCOL_V2
        """The version the round's HELLO asked for."""
        self._session_version = PROTOCOL_V2
        """The version of the session the round's JOIN starts."""
        self.sent_at = 0.0
        """When the round's last step (HELLO or JOIN) was sent."""
        self.relay_version: int | None = None
        """The relay's version once known: 3 after a v3 CHALLENGE; 2 after a fallback."""
        self._unanswered = 0
        """v3 HELLOs in a row without a CHALLENGE (while the relay's version is unknown)."""
        self.fell_back = False
        """The relay answered only a v2 HELLO: it speaks v2; every round is v2 from now on."""
        self.sessions = 0

    # ---------------------------------------------------------------- queries

    @property
    def in_round(self) -> bool:
        """A round was started and has not ended (joined, BUSY or abandoned)."""
        return self._hello is not None

    def waited(self, now: float) -> float:
        """How long the round's last step has waited for its answer."""
        return now - self.sent_at

    def _next_version(self) -> int:
        if self.version == PROTOCOL_V2 or self.relay_version is not None:
            return min(self.version, self.relay_version or self.version)
        if self._unanswered % (FALLBACK_AFTER + 1) == FALLBACK_AFTER:
            return PROTOCOL_V2  # v3, v3, v2, v3, v3, v2, ... until one is answered
        return self.version

    # ---------------------------------------------------------------- steps

    def hello(self, now: float, seq: int = 0) -> bytes:
        """Start a round (a fresh nonce_g; an unanswered round is given up): the HELLO
        datagram to send."""
        self.abandon()
        asked = self._next_version()
        self._asked = asked
        self._hello = Hello(self._nonce(), None if asked == PROTOCOL_V2 else asked)
        self._join = None
        self.sent_at = now
        return seal_handshake(self._key, Direction.UPLINK, encode(self._hello, seq))

    def abandon(self) -> None:
        """Forget the round in progress (its answers are then unexpected)."""
        if self._hello is not None and self._join is None:
            self._unanswered += 1  # a HELLO without a CHALLENGE
        self._hello = None
        self._join = None

    def answer(self, msg: Message, now: float, seq: int = 0) -> Step | None:
        """A handshake message from the relay (opened with K, counter 0): the next step,
        or None when it answers nothing we wait on (a replay, or not ours)."""
        hello = self._hello
        if hello is None:
            return None
        join = self._join
        if join is None:
            if not isinstance(msg, Challenge) or msg.nonce_g != hello.nonce_g:
                return None
            if hello.version is not None and msg.version is not None:
                self.relay_version = max(self.relay_version or 0, msg.version)
                self._unanswered = 0
            elif (
                hello.version is None and self.version > PROTOCOL_V2 and self.relay_version is None
            ):
                self.relay_version = PROTOCOL_V2  # only the v2 HELLO was answered
                self.fell_back = True
            self._join = Join(hello.nonce_g, msg.nonce_r)
            self._session_version = min(self._asked, msg.session_version)
            self.sent_at = now
            return Reply(seal_handshake(self._key, Direction.UPLINK, encode(self._join, seq)))
        if (
            not isinstance(msg, JoinResponse)
            or msg.nonce_g != join.nonce_g
            or msg.nonce_r != join.nonce_r
        ):
            return None
        self._hello = None
        self._join = None
        if msg.busy:
            return Busy()
        self.sessions += 1
        # S is derived the moment the answer is read, before the next datagram (the
        # relay's first status in the session) is opened.
        return Joined(
            Session(
                self._key,
                join.nonce_g,
                join.nonce_r,
                Direction.DOWNLINK,
                max_age_s=self.max_age_s,
                clock_us=self._clock_us,
                version=self._session_version,
            )
        )
