"""The ground station's UDP client: handshake, session, request/response matching, stats.

Layers, bottom up:

* :class:`_Protocol` (asyncio DatagramProtocol) hands every datagram to the client;
* :meth:`LinkClient.check_link` runs the handshake first (PROTOCOL.md sections 5 and 8):
  its rules are the pure :class:`shared.handshake.ClientHandshake` (HELLO(nonce_g,
  version) -> CHALLENGE -> JOIN -> OK or BUSY, each step sealed with the long-term key K
  and counter 0, the version negotiated, a v2 relay answered with v2); the client adds
  the timeouts and retries on loss; a BUSY JOIN is retried for up to twice the relay's
  link timeout, then the client says that another ground station controls the relay.
  Everything after is sealed with the session key S both ways
  (:class:`shared.envelope.Session`);
* :class:`LinkClient` opens every datagram (counter 0: K, handshake answers and dial
  mode's hint; else: S, with the session's replay and freshness rules), decodes the
  frame, and either resolves the pending request keyed on ``(cmd | 0x80, seq)`` (the
  :class:`RequestTable`) or, for a RELAY_STATUS of the session, records the relay's
  state. Junk is counted in :attr:`LinkClient.rejects` and dropped;
* :class:`Rejoiner` (:meth:`LinkClient.keep_session`) joins again when the session goes
  quiet (a relay restart);
* :meth:`LinkClient.submit` returns a future with its own timeout (no task per request,
  so a 10 Hz poller can keep several requests in flight: pipelining);
  :meth:`LinkClient.request` awaits one, with retries for idempotent reads;
* :class:`~groundstation.linkstats.LinkStats` (``client.stats``) keeps round-trip times,
  losses and silences over the last 30 s (:mod:`groundstation.linkstats`).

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
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from groundstation.errors import GroundStationError
from groundstation.linkstats import LinkStats
from shared.defaults import HOLD_TIMEOUT_S, LINK_TIMEOUT_S
from shared.envelope import (
    DEFAULT_MAX_AGE_S,
    HANDSHAKE_COUNTER,
    Direction,
    Opener,
    Session,
    datagram_counter,
)
from shared.frame import FrameError, RejectKind, decode_frame
from shared.handshake import Busy, ClientHandshake, Joined, Reply, Step
from shared.ids import PROTOCOL_V3, PROTOCOL_VERSION, RESPONSE_BIT, Cmd, RelayState, Status
from shared.messages import (
    ErrorResponse,
    Heartbeat,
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
"""No RELAY_STATUS for this long (the relay sends 2 per second) = link lost (v2)."""
SILENCE_MARGIN_S = 1.5
"""v3 sessions: the ground station gives up on a silent relay (no RELAY_STATUS) after the
relay's hold_timeout plus this (its link_timeout, before the hold began, and 1 s for
the last status's age at 2 Hz and its jitter): the relay has landed the vehicle by then."""
REJOIN_AFTER_S = STATUS_STALE_S
"""Nothing of the session heard for this long: the relay may have lost it (a restart);
:meth:`LinkClient.keep_session` then runs the handshake again (a new session)."""
LISTEN_TIMEOUT_S = 30.0
"""Dial mode: how long to wait for the relay's first authenticated RELAY_STATUS."""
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


def cmd_name(cmd: int, unknown: str | None = None) -> str:
    """The command's name (``LIST_PARAM``), or ``unknown`` / its hex id when it has none."""
    try:
        return Cmd(cmd).name
    except ValueError:
        return f"{cmd:#04x}" if unknown is None else unknown


class ControllerError(GroundStationError):
    """The controller (or relay) answered with a non-OK status."""

    def __init__(self, request: int, status: Status) -> None:
        super().__init__(f"{cmd_name(request)} answered {status.name}")
        self.request = request
        self.status = status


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


class RequestTable:
    """Requests awaiting their answer, keyed on ``(cmd | 0x80, seq)`` (PROTOCOL.md 1), and
    the sequence numbers: every datagram of the client gets the next seq not held by a
    pending request (a set lookup, not a scan of the table)."""

    def __init__(self) -> None:
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._held: set[int] = set()
        self._seq = 0

    def __len__(self) -> int:
        return len(self._pending)

    @property
    def last_seq(self) -> int:
        """The sequence number handed out last."""
        return self._seq

    def next_seq(self) -> int:
        if len(self._held) >= SEQ_MODULO:
            raise RuntimeError("no free sequence number")  # 65536 requests in flight
        while True:
            self._seq = (self._seq + 1) % SEQ_MODULO
            if self._seq not in self._held:
                return self._seq

    def add(self, key: tuple[int, int], pending: _Pending) -> None:
        self._pending[key] = pending
        self._held.add(key[1])

    def pop(self, key: tuple[int, int]) -> _Pending | None:
        """The request ``key`` answers (it leaves the table), or None."""
        p = self._pending.pop(key, None)
        if p is not None:
            self._held.discard(key[1])
        return p

    def futures(self) -> list[asyncio.Future[Message]]:
        return [p.future for p in self._pending.values()]

    def cancel_all(self) -> None:
        for key in list(self._pending):
            p = self.pop(key)
            assert p is not None
            p.timer.cancel()
            if not p.future.done():
                p.future.cancel()


class Rejoiner:
    """Joins again by itself when the client's session goes quiet (:meth:`LinkClient.keep_session`).

    When nothing of the session was heard for :attr:`LinkClient.rejoin_after_s` (the relay
    restarted and lost it, or the link is down), one handshake round is tried every
    :data:`HELLO_RETRY_S` until a new session starts. A BUSY answer (another ground
    station took over) is retried the same way, and never overrides that ground station.
    """

    def __init__(self, client: LinkClient) -> None:
        self.client = client
        self.rejoins = 0
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name="link-rejoin")

    def cancel(self) -> None:
        if self._task is not None:
            self._task.cancel()

    async def wait(self) -> None:
        """After :meth:`cancel`: the task has ended."""
        task, self._task = self._task, None
        if task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def _run(self) -> None:
        await Periodic(HELLO_RETRY_S, self.tick, offset_s=HELLO_RETRY_S).run()

    async def tick(self, _k: int = 0) -> bool:
        """One tick: a handshake round when the session went quiet."""
        c = self.client
        if c.session is None or c.in_handshake:
            return True
        if c.quiet_for() < c.rejoin_after_s:
            return True
        before = c.sessions
        quiet_for = c.quiet_for()  # the join below makes the session heard now
        try:
            answer = await c.handshake_round(HELLO_RETRY_S)
        except LinkError:
            return True
        if isinstance(answer, Busy) and not c.held_out:
            c.held_out = True
            log.warning(
                "the relay %s answered BUSY: another ground station holds it (it joined "
                "while this ground station's link was down, and flies); retrying",
                c.relay,
            )
        if c.sessions != before:
            c.held_out = False
            self.rejoins += 1
            log.warning(
                "nothing heard in session %d for %.1f s: joined the relay %s again (session %d)",
                before,
                quiet_for,
                c.relay,
                c.sessions,
            )
        return True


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
        version: int = PROTOCOL_VERSION,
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
        self._hs = ClientHandshake(key, version=version, max_age_s=max_age_s)
        self._round: asyncio.Future[Step] | None = None
        """The handshake round in progress: resolved by its JOIN answer."""
        self._said_v2 = False
        self._transport: asyncio.DatagramTransport | None = None
        self.pending = RequestTable()
        """Requests awaiting their answers, and the sequence numbers."""
        self.stats = LinkStats(_now)
        self.rejects: Counter[str] = Counter()
        self.status: RelayStatus | None = None
        self.status_at: float | None = None
        self.status_callbacks: list[StatusCallback] = []
        self._status_event = asyncio.Event()
        self.setpoints_sent = 0
        self._session_heard = 0.0
        """When a datagram of the current session was last accepted (loop clock)."""
        self._rejoiner = Rejoiner(self)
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
        self._rejoiner.cancel()
        self.pending.cancel_all()
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> LinkClient:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()
        await self._rejoiner.wait()

    # ------------------------------------------------------------------ queries

    @property
    def version(self) -> int | None:
        """The current session's protocol version (None before the handshake)."""
        return None if self.session is None else self.session.version

    @property
    def rejoins(self) -> int:
        """Sessions joined again by :meth:`keep_session` after the session went quiet."""
        return self._rejoiner.rejoins

    @property
    def in_handshake(self) -> bool:
        return self._round is not None

    def quiet_for(self) -> float:
        """Seconds since a datagram of the current session was last accepted."""
        return _now() - self._session_heard

    # ------------------------------------------------------------------ sending

    def _next_seq(self) -> int:
        return self.pending.next_seq()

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

    def send_heartbeat(self) -> int:
        """Send one HEARTBEAT (v3: the supervision of a table played on the relay; never
        answered); returns its seq."""
        seq = self._next_seq()
        self._send(Heartbeat(), seq)
        return seq

    async def handshake_round(self, timeout_s: float) -> Joined | Busy | None:
        """One round of the handshake (fresh nonce_g): joined, BUSY, or None when a step
        had no answer within ``timeout_s``."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Step] = loop.create_future()
        hs = self._hs
        self._round = fut
        try:
            self._sendto(hs.hello(_now(), self._next_seq()))
            while not fut.done():
                left = timeout_s - hs.waited(_now())  # each step (HELLO, JOIN) its own wait
                if left <= 0:
                    return None
                await asyncio.wait([fut], timeout=left)
            step = fut.result()
            return step if isinstance(step, Joined | Busy) else None
        finally:
            self._round = None
            hs.abandon()

    def keep_session(self) -> None:
        """From now on, join again by itself when the session goes quiet (:class:`Rejoiner`).

        A pilot gets the vehicle back after a relay restart (through the relay's
        3-setpoint hysteresis while armed). Requests still pending from the old
        session time out (their answers are never delivered into the new one). The
        task is owned by the client: cancelled by :meth:`close`, awaited by
        ``async with``.
        """
        self._rejoiner.start()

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
            answer = await self.handshake_round(min(HELLO_RETRY_S, left))
            if answer is None:
                continue
            if isinstance(answer, Busy):
                if busy_since is None:
                    busy_since = loop.time()
                    log.info("relay %s is BUSY (another ground station); retrying", self.relay)
                await asyncio.sleep(BUSY_RETRY_S)
                continue
            assert self.session is not None  # made by _on_handshake, the moment OK arrived
            log.info(
                "session %d (v%d) with relay %s", self.sessions, self.session.version, self.relay
            )
            if self._hs.fell_back and not self._said_v2:
                self._said_v2 = True
                log.warning(
                    "relay %s speaks protocol v2 only: link loss is one stage there "
                    "(FAILSAFE after its link_timeout), tables are streamed row by row",
                    self.relay,
                )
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
        self.pending.add(key, _Pending(fut, loop.time(), timer))
        try:
            self._send(msg, seq)
        except BaseException:
            timer.cancel()
            self.pending.pop(key)
            raise
        self.stats.sent()
        return fut

    def _expire(self, key: tuple[int, int]) -> None:
        p = self.pending.pop(key)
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
                    name = cmd_name(msg.cmd, "request")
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
        futs = self.pending.futures()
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
        self.stats.heard()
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
        p = self.pending.pop((frame.cmd, frame.seq))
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
                and (self._addr is None or self.quiet_for() >= self.rejoin_after_s)
            ):
                self._follow(addr)  # first pairing, or a quiet session: rejoin there
            else:
                self.rejects["hint"] += 1
            return
        fut = self._round
        step = None
        ours = self._addr is None or addr is None or addr == self._addr
        if fut is not None and not fut.done() and ours:
            step = self._hs.answer(msg, _now(), self._next_seq())
        if step is None:
            self.rejects["unexpected_handshake"] += 1  # a replay, or not ours
            return
        assert fut is not None
        if isinstance(step, Reply):
            self._sendto(step.datagram)  # the JOIN, at once
            return
        if isinstance(step, Joined):
            # The relay derived S when it answered; so do we, before the next datagram
            # (its first status in the session) is read.
            self.session = step.session
            self.sessions += 1
            self.status = None
            self.status_at = None
            self._session_heard = _now()
        fut.set_result(step)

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
        """A RELAY_STATUS within :data:`STATUS_STALE_S` (what the progress line shows)."""
        age = self.status_age
        return age is not None and age < STATUS_STALE_S

    @property
    def hold_timeout_s(self) -> float:
        """The relay's hold_timeout (v3 statuses report it; the default until one did)."""
        st = self.status
        if st is None or st.hold is None:
            return HOLD_TIMEOUT_S
        return st.hold.hold_timeout_ms / 1000.0

    @property
    def silence_limit_s(self) -> float:
        """No RELAY_STATUS for this long = the link is lost for good: v2
        :data:`STATUS_STALE_S`; v3 the relay's hold_timeout + :data:`SILENCE_MARGIN_S`
        (a hold shorter than that is ridden through, PROTOCOL.md 8)."""
        if self.version is None or self.version < PROTOCOL_V3:
            return STATUS_STALE_S
        return self.hold_timeout_s + SILENCE_MARGIN_S

    @property
    def rejoin_after_s(self) -> float:
        """A session quiet this long is joined again (:class:`Rejoiner`): v2
        :data:`REJOIN_AFTER_S`; v3 :attr:`silence_limit_s`, as a new session would take the
        relay over in the middle of a hold and stop a table it plays (PROTOCOL.md 8)."""
        if self.version is None or self.version < PROTOCOL_V3:
            return REJOIN_AFTER_S
        return max(REJOIN_AFTER_S, self.silence_limit_s)

    @property
    def link_lost(self) -> bool:
        """No RELAY_STATUS for :attr:`silence_limit_s` (a table flight aborts on it)."""
        age = self.status_age
        if age is None:  # none yet in this session (a rejoin): as quiet as the session
            return self.quiet_for() >= self.silence_limit_s
        return age >= self.silence_limit_s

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
