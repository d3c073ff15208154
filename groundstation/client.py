"""The ground station's UDP client: handshake, session, request/response matching, stats.

Layers, bottom up:

* :class:`_Protocol` (asyncio DatagramProtocol) hands every datagram to the client;
* :meth:`LinkClient.check_link` runs the v2 handshake first (PROTOCOL.md section 5):
  HELLO(nonce_g) -> CHALLENGE(nonce_g, nonce_r) -> JOIN -> OK or BUSY, each step sealed
  with the long-term key K and counter 0, with timeouts and retries on loss; a BUSY
  JOIN is retried for up to twice the relay's link timeout, then the client says that
  another ground station controls the relay. Everything after is sealed with the
  session key S both ways (:class:`shared.envelope.Session`);
* :class:`LinkClient` opens every datagram (counter 0: K, handshake answers and dial
  mode's hint; else: S, with the session's replay and freshness rules), decodes the
  frame, and either resolves the pending request keyed on ``(cmd | 0x80, seq)`` or, for
  a RELAY_STATUS of the session, records the relay's state. Junk is counted in
  :attr:`LinkClient.rejects` and dropped;
* :meth:`LinkClient.submit` returns a future with its own timeout (no task per request,
  so a 10 Hz poller can keep several requests in flight: pipelining);
  :meth:`LinkClient.request` awaits one, with retries for idempotent reads;
* :class:`LinkStats` keeps round-trip times (p50 / p95) and loss over a sliding window.

Dial mode (:meth:`LinkClient.listening`): for a relay behind a carrier's NAT that sends
RELAY_STATUS to us from start-up (``relay --peer``). The client binds a fixed local
port and takes as the relay's address the source of the first datagram that opens as
an authenticated DOWNLINK RELAY_STATUS sealed with K (the relay's pre-session hint:
it only says where a relay is, and is never shown as live state: a recording of one
can be replayed by anybody, so the handshake with that address decides). In a session
the client follows any datagram authenticated with S to a new source address (NAT
rebinding). Datagrams that fail the envelope are counted and never set or move the
address.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from groundstation.errors import GroundStationError
from shared.defaults import LINK_TIMEOUT_S
from shared.envelope import (
    DEFAULT_MAX_AGE_S,
    HANDSHAKE_COUNTER,
    Direction,
    Opener,
    Session,
    datagram_counter,
    new_nonce,
    seal_handshake,
)
from shared.frame import FrameError, RejectKind, decode_frame
from shared.ids import RESPONSE_BIT, Cmd, RelayState, Status
from shared.messages import (
    Challenge,
    ErrorResponse,
    Hello,
    Join,
    JoinResponse,
    Message,
    RelayStatus,
    Setpoint,
    encode,
    from_frame,
    response_type,
)
from shared.models import HostPort
from shared.schedule import Periodic

log = logging.getLogger(__name__)

REQUEST_TIMEOUT_S = 0.5
"""How long one request waits for its response before it counts as lost."""
HELLO_TIMEOUT_S = 3.0
"""How long the link check waits for the handshake and the session's first status."""
HELLO_RETRY_S = 0.5
"""A HELLO or JOIN without an answer for this long is sent again (a new nonce_g)."""
RELAY_LINK_TIMEOUT_S = LINK_TIMEOUT_S
"""The relay's default link_timeout: a session silent this long may be taken over."""
BUSY_RETRY_FOR_S = 2 * RELAY_LINK_TIMEOUT_S
"""A BUSY JOIN is retried for this long (so one command may follow another at once)."""
BUSY_RETRY_S = 0.1
"""Pause between BUSY retries."""
STATUS_STALE_S = 1.6
REJOIN_AFTER_S = STATUS_STALE_S
"""Nothing of the session heard for this long: the relay may have lost it (a restart);
:meth:`LinkClient.keep_session` then runs the handshake again (a new session)."""
"""No RELAY_STATUS for this long (the relay sends 2 per second) = link lost."""
LISTEN_TIMEOUT_S = 30.0
"""Dial mode: how long to wait for the relay's first authenticated RELAY_STATUS."""
STATS_WINDOW = 200
"""Requests kept in the sliding window for rtt percentiles and loss."""
SEQ_MODULO = 0x10000


def _now() -> float:
    """The event loop's clock (monotonic; virtual in lockstep tests)."""
    try:
        return asyncio.get_running_loop().time()
    except RuntimeError:  # no loop (a synchronous caller): the same monotonic clock
        return time.monotonic()


def hello_diagnosis(relay: str, timeout_s: float, seen: Counter[str]) -> str:
    """The one line for a handshake that got no answer, saying what did arrive while
    it waited (``seen``: the client's rejects in that time): answers to other HELLOs
    (another ground station joining, or a recorded HELLO replayed), datagrams that did
    not verify, or nothing at all."""
    head = f"relay {relay} did not answer HELLO within {timeout_s:g} s"
    other, unverified = seen["unexpected_handshake"], seen["envelope"]
    if other:
        return (
            f"{head}: it is answering other HELLOs ({other} handshake answer(s) for nonces "
            "this ground station did not send: another ground station joining, or a "
            "recorded HELLO replayed); try again"
        )
    if unverified:
        return (
            f"{head}: {unverified} datagram(s) came back that did not verify "
            "(same key on both sides?)"
        )
    return f"{head}: nothing came back (is it running? same key on both sides? UDP port open?)"


class LinkError(GroundStationError):
    """The relay cannot be reached or refuses; the message is one line for the user."""


class RelayBusy(LinkError):
    """Another ground station's session controls the relay (JOIN answered BUSY)."""


class RequestTimeout(GroundStationError):
    """No response to a request within its timeout (after all retries)."""


class UnexpectedResponse(GroundStationError):
    """An OK answer of another class than the request's declared response type."""


R = TypeVar("R", bound=Message)


class ControllerError(GroundStationError):
    """The controller (or relay) answered with a non-OK status."""

    def __init__(self, request: int, status: Status) -> None:
        name = Cmd(request).name if request in Cmd._value2member_map_ else f"{request:#04x}"
        super().__init__(f"{name} answered {status.name}")
        self.request = request
        self.status = status


def percentile(values: list[float], q: float) -> float | None:
    """Nearest-rank percentile of ``values`` (None when empty)."""
    if not values:
        return None
    s = sorted(values)
    k = max(0, min(len(s) - 1, round(q / 100.0 * (len(s) - 1))))
    return s[k]


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    rtt_p50_ms: float | None
    rtt_p95_ms: float | None
    loss_pct: float
    requests: int
    responses: int
    timeouts: int


class LinkStats:
    """Round trips and losses: totals, and percentiles over the last requests."""

    def __init__(self, window: int = STATS_WINDOW) -> None:
        self.requests = 0
        self.responses = 0
        self.timeouts = 0
        self._outcomes: deque[float | None] = deque(maxlen=window)  # rtt s, None = lost

    def sent(self) -> None:
        self.requests += 1

    def answered(self, rtt_s: float) -> None:
        self.responses += 1
        self._outcomes.append(rtt_s)

    def lost(self) -> None:
        self.timeouts += 1
        self._outcomes.append(None)

    def snapshot(self) -> LinkSnapshot:
        rtts = [r * 1000.0 for r in self._outcomes if r is not None]
        n = len(self._outcomes)
        loss = 100.0 * (n - len(rtts)) / n if n else 0.0
        p50, p95 = percentile(rtts, 50), percentile(rtts, 95)
        return LinkSnapshot(
            rtt_p50_ms=None if p50 is None else round(p50, 2),
            rtt_p95_ms=None if p95 is None else round(p95, 2),
            loss_pct=round(loss, 1),
            requests=self.requests,
            responses=self.responses,
            timeouts=self.timeouts,
        )


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, client: LinkClient) -> None:
        self._client = client

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self._client._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on loopback when nobody listens: just a lost datagram.
        log.debug("udp error: %s", exc)


@dataclass
class _Pending:
    future: asyncio.Future[Message]
    sent_at: float
    timer: asyncio.TimerHandle


StatusCallback = Callable[[RelayStatus], None]
MovedCallback = Callable[[HostPort, HostPort], None]


def _hostport(addr: tuple[Any, ...]) -> HostPort:
    return HostPort(host=str(addr[0]), port=int(addr[1]))


class LinkClient:
    """One signed UDP conversation with a relay.

    ``LinkClient(relay, key)`` talks to a fixed relay address from an ephemeral port;
    :meth:`listening` waits on a fixed local port for a relay in dial mode.
    """

    def __init__(
        self,
        relay: HostPort | None,
        key: bytes,
        *,
        listen: HostPort | None = None,
        max_age_s: float = DEFAULT_MAX_AGE_S,
    ) -> None:
        if (relay is None) == (listen is None):
            raise ValueError("give either the relay's address or a local address to listen on")
        self.relay = relay
        self.listen = listen
        """Dial mode: the local address the relay dials in to (None: fixed ``relay``)."""
        self._addr: tuple[Any, ...] | None = None
        """Dial mode: the relay's socket address (source of its authenticated datagrams)."""
        self._paired = asyncio.Event()
        self.relay_moves = 0
        self.on_relay_moved: MovedCallback | None = None
        self._key = key
        self._open_k = Opener(key, Direction.DOWNLINK).open
        self.max_age_s = max_age_s
        self.session: Session | None = None
        """The current session (None before the handshake)."""
        self.sessions = 0
        self._handshake: tuple[bytes, bytes | None, asyncio.Future[Message]] | None = None
        """The nonce_g (and, for JOIN, nonce_r) we wait on an answer for, and its future."""
        self._transport: asyncio.DatagramTransport | None = None
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._seq = 0
        self.stats = LinkStats()
        self.rejects: Counter[str] = Counter()
        self.status: RelayStatus | None = None
        self.status_at: float | None = None
        self.status_callbacks: list[StatusCallback] = []
        self._status_event = asyncio.Event()
        self.setpoints_sent = 0
        self._session_heard = 0.0
        """When a datagram of the current session was last accepted (loop clock)."""
        self._keeper: asyncio.Task[None] | None = None
        self.rejoins = 0
        self.held_out = False
        """A rejoin was answered BUSY: another ground station holds the relay."""

    @classmethod
    def listening(cls, local: HostPort, key: bytes) -> LinkClient:
        """A client for a relay in dial mode: bind ``local``, wait for the relay there."""
        return cls(None, key, listen=local)

    # ------------------------------------------------------------------ lifecycle

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.listen is not None:
            try:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self), local_addr=self.listen.pair
                )
            except OSError as exc:
                why = exc.strerror or str(exc)
                raise LinkError(f"cannot listen on UDP {self.listen}: {why}") from None
            self._transport = transport
            return
        assert self.relay is not None
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(self), remote_addr=self.relay.pair
            )
        except OSError as exc:
            raise LinkError(f"cannot open UDP socket to {self.relay}: {exc.strerror}") from None
        self._transport = transport

    @property
    def local(self) -> HostPort | None:
        """The bound local address (dial mode: where the relay dials in; port 0 resolved)."""
        if self._transport is None:
            return None
        return _hostport(self._transport.get_extra_info("sockname"))

    def close(self) -> None:
        if self._keeper is not None:
            self._keeper.cancel()
        for key, p in list(self._pending.items()):
            p.timer.cancel()
            if not p.future.done():
                p.future.cancel()
            del self._pending[key]
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> LinkClient:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        keeper = self._keeper
        self.close()
        if keeper is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await keeper
            self._keeper = None

    # ------------------------------------------------------------------ sending

    def _next_seq(self) -> int:
        for _ in range(SEQ_MODULO):
            self._seq = (self._seq + 1) % SEQ_MODULO
            if not any(k[1] == self._seq for k in self._pending):
                return self._seq
        raise RuntimeError("no free sequence number")  # 65536 requests in flight

    def _send(self, msg: Message, seq: int) -> None:
        if self.session is None:
            raise LinkError("no session with the relay (the handshake comes first)")
        self._sendto(self.session.seal(encode(msg, seq)))

    def _sendto(self, data: bytes) -> None:
        if self._transport is None:
            raise LinkError("link is not open")
        if self.listen is None:
            self._transport.sendto(data)
        elif self._addr is None:
            raise LinkError(f"no relay has dialled in on {self.listen} yet")
        else:
            self._transport.sendto(data, self._addr)

    def send_setpoint(self, sp: Setpoint) -> int:
        """Send one SETPOINT (never answered); returns its seq."""
        seq = self._next_seq()
        self._send(sp, seq)
        self.setpoints_sent += 1
        return seq

    def _send_handshake(self, msg: Message) -> None:
        self._sendto(seal_handshake(self._key, Direction.UPLINK, encode(msg, self._next_seq())))

    async def _ask(self, msg: Hello | Join, timeout_s: float) -> Message | None:
        """Send a handshake step; its answer (echoing our nonces), or None after timeout."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Message] = loop.create_future()
        self._handshake = (msg.nonce_g, msg.nonce_r if isinstance(msg, Join) else None, fut)
        try:
            self._send_handshake(msg)
            return await asyncio.wait_for(fut, timeout_s)
        except TimeoutError:
            return None
        finally:
            self._handshake = None

    async def _join_once(self, timeout_s: float) -> JoinResponse | None:
        """One round of the handshake (fresh nonce_g); the JOIN answer, None when lost."""
        nonce_g = new_nonce()
        ch = await self._ask(Hello(nonce_g), timeout_s)
        if not isinstance(ch, Challenge):
            return None
        answer = await self._ask(Join(nonce_g, ch.nonce_r), timeout_s)
        return answer if isinstance(answer, JoinResponse) else None

    def keep_session(self) -> None:
        """From now on, join again by itself when the session goes quiet.

        When nothing of the session was heard for :data:`REJOIN_AFTER_S` (the relay
        restarted and lost it, or the link is down), one handshake round is tried
        every :data:`HELLO_RETRY_S` until a new session starts: a pilot gets the
        vehicle back after a relay restart (through the relay's 3-setpoint
        hysteresis while armed). A BUSY answer (another ground station took over)
        is retried the same way, and never overrides that ground station.
        Requests still pending from the old session time out (their answers are
        never delivered into the new one). The task is owned by the client:
        cancelled by :meth:`close`, awaited by ``async with``.
        """
        if self._keeper is None:
            self._keeper = asyncio.create_task(self._keep(), name="link-rejoin")

    async def _keep(self) -> None:
        await Periodic(HELLO_RETRY_S, self._rejoin_tick, offset_s=HELLO_RETRY_S).run()

    async def _rejoin_tick(self, _k: int) -> bool:
        """One tick of the rejoin keeper: a handshake round when the session went quiet."""
        if self.session is None or self._handshake is not None:
            return True
        if _now() - self._session_heard < REJOIN_AFTER_S:
            return True
        before = self.sessions
        quiet_since = self._session_heard  # the join below moves it to now
        try:
            answer = await self._join_once(HELLO_RETRY_S)
        except LinkError:
            return True
        if answer is not None and answer.busy and not self.held_out:
            self.held_out = True
            log.warning(
                "the relay %s answered BUSY: another ground station holds it (it joined "
                "while this ground station's link was down, and flies); retrying",
                self.relay,
            )
        if self.sessions != before:
            self.held_out = False
            self.rejoins += 1
            log.warning(
                "nothing heard in session %d for %.1f s: joined the relay %s again (session %d)",
                before,
                _now() - quiet_since,
                self.relay,
                self.sessions,
            )
        return True

    async def join(self, timeout_s: float = HELLO_TIMEOUT_S) -> Session:
        """The handshake: HELLO -> CHALLENGE -> JOIN -> OK; the new session.

        A lost step is retried with a fresh nonce_g every :data:`HELLO_RETRY_S`
        until ``timeout_s``; a BUSY answer for up to :data:`BUSY_RETRY_FOR_S`.
        Raises :class:`RelayBusy` or :class:`LinkError` (one line each).
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        busy_since: float | None = None
        rejects_before = Counter(self.rejects)
        while True:
            now = loop.time()
            if busy_since is not None and now - busy_since >= BUSY_RETRY_FOR_S:
                raise RelayBusy(
                    f"another ground station controls the relay {self.relay} "
                    f"(it answered BUSY for {now - busy_since:.1f} s); "
                    "try again when that ground station is done"
                )
            left = deadline - now if busy_since is None else busy_since + BUSY_RETRY_FOR_S - now
            if left <= 0:
                seen = Counter(self.rejects)
                seen.subtract(rejects_before)
                raise LinkError(hello_diagnosis(str(self.relay), timeout_s, seen))
            answer = await self._join_once(min(HELLO_RETRY_S, left))
            if answer is None:
                continue
            if answer.busy:
                if busy_since is None:
                    busy_since = loop.time()
                    log.info("relay %s is BUSY (another ground station); retrying", self.relay)
                await asyncio.sleep(BUSY_RETRY_S)
                continue
            assert self.session is not None  # made by _on_handshake, the moment OK arrived
            log.info("session %d with relay %s", self.sessions, self.relay)
            return self.session

    def submit(self, msg: Message, timeout: float = REQUEST_TIMEOUT_S) -> asyncio.Future[Message]:
        """Send a request; the future resolves to its response message.

        It fails with :class:`RequestTimeout` after ``timeout`` and with
        :class:`ControllerError` for a non-OK status.
        """
        loop = asyncio.get_running_loop()
        seq = self._next_seq()
        key = ((int(msg.cmd) | RESPONSE_BIT) & 0xFF, seq)
        fut: asyncio.Future[Message] = loop.create_future()
        timer = loop.call_later(timeout, self._expire, key)
        self._pending[key] = _Pending(fut, loop.time(), timer)
        try:
            self._send(msg, seq)
        except BaseException:
            timer.cancel()
            del self._pending[key]
            raise
        self.stats.sent()
        return fut

    def _expire(self, key: tuple[int, int]) -> None:
        p = self._pending.pop(key, None)
        if p is None:
            return
        self.stats.lost()
        if not p.future.done():
            p.future.set_exception(RequestTimeout(f"no response within {key}"))
            p.future.exception()  # mark retrieved: a poller may never await it

    async def request(
        self, msg: Message, timeout_s: float = REQUEST_TIMEOUT_S, retries: int = 0
    ) -> Message:
        """Send ``msg`` and await its response; ``retries`` only for idempotent requests."""
        timeout = timeout_s
        for attempt in range(retries + 1):
            try:
                return await self.submit(msg, timeout)
            except RequestTimeout:
                if attempt == retries:
                    name = Cmd(msg.cmd).name if msg.cmd in Cmd._value2member_map_ else "request"
                    raise RequestTimeout(
                        f"{name}: no response from the controller via {self.relay} "
                        f"({retries + 1} x {timeout:g} s)"
                    ) from None
        raise AssertionError("unreachable")

    async def ask(
        self,
        msg: Message,
        expect: type[R],
        timeout_s: float = REQUEST_TIMEOUT_S,
        retries: int = 0,
    ) -> R:
        """:meth:`request`, its answer typed by the pairing declared in ``shared.messages``.

        ``expect`` must be ``response_type(msg)`` (:data:`shared.messages.RESPONSE_TYPES`);
        any other answer raises :class:`UnexpectedResponse`.
        """
        if response_type(msg) is not expect:
            raise TypeError(f"{type(msg).__name__} is not answered by {expect.__name__}")
        resp = await self.request(msg, timeout_s, retries)
        if not isinstance(resp, expect):
            raise UnexpectedResponse(
                f"unexpected answer {type(resp).__name__}, expected {expect.__name__}"
            )
        return resp

    async def drain(self, timeout_s: float = REQUEST_TIMEOUT_S) -> None:
        """Wait (at most ``timeout_s``) for the requests still in flight to finish."""
        futs = [p.future for p in self._pending.values()]
        if futs:
            await asyncio.wait(futs, timeout=timeout_s)

    # ------------------------------------------------------------------ receiving

    def _on_datagram(self, data: bytes, addr: tuple[Any, ...] | None = None) -> None:
        if datagram_counter(data) == HANDSHAKE_COUNTER:
            self._on_handshake(data, addr)
            return
        session = self.session
        if session is None:
            self.rejects["envelope"] += 1  # nothing but the handshake verifies before it
            return
        try:
            frame_bytes, counter = session.open(data)  # tag (S), direction, replay, stale
        except FrameError as exc:
            self.rejects["envelope" if exc.kind not in _COUNTER_KINDS else str(exc.kind)] += 1
            return
        try:
            frame = decode_frame(frame_bytes)
            msg = from_frame(frame)
        except FrameError as exc:
            self.rejects[str(exc.kind)] += 1
            return
        session.accept(counter)
        self._session_heard = _now()
        if self.listen is not None and addr is not None and addr != self._addr:
            self._follow(addr)
        if isinstance(msg, RelayStatus):
            self.status = msg
            self.status_at = _now()
            self._status_event.set()
            for cb in list(self.status_callbacks):
                cb(msg)
            return
        if not frame.is_response:
            self.rejects[str(RejectKind.UNKNOWN_CMD)] += 1
            return
        p = self._pending.pop((frame.cmd, frame.seq), None)
        if p is None:
            self.rejects["unmatched"] += 1  # late (already timed out) or never asked
            return
        p.timer.cancel()
        self.stats.answered(_now() - p.sent_at)
        if p.future.done():
            return
        if isinstance(msg, ErrorResponse):
            p.future.set_exception(ControllerError(msg.request, msg.error))
            p.future.exception()
        else:
            p.future.set_result(msg)

    def _on_handshake(self, data: bytes, addr: tuple[Any, ...] | None) -> None:
        """Counter 0, sealed with K: CHALLENGE, JOIN's answer, or dial mode's hint."""
        try:
            frame_bytes, _ = self._open_k(data)
            msg = from_frame(decode_frame(frame_bytes))
        except FrameError as exc:
            self.rejects["envelope" if exc.kind in _ENVELOPE_KINDS else str(exc.kind)] += 1
            return
        if isinstance(msg, RelayStatus):
            # Where a relay is, nothing more: never live state (anybody can replay one).
            if (
                self.listen is not None
                and addr is not None
                and addr != self._addr
                and (self._addr is None or _now() - self._session_heard >= REJOIN_AFTER_S)
            ):
                self._follow(addr)  # first pairing, or a quiet session: rejoin there
            else:
                self.rejects["hint"] += 1
            return
        wanted = self._handshake
        if (
            wanted is None
            or wanted[2].done()
            or not isinstance(msg, Challenge if wanted[1] is None else JoinResponse)
            or msg.nonce_g != wanted[0]
            or (wanted[1] is not None and msg.nonce_r != wanted[1])
            or (self._addr is not None and addr is not None and addr != self._addr)
        ):
            self.rejects["unexpected_handshake"] += 1  # a replay, or not ours
            return
        if isinstance(msg, JoinResponse) and not msg.busy:
            # The relay derived S when it answered; so do we, before the next datagram
            # (its first status in the session) is read.
            self.session = Session(
                self._key, msg.nonce_g, msg.nonce_r, Direction.DOWNLINK, max_age_s=self.max_age_s
            )
            self.sessions += 1
            self.status = None
            self.status_at = None
            self._session_heard = _now()
        wanted[2].set_result(msg)

    def _follow(self, addr: tuple[Any, ...]) -> None:
        """Dial mode: an authenticated datagram from ``addr``; make it the relay's address."""
        new = _hostport(addr)
        old, self._addr, self.relay = self.relay, addr, new
        if old is None:
            log.info("relay dialled in from %s (listening on %s)", new, self.listen)
            self._paired.set()
            return
        self.relay_moves += 1
        log.warning("relay address changed %s -> %s (NAT rebinding); following it", old, new)
        if self.on_relay_moved is not None:
            self.on_relay_moved(old, new)

    async def wait_for_relay(self, timeout_s: float = LISTEN_TIMEOUT_S) -> HostPort:
        """Dial mode: wait for the relay's first authenticated RELAY_STATUS; its address.

        Raises :class:`LinkError` (one line) when none arrived within ``timeout_s``.
        """
        if self.listen is None:
            assert self.relay is not None
            return self.relay
        try:
            await asyncio.wait_for(self._paired.wait(), timeout_s)
        except TimeoutError:
            n, bad = sum(self.rejects.values()), self.rejects["envelope"]
            seen = f"{n} datagram(s) dropped ({bad} not authenticated)" if n else "nothing arrived"
            raise LinkError(
                f"no relay dialled in on {self.listen} within {timeout_s:g} s: {seen} "
                "(relay's peer set to this address? same key? UDP port forwarded?)"
            ) from None
        assert self.relay is not None
        return self.relay

    @property
    def status_age(self) -> float | None:
        return None if self.status_at is None else _now() - self.status_at

    @property
    def link_up(self) -> bool:
        age = self.status_age
        return age is not None and age < STATUS_STALE_S

    async def wait_status(self, timeout_s: float) -> RelayStatus | None:
        """The next RELAY_STATUS to arrive, or None after ``timeout_s``."""
        self._status_event.clear()
        try:
            await asyncio.wait_for(self._status_event.wait(), timeout_s)
        except TimeoutError:
            return None
        return self.status

    async def check_link(self, timeout_s: float = HELLO_TIMEOUT_S) -> RelayStatus:
        """Link first: the handshake, then the session's first RELAY_STATUS; refuse a bad link.

        Raises :class:`RelayBusy` when another ground station controls the relay,
        :class:`LinkError` when the relay is silent within ``timeout_s`` or reports its
        serial link to the flight controller down.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        status: RelayStatus | None = None
        if self.session is None:
            await self.join(timeout_s)
            status = self.status  # the relay sends one at once after JOIN OK
        while status is None:
            left = deadline - loop.time()
            if left <= 0:
                raise LinkError(
                    f"relay {self.relay} sent no status in the new session within "
                    f"{timeout_s:g} s (a lossy link?)"
                )
            status = await self.wait_status(min(HELLO_RETRY_S, left))
        if not status.serial_up:
            raise LinkError(
                f"relay {self.relay} reports the serial link to the flight controller is down"
            )
        if status.state == RelayState.FAILSAFE:
            raise LinkError(
                f"relay {self.relay} is in FAILSAFE (a vehicle is landing itself); wait for LANDED"
            )
        return status


_ENVELOPE_KINDS = frozenset(
    {RejectKind.BAD_SIZE, RejectKind.BAD_MAGIC, RejectKind.BAD_LENGTH, RejectKind.BAD_TAG}
)
_COUNTER_KINDS = frozenset({RejectKind.REPLAY, RejectKind.STALE})
