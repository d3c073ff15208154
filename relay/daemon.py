"""The relay itself: UDP <-> serial forwarding, watchdog driver, status, readiness.

One event loop; every task is a child of the one :class:`asyncio.TaskGroup` of
:meth:`Relay.serve` and is cancelled on shutdown; a task that crashes is logged by name and
shuts the relay down (exit status 1: the controller's own watchdog then lands an armed
vehicle, PROTOCOL.md 7).
Uplink path of a datagram (cheapest checks first, so junk costs little)::

    counter field 0 -> handshake (k = K): HELLO -> CHALLENGE; JOIN -> OK (new session) or BUSY
    else, no session -> dropped (no_session)
    else size, magic, length field, HMAC tag with the session key S (shared.envelope.Session)
    -> counter above the session's highest (replay), not stale (d > d_min + max_age)
    -> frame crc (decode_frame) -> typed message (from_frame) -> request, not response
    -> accepted: the session's address and time are updated
    -> relay-level: consumed;  SETPOINT: through the watchdog;  else: to serial

The session rules (challenges, one session at a time, BUSY) are the pure
:class:`relay.sessions.Gate`; this module feeds it datagrams and the clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import socket
import time
from collections import Counter
from collections.abc import Callable, Coroutine
from typing import Any

from aiohttp import web

from relay.backend import make_backend
from relay.config import RelayConfig
from relay.metrics import Metrics, render
from relay.notify import Notifier, watchdog_period_s
from relay.player import Player, Upload, UploadError
from relay.sessions import Gate, RelaySession
from relay.watchdog import Watchdog, WatchdogConfig
from shared.envelope import (
    HANDSHAKE_COUNTER,
    MAX_DATAGRAM_BYTES,
    Direction,
    Opener,
    datagram_counter,
    seal_handshake,
)
from shared.frame import Frame, FrameError, RejectKind, decode_frame, encode_frame
from shared.httplog import http_logger
from shared.ids import (
    PROTOCOL_V3,
    RESPONSE_BIT,
    V3_CMDS,
    Cmd,
    PlayerState,
    RelayState,
    Status,
    is_relay_level,
)
from shared.messages import (
    NO_ROW,
    RELAY_ANSWERED,
    Ack,
    Challenge,
    ErrorResponse,
    Heartbeat,
    Hello,
    Join,
    JoinResponse,
    Message,
    RelayStatus,
    Setpoint,
    StatusV3,
    TableChunk,
    TableChunkResponse,
    TableLoad,
    TableStart,
    TableStartResponse,
    encode,
    from_frame,
)
from shared.models import HostPort
from shared.onboard_table import MAX_TABLE_BYTES
from shared.schedule import Periodic

log = logging.getLogger("relay")

STATUS_RATE_HZ = 2.0
STATUS_PERIOD_S = 1.0 / STATUS_RATE_HZ
REJECT_LOG_INTERVAL_S = 5.0
"""At most one warning line about rejected datagrams per this many seconds."""
NETWORK_TIMEOUT_S = 2.0
UDP_RCVBUF_BYTES = 1 << 20
UDP_BATCH = 64
"""Datagrams read per wake-up of the event loop, at most (then other work gets a turn)."""
U32 = 0xFFFFFFFF

Addr = tuple[Any, ...]

_HANDSHAKE_MSGS = (Hello, Join)
MAX_OUTSTANDING_REQUESTS = 256
"""Requests of the current session awaiting the controller's answer, at most (oldest go)."""

# Relay-specific reject reasons (besides shared.frame.RejectKind).
REJECT_RESPONSE = "unexpected_response"
REJECT_NO_SESSION = "no_session"
"""A session datagram (counter != 0) while the relay has no session."""
REJECT_NOT_HANDSHAKE = "not_handshake"
"""Sealed with K and counter 0, but not a HELLO or a JOIN (e.g. a reflected status)."""
REJECT_HANDSHAKE_IN_SESSION = "handshake_in_session"
"""A HELLO or JOIN sealed with the session key: handshakes use K."""
REJECT_UNKNOWN_CHALLENGE = "unknown_challenge"
"""A JOIN whose nonce_r is not outstanding (replayed, expired, evicted or forged)."""
REJECT_CHALLENGE_RATE = "challenge_rate"
"""A HELLO beyond its source address's budget (20 a second) or everybody's (2,000)."""


class Relay:
    def __init__(self, cfg: RelayConfig, key: bytes | None, notifier: Notifier) -> None:
        self.cfg = cfg
        self.key = key
        self._open_k = Opener(key, Direction.UPLINK).open if key is not None else None
        self.gate: Gate | None = None
        """Sessions (None with --insecure: bare frames, no sessions)."""
        if key is not None:
            self.gate = Gate(key, cfg.link_timeout, cfg.max_age)
        self.notifier = notifier
        self.metrics = Metrics()
        self.loop = asyncio.get_running_loop()
        self.started = self.loop.time()
        self.wd = Watchdog(
            WatchdogConfig(
                cfg.link_timeout,
                cfg.failsafe_power,
                cfg.failsafe_duration,
                hold_timeout_s=cfg.hold_timeout,
            ),
            self.started,
        )
        self.backend = make_backend(  # the controller side (relay.backend): serial or MSP
            cfg,
            on_frames=self._on_serial_frames,
            on_state=self._on_serial_state,
            on_written=self._on_written,
        )
        self.metrics.serial_rx_rejected = self.backend.decoder.rejects
        self.metrics.serial_tx_dropped = self.backend.dropped
        self.reply_addr: Addr | None = None
        """--insecure only: where the last datagram came from (no sessions)."""
        self.peer: Addr | None = None
        self.udp: socket.socket | None = None
        self._session_sock: _SessionSocket | None = None
        """The current session's own socket (see _SessionSocket), None without one."""
        self.listen_addr = ""
        self.http_addr = ""
        self._runner: web.AppRunner | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._group: asyncio.TaskGroup | None = None
        """The task group of :meth:`serve` that owns every task."""
        self._wd_timer: asyncio.TimerHandle | None = None
        self.upload: Upload | None = None
        """v3: the table being uploaded in the current session."""
        self.player: Player | None = None
        """v3: the table playing (or last played) on the relay."""
        self._player_timer: asyncio.TimerHandle | None = None
        self.stop = asyncio.Event()
        self.failed = False
        """True when a task died of an unexpected error (the exit status is then 1)."""
        self._pending_rejects: Counter[str] = Counter()
        self._last_reject_log = -math.inf
        self._status_seq = 0

    # ================================================================ start / stop

    async def start(self) -> None:
        """Bind sockets (raises OSError), then report READY and start the tasks."""
        host, port = self.cfg.listen.pair
        infos = await self._resolve("listen", host, port, socket.AF_UNSPEC, socket.AI_PASSIVE)
        family, _, _, _, bind_addr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            sock.setblocking(False)
            # Room for a burst (best effort: the kernel caps it at net.core.rmem_max).
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
            if self.gate is not None and hasattr(socket, "SO_REUSEPORT"):
                # The session's own socket shares the port (_SessionSocket); a probe
                # without SO_REUSEPORT first, so a port in use is still refused.
                bind_addr = _probe_bind(family, bind_addr)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind(bind_addr)
        except OSError as exc:
            sock.close()
            raise OSError(f"listen: cannot bind UDP {self.cfg.listen}: {_why(exc)}") from None
        self.udp = sock
        self.loop.add_reader(sock.fileno(), self._udp_readable)
        sockname = sock.getsockname()
        self.listen_addr = str(HostPort(host=sockname[0], port=sockname[1]))
        if self.cfg.peer is not None:
            infos = await self._resolve("peer", *self.cfg.peer.pair, family, 0)
            self.peer = infos[0][4]
        if self.cfg.http is not None:
            await self._start_http()
        c = self.cfg
        log.info(
            "settings: %s controller on serial %s at %d baud, link_timeout %g s, "
            "hold_timeout %g s (v3 sessions), "
            "failsafe_power %g, failsafe_duration %g s, max_age %g s",
            c.fc,
            c.serial,
            c.baud,
            c.link_timeout,
            c.hold_timeout,
            c.failsafe_power,
            c.failsafe_duration,
            c.max_age,
        )
        log.info("listening on %s", self.listen_addr)
        if self.cfg.insecure:
            log.warning(
                "INSECURE: accepting and sending bare frames without authentication "
                "(bench use only; never fly like this)"
            )
        if self.peer is not None:
            log.info("dial mode: sending RELAY_STATUS to %s", self.cfg.peer)
        ready = ["READY=1", f"STATUS=listening on {self.listen_addr}"]
        ready.append(f"QUADLINK_LISTEN={self.listen_addr}")
        if self.http_addr:
            ready.append(f"QUADLINK_HTTP={self.http_addr}")
        self.notifier.send(*ready)
        self._spawn(self.backend.run(), "serial")
        self._spawn(self._status_loop(), "status")
        period = watchdog_period_s()
        if period is not None:
            self._spawn(self._notify_watchdog_loop(period), "sd-watchdog")

    async def _resolve(
        self, setting: str, host: str, port: int, family: int, flags: int
    ) -> list[tuple[Any, ...]]:
        try:
            infos = await asyncio.wait_for(
                self.loop.getaddrinfo(
                    host, port, type=socket.SOCK_DGRAM, family=family, flags=flags
                ),
                NETWORK_TIMEOUT_S,
            )
        except (OSError, TimeoutError) as exc:
            why = getattr(exc, "strerror", None) or "no answer"
            raise OSError(f"{setting}: cannot resolve {host}: {why}") from None
        if not infos:
            raise OSError(f"{setting}: cannot resolve {host}")
        return list(infos)

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        """A task of :meth:`serve`'s group; one that crashes is logged and stops the relay."""

        async def guarded() -> None:
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("task %s failed; shutting down", name)
                self.failed = True
                self.stop.set()

        if self._group is None:
            coro.close()
            raise RuntimeError("Relay tasks run inside Relay.serve()")
        self._tasks.append(self._group.create_task(guarded(), name=name))

    async def serve(self) -> None:
        """Start (raises OSError), run until :attr:`stop` is set, shut down.

        Every task is a child of one :class:`asyncio.TaskGroup`: when ``stop`` is set they
        are cancelled, and none outlives this call.
        """
        try:
            async with asyncio.TaskGroup() as group:
                self._group = group
                try:
                    await self.start()
                    await self.stop.wait()
                finally:
                    for task in self._tasks:
                        task.cancel()
        except BaseExceptionGroup as errors:
            raise errors.exceptions[0] from None  # start()'s OSError (tasks never raise)
        finally:
            self._group = None
            await self.shutdown()

    async def shutdown(self) -> None:
        """STOPPING=1, cancel every task, close serial and sockets."""
        self.notifier.send("STOPPING=1")
        if self._wd_timer is not None:
            self._wd_timer.cancel()
            self._wd_timer = None
        if self._player_timer is not None:
            self._player_timer.cancel()
            self._player_timer = None
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self.backend.close()
        if self._session_sock is not None:
            self._session_sock.close(self.loop)
            self._session_sock = None
        if self.udp is not None:
            self.loop.remove_reader(self.udp.fileno())
            self.udp.close()
            self.udp = None
        if self._runner is not None:
            with contextlib.suppress(asyncio.TimeoutError, OSError):
                await asyncio.wait_for(self._runner.cleanup(), 0.5)
        await asyncio.sleep(0)  # let transports finish closing
        if self.listen_addr:
            log.info("stopped")

    # ================================================================ uplink

    def _udp_readable(self) -> None:
        """Read what is waiting, up to a batch per wake-up (one syscall per datagram,
        into a right-sized buffer: asyncio's transport asks for 256 KiB each time)."""
        sock = self.udp
        for _ in range(UDP_BATCH):
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                log.debug("udp receive: %s", exc)
                return
            self.on_datagram(data, addr)

    def _session_readable(self) -> None:
        """The session's own socket (connected to its ground station's address): read
        first and apart from the main socket's queue, so a flood there never costs the
        session a datagram (the kernel drops from a full queue, whichever it is)."""
        ss = self._session_sock
        for _ in range(UDP_BATCH):
            if ss is None or ss.sock is None:
                return
            try:
                data, addr = ss.sock.recvfrom(MAX_DATAGRAM_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP port unreachable from the peer
                log.debug("udp receive (session socket): %s", exc)
                return
            self.on_datagram(data, addr)
            ss = self._session_sock

    def _follow_session(self) -> None:
        """Keep the session socket connected to where the current session is heard from
        (a new session, a NAT rebinding); none without a session."""
        gate = self.gate
        cur = gate.current if gate is not None else None
        want = None if cur is None else cur.addr
        ss = self._session_sock
        if ss is not None and ss.peer == want:
            return
        if ss is not None:
            ss.close(self.loop)
            self._session_sock = None
        if want is None or self.udp is None:
            return
        try:
            self._session_sock = _SessionSocket.open(self.udp, want)
        except OSError as exc:  # no share of the port: the main socket gets everything
            log.debug("session socket for %s: %s", _fmt(want), exc)
            return
        assert self._session_sock.sock is not None
        self.loop.add_reader(self._session_sock.sock.fileno(), self._session_readable)

    def on_datagram(self, data: bytes, addr: Addr) -> None:
        """One datagram, start to end (the hot path: kept flat and short).

        The serial write comes as early as the checks allow; the bookkeeping that
        is not needed to decide (watchdog timer, latency histogram) runs after it
        (see SerialLink._write_now on why that matters)."""
        t_in = time.perf_counter()
        gate = self.gate
        cur: RelaySession | None = None
        try:
            if gate is None:
                frame_bytes = data
                counter = 0
            else:
                counter_field = datagram_counter(data)
                if counter_field == HANDSHAKE_COUNTER:
                    self._on_handshake(data, addr)
                    return
                cur = gate.current
                if cur is None:
                    self._reject(
                        RejectKind.BAD_SIZE if counter_field is None else REJECT_NO_SESSION
                    )
                    return
                frame_bytes, counter = cur.session.open(data)  # tag, replay, stale
            frame = decode_frame(frame_bytes)
            msg = from_frame(frame)
            if type(msg) is Setpoint and msg.hold:  # HOLD is relay -> controller only
                raise FrameError(RejectKind.BAD_VALUE, "HOLD setpoint from the ground station")
        except FrameError as exc:
            self._reject(exc.kind)
            return
        if frame.cmd & RESPONSE_BIT:
            self._reject(REJECT_RESPONSE)
            return
        if frame.cmd in V3_CMDS and (cur is None or cur.version < PROTOCOL_V3):
            self._reject(RejectKind.UNKNOWN_CMD)  # what a v2 relay does with them
            return
        now = self.loop.time()
        if type(msg) is Setpoint:
            # the write first, the bookkeeping after it (nothing else runs in between):
            # measured, every line before the write is latency (docs/PERFORMANCE.md)
            if self.player is not None and self.player.playing:
                self._stop_player("a setpoint of the ground station took over")
            if self.wd.setpoint(msg, now) is None:
                self.metrics.setpoints_held += 1
            else:
                self.backend.send(frame_bytes, setpoint=True, t_in=t_in)
            self._accepted(cur, counter, addr, now)
            if cur is not None:
                cur.setpoints += 1
        else:
            if cur is not None and isinstance(msg, _HANDSHAKE_MSGS):
                self._reject(REJECT_HANDSHAKE_IN_SESSION)
                return
            self._accepted(cur, counter, addr, now)
            if type(msg) is Heartbeat:
                if cur is not None:
                    cur.setpoints += 1  # it supervises a table: it flies
                self.wd.heartbeat(now)
            else:
                self.wd.heard(now)
            if is_relay_level(frame.cmd):
                self.metrics.relay_commands[_cmd_name(frame.cmd)] += 1
                if cur is None and isinstance(msg, Hello):
                    self._send_status(addr)  # --insecure: no handshake, a status at once
                elif cur is not None and frame.cmd in RELAY_ANSWERED:
                    self._send_down(encode(self._table_request(msg, now), frame.seq), addr)
            else:
                if cur is not None:
                    out = cur.outstanding
                    out[((frame.cmd | RESPONSE_BIT) & 0xFF, frame.seq)] = now
                    if len(out) > MAX_OUTSTANDING_REQUESTS:
                        del out[next(iter(out))]
                self.backend.send(frame_bytes, t_in=t_in)
        self._take_events()
        self._arm_watchdog()

    def _accepted(self, cur: RelaySession | None, counter: int, addr: Addr, now: float) -> None:
        """An accepted datagram's bookkeeping: its counter used, its address heard (a NAT
        rebinding: the session socket follows), counted; --insecure: replies go there."""
        self.metrics.rx_accepted += 1
        if cur is None:
            self.reply_addr = addr
            return
        cur.session.accept(counter)
        gate = self.gate
        assert gate is not None
        gate.heard(addr, now)
        if addr != cur.addr:
            self._follow_session()

    def _on_handshake(self, data: bytes, addr: Addr) -> None:
        """A datagram with counter 0: HELLO or JOIN sealed with K (PROTOCOL.md section 5)."""
        gate = self.gate
        assert gate is not None and self._open_k is not None
        now = self.loop.time()
        if data[6] == Cmd.HELLO and not gate.challenges.can_issue(addr, now):
            # Beyond this address's budget (or everybody's): dropped before the HMAC,
            # so a flood of replayed HELLOs costs less than any other junk. Only
            # genuine HELLOs (checked tags) count towards a budget, so forged ones
            # cannot use it up (relay.sessions.Challenges).
            self._reject(REJECT_CHALLENGE_RATE)
            return
        try:
            frame_bytes, _ = self._open_k(data)
            frame = decode_frame(frame_bytes)
            msg = from_frame(frame)
        except FrameError as exc:
            self._reject(exc.kind)
            return
        if isinstance(msg, Hello):
            version = msg.session_version()
            nonce_r = gate.hello(msg.nonce_g, now, addr, version)
            if nonce_r is None:
                self._reject(REJECT_CHALLENGE_RATE)
                return
            self.metrics.relay_commands["hello"] += 1
            # the session's version is echoed only when asked: a v2 HELLO gets v2 bytes
            echo = None if msg.version is None else version
            self._send_handshake(Challenge(msg.nonce_g, nonce_r, echo), frame.seq, addr)
            return
        if not isinstance(msg, Join):
            self._reject(REJECT_RESPONSE if frame.cmd & RESPONSE_BIT else REJECT_NOT_HANDSHAKE)
            return
        if self.wd.deadline() <= now:
            self._watchdog_poll()  # a takeover sees the watchdog's state as of now
        old = gate.current
        joined = gate.join(msg.nonce_g, msg.nonce_r, addr, now, vehicle_armed=self.wd.armed)
        if joined is None:
            self._reject(REJECT_UNKNOWN_CHALLENGE)
            return
        self.metrics.relay_commands["join"] += 1
        reply = JoinResponse(msg.nonce_g, msg.nonce_r, busy=not joined)
        self._send_handshake(reply, frame.seq, addr)
        if not joined:
            self.metrics.joins_busy += 1
            assert old is not None
            log.info(
                "JOIN from %s answered BUSY: session %d (%s) is active, %s",
                _fmt(addr),
                old.number,
                _fmt(old.addr),
                f"flying ({old.setpoints} setpoints)" if old.setpoints else "requests only",
            )
            return
        cur = gate.current
        assert cur is not None
        self._follow_session()
        self.metrics.sessions += 1
        if old is None:
            log.info("session %d (v%d) started by %s", cur.number, cur.version, _fmt(addr))
        else:
            quiet = now - old.last_accepted
            log.warning(
                "session %d (v%d) started by %s, replacing session %d (%s, %s)%s",
                cur.number,
                cur.version,
                _fmt(addr),
                old.number,
                _fmt(old.addr),
                f"silent for {quiet:.2f} s"
                if quiet >= gate.link_timeout_s
                else "never sent a setpoint while the vehicle is armed",
                "; control returns after 3 setpoints" if self.wd.armed else "",
            )
        self.metrics.rx_accepted += 1
        self.upload = None  # a table belongs to the session that uploaded it
        self._stop_player(f"session {cur.number} took over")
        sp = self.wd.set_two_stage(cur.version >= PROTOCOL_V3, now)  # the session's rules
        if sp is not None:
            self._write_own(sp)
        self.wd.heard(now)
        self._take_events()
        self._arm_watchdog()
        self._send_status(addr)  # the new session's first sealed datagram: link check

    # ================================================================ tables (v3)

    def _table_request(self, msg: Message, now: float) -> Message:
        """TABLE_LOAD, TABLE_CHUNK, TABLE_START of a v3 session: the relay's answer."""
        playing = self.player is not None and self.player.playing
        if isinstance(msg, TableLoad):
            if playing:
                return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
            if not 1 <= msg.size <= MAX_TABLE_BYTES:
                return ErrorResponse(msg.cmd, Status.OUT_OF_RANGE)
            self.upload = Upload(msg.size, msg.digest)
            log.info("table upload: %d bytes announced", msg.size)
            return Ack(Cmd.TABLE_LOAD)
        up = self.upload
        if isinstance(msg, TableChunk):
            if up is None or playing:
                return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
            return TableChunkResponse(up.chunk(msg.offset, msg.data))
        assert isinstance(msg, TableStart)
        if up is None or playing or not up.complete:
            return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
        try:
            rows = up.rows(msg.digest)
        except UploadError as exc:
            log.warning("table refused: %s", exc)
            self.upload = None
            return ErrorResponse(msg.cmd, Status.BAD_ARGS)
        if not (self.wd.armed and self.wd.state == RelayState.LINKED and self.wd.two_stage):
            log.warning("table refused: not armed and linked in a v3 session")
            return ErrorResponse(msg.cmd, Status.NOT_ALLOWED)
        self.player = Player(rows, now)
        self.upload = None  # consumed: a new table needs a new upload
        self.wd.start_playback(now)
        log.info(
            "table: playing %d rows (%.1f s), %d chunks ignored on the way",
            len(rows),
            self.player.duration_s,
            up.ignored,
        )
        self._player_poll()
        return TableStartResponse(len(rows), round(self.player.duration_s * 1000))

    def _player_poll(self) -> None:
        """Timer callback at the player's deadline: write its row, re-arm."""
        self._player_timer = None
        p = self.player
        if p is None or not p.active:
            return
        frame = p.poll(self.loop.time())
        if frame is not None:
            self.metrics.failsafe_frames += 1
            self.backend.send(frame, setpoint=True)
            if p.setpoint is not None:
                self.wd.played(p.setpoint)
        if not p.active:
            self.wd.stop_playback()
            log.info("table: %s", p.state.name.lower())
            return
        self._player_timer = self.loop.call_at(p.deadline(), self._player_poll)

    def _stop_player(self, why: str) -> None:
        p = self.player
        if p is None or not p.playing:
            return
        p.stop(why)
        self.wd.stop_playback()
        if self._player_timer is not None:
            self._player_timer.cancel()
            self._player_timer = None
        log.warning("table stopped at row %s: %s", "-" if p.row is None else p.row + 1, why)

    def _reject(self, kind: str) -> None:
        self.metrics.rx_rejected[str(kind)] += 1
        self._pending_rejects[str(kind)] += 1
        if self.loop.time() - self._last_reject_log >= REJECT_LOG_INTERVAL_S:
            self._log_rejects()

    def _log_rejects(self) -> None:
        if not self._pending_rejects:
            return
        summary = ", ".join(f"{k}={v}" for k, v in sorted(self._pending_rejects.items()))
        first = self._last_reject_log == -math.inf
        log.warning(
            "rejected datagrams%s: %s",
            "" if first else f" in the last {REJECT_LOG_INTERVAL_S:g} s or more",
            summary,
        )
        self._pending_rejects.clear()
        self._last_reject_log = self.loop.time()

    def _on_written(self, t_in: float | None) -> None:
        self.metrics.serial_tx_frames += 1
        if t_in is not None:
            self.metrics.latency.observe(time.perf_counter() - t_in)

    # ================================================================ downlink

    def _on_serial_frames(self, frames: list[Frame]) -> None:
        for frame in frames:
            self.metrics.serial_rx_frames += 1
            if is_relay_level(frame.cmd):
                # A controller never produces relay-level frames; do not let one
                # pose as the relay's own status.
                self.metrics.downlink_dropped += 1
                continue
            if self.gate is None:
                addr = self.reply_addr or self.peer
            else:
                cur = self.gate.current
                # Only the session that asked gets the answer: never another ground
                # station's reply, never one from before a takeover.
                if cur is None or cur.outstanding.pop((frame.cmd, frame.seq), None) is None:
                    self.metrics.downlink_unmatched += 1
                    continue
                addr = cur.addr
            if addr is None:
                self.metrics.downlink_dropped += 1
                continue
            self._send_down(encode_frame(frame), addr)
            self.metrics.downlink_frames += 1

    def _send_down(self, frame_bytes: bytes, addr: Addr) -> None:
        """To the session's ground station, sealed with S (bare with --insecure)."""
        cur = self.gate.current if self.gate is not None else None
        self._sendto(frame_bytes if cur is None else cur.session.seal(frame_bytes), addr)

    def _send_handshake(self, msg: Message, seq: int, addr: Addr) -> None:
        """Sealed with K and counter 0 (CHALLENGE, the JOIN answer, dial-mode status)."""
        assert self.key is not None
        self._sendto(seal_handshake(self.key, Direction.DOWNLINK, encode(msg, seq)), addr)

    def _sendto(self, data: bytes, addr: Addr) -> None:
        if self.udp is None:
            return
        try:
            self.udp.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.metrics.downlink_dropped += 1  # a full socket buffer: drop, never wait
        except OSError as exc:
            self.metrics.downlink_dropped += 1
            log.debug("udp send to %s: %s", addr, exc)

    def _on_serial_state(self, up: bool) -> None:
        self.metrics.serial_opens = self.backend.opens
        self.notifier.send(f"STATUS={self._status_text(up)}")

    # ================================================================ status

    def status_message(self, v3: bool = False) -> RelayStatus:
        """The RELAY_STATUS: the v2 form (26 bytes, states 0..3) unless ``v3`` (PROTOCOL.md
        8: HOLD, and the hold report appended)."""
        m = self.metrics
        now = self.loop.time()
        state = self.wd.state
        hold: StatusV3 | None = None
        if v3:
            p = self.player
            player = PlayerState.NONE if p is None else p.state
            if self.upload is not None and (p is None or not p.playing):
                player = PlayerState.LOADED if self.upload.complete else PlayerState.LOADING
            hold = StatusV3(
                hold_count=self.wd.hold_count & U32,
                hold_ms=min(round(self.wd.hold_s(now) * 1000), U32),
                hold_timeout_ms=round(self.cfg.hold_timeout * 1000),
                player=int(player),
                row=NO_ROW if p is None or p.row is None else p.row,
            )
        elif state == RelayState.HOLD:
            state = RelayState.FAILSAFE  # only a pre-session hint: the v2 word for it
        return RelayStatus(
            state=state,
            serial_up=self.backend.up,
            uptime_ms=int((now - self.started) * 1000) & U32,
            rx_accepted=m.rx_accepted & U32,
            rx_rejected=m.rx_rejected_total & U32,
            serial_tx_frames=m.serial_tx_frames & U32,
            serial_rx_frames=m.serial_rx_frames & U32,
            failsafe_count=self.wd.failsafe_count & U32,
            hold=hold,
        )

    def _send_status(self, addr: Addr, handshake: bool = False) -> None:
        """A RELAY_STATUS in the current session (``handshake``: sealed with K, counter 0:
        dial mode's pre-session hint of where the relay is)."""
        self._status_seq = (self._status_seq + 1) & 0xFFFF
        if handshake:
            self._send_handshake(self.status_message(), self._status_seq, addr)
        else:
            cur = self.gate.current if self.gate is not None else None
            v3 = cur is not None and cur.version >= PROTOCOL_V3
            self._send_down(encode(self.status_message(v3), self._status_seq), addr)
        self.metrics.status_sent += 1

    def _status_targets(self) -> list[tuple[Addr, bool]]:
        """Where this period's RELAY_STATUS goes, and whether as a pre-session hint.

        The session's ground station, at the address it was last heard from. In dial
        mode also the peer, sealed with K, while no session holds the relay (none, or
        the current one silent for link_timeout, so a JOIN would be answered OK).
        """
        if self.gate is None:
            out = [] if self.reply_addr is None else [(self.reply_addr, False)]
            if self.peer is not None and self.peer != self.reply_addr:
                out.append((self.peer, False))
            return out
        cur = self.gate.current
        out = [] if cur is None else [(cur.addr, False)]
        if self.peer is not None and (
            cur is None or self.loop.time() - cur.last_accepted >= self.cfg.link_timeout
        ):
            out.append((self.peer, True))
        return out

    def _status_text(self, up: bool | None = None) -> str:
        up = self.backend.up if up is None else up
        return (
            f"{self.wd.state.name} serial={'up' if up else 'down'} "
            f"accepted={self.metrics.rx_accepted} rejected={self.metrics.rx_rejected_total}"
        )

    async def _status_loop(self) -> None:
        """RELAY_STATUS every STATUS_PERIOD_S from one period after the start (no burst)."""

        def tick(_k: int) -> bool:
            for addr, hint in self._status_targets():
                self._send_status(addr, hint)
            if self.loop.time() - self._last_reject_log >= REJECT_LOG_INTERVAL_S:
                self._log_rejects()
            return True

        await Periodic(STATUS_PERIOD_S, tick, offset_s=STATUS_PERIOD_S).run()

    # ================================================================ watchdog

    def _watchdog_poll(self) -> None:
        """Timer callback at the watchdog's deadline: poll, write what it says, re-arm.

        What the session's own socket holds is read first: after a stall of the relay
        (a busy CPU) the loop may run a due timer before it looks at the sockets again,
        and a setpoint that has arrived must not be judged missing."""
        self._wd_timer = None
        if self._session_sock is not None:
            self._session_readable()
        sp = self.wd.poll(self.loop.time())
        if self.wd.state in (RelayState.FAILSAFE, RelayState.LANDED):
            self._stop_player("supervision lost: no heartbeat for the whole hold")
        self._take_events()
        if sp is not None:
            self._write_own(sp)
        self._arm_watchdog()

    def _write_own(self, sp: Setpoint) -> None:
        """A setpoint of the relay's own (HOLD, FAILSAFE, the disarm) to the controller."""
        self.metrics.failsafe_frames += 1
        self.backend.send(encode(sp), setpoint=True)

    def _arm_watchdog(self) -> None:
        """Make sure a timer fires at the watchdog's deadline (an earlier one re-arms it).

        A later deadline (the usual case: a new SETPOINT) needs no work: the timer
        fires early, polls (nothing to do) and re-arms, so the hot path stays cheap.
        """
        deadline = self.wd.deadline()
        if self._wd_timer is not None:
            if self._wd_timer.when() <= deadline:
                return
            self._wd_timer.cancel()
            self._wd_timer = None
        if not math.isinf(deadline) and not self.stop.is_set():
            self._wd_timer = self.loop.call_at(deadline, self._watchdog_poll)

    def _take_events(self) -> None:
        if not self.wd.events:
            return
        for ev in self.wd.events:
            extra = ""
            if ev.new == RelayState.FAILSAFE:
                fs = self.wd.failsafe_setpoint
                extra = f" (power {fs.power:.2f}, heading {fs.angle_z:.1f} deg)"
            elif ev.new == RelayState.HOLD:
                hs = self.wd.hold_setpoint
                extra = (
                    f" (level, power {hs.power:.2f}, heading {hs.angle_z:.1f} deg; "
                    f"FAILSAFE in {self.cfg.hold_timeout:g} s)"
                )
            log.info("state %s -> %s: %s%s", ev.old.name, ev.new.name, ev.reason, extra)
        self.wd.events.clear()
        self.notifier.send(f"STATUS={self._status_text()}")

    async def _notify_watchdog_loop(self, period: float) -> None:
        def tick(_k: int) -> bool:
            self.notifier.send("WATCHDOG=1")
            return True

        await Periodic(period, tick).run()

    # ================================================================ http

    async def _start_http(self) -> None:
        assert self.cfg.http is not None
        app = web.Application()
        app.router.add_get("/healthz", self._healthz)
        app.router.add_get("/metrics", self._metrics)
        log_ = http_logger("relay.http")  # a bad request is one line, not a traceback
        runner = web.AppRunner(
            app, access_log=None, handle_signals=False, shutdown_timeout=0.2, logger=log_
        )
        await runner.setup()
        host, port = self.cfg.http.pair
        site = web.TCPSite(runner, host, port, shutdown_timeout=0.2)
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise OSError(f"http: cannot bind {self.cfg.http}: {_why(exc)}") from None
        self._runner = runner
        server = site._server
        socks = getattr(server, "sockets", None) or []
        if socks:
            name = socks[0].getsockname()
            self.http_addr = str(HostPort(host=name[0], port=name[1]))
        else:
            self.http_addr = f"{host}:{port}"
        log.info("http on %s (/healthz, /metrics)", self.http_addr)

    def health(self) -> dict[str, object]:
        m = self.metrics
        return {
            "status": "ok" if self.backend.up else "serial_down",
            "serial_up": self.backend.up,
            "serial": self.cfg.serial,
            "state": self.wd.state.name,
            "uptime_s": round(self.loop.time() - self.started, 3),
            "rx_accepted": m.rx_accepted,
            "rx_rejected": dict(m.rx_rejected),
            "serial_tx_frames": m.serial_tx_frames,
            "serial_rx_frames": m.serial_rx_frames,
            "failsafe_count": self.wd.failsafe_count,
            "hold_count": self.wd.hold_count,
            "session_version": None
            if self.gate is None or self.gate.current is None
            else self.gate.current.version,
            "session": self._session_health(),
            **getattr(self.backend, "health", dict)(),
        }

    def _session_health(self) -> dict[str, object] | None:
        """Who holds the relay: the current session, where from, whether it flies."""
        cur = self.gate.current if self.gate is not None else None
        if cur is None:
            return None
        return {
            "number": cur.number,
            "from": _fmt(cur.addr),
            "setpoints": cur.setpoints,
            "quiet_s": round(self.loop.time() - cur.last_accepted, 3),
        }

    async def _healthz(self, request: web.Request) -> web.Response:
        h = self.health()  # a backend may say why it is not ok (fc_not_answering)
        return web.Response(
            text=json.dumps(h) + "\n",
            status=200 if h["status"] == "ok" else 503,
            content_type="application/json",
        )

    async def _metrics(self, request: web.Request) -> web.Response:
        self.metrics.serial_opens = self.backend.opens
        text = render(
            self.metrics,
            state=self.wd.state,
            serial_up=self.backend.up,
            uptime_s=self.loop.time() - self.started,
            failsafe_count=self.wd.failsafe_count,
            transitions=self.wd.transitions,
        )
        return web.Response(text=text, content_type="text/plain", charset="utf-8")


def _probe_bind(family: int, addr: Addr) -> Addr:
    """Bind a socket without SO_REUSEPORT to ``addr`` (raises OSError when the port is in
    use, also by another process that set SO_REUSEPORT) and free it; the address it got
    (port 0: the port the kernel picked)."""
    with socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as probe:
        probe.bind(addr)
        got: Addr = probe.getsockname()
    return got


class _SessionSocket:
    """A second UDP socket on the listen port, connected to the current session's
    ground station (SO_REUSEPORT; the kernel delivers a datagram to the connected
    socket whose 4-tuple matches before the unconnected one). The session's datagrams
    so have their own receive queue, which a flood from other addresses cannot fill;
    everything is checked the same way (Relay.on_datagram)."""

    def __init__(self, sock: socket.socket, peer: Addr) -> None:
        self.sock: socket.socket | None = sock
        self.peer = peer

    @classmethod
    def open(cls, main: socket.socket, peer: Addr) -> _SessionSocket:
        sock = socket.socket(main.family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind(main.getsockname())
            sock.connect(peer)
        except (OSError, AttributeError) as exc:
            sock.close()
            raise OSError(str(exc)) from None
        return cls(sock, peer)

    def close(self, loop: asyncio.AbstractEventLoop) -> None:
        sock, self.sock = self.sock, None
        if sock is not None:
            loop.remove_reader(sock.fileno())
            sock.close()


def _why(exc: OSError) -> str:
    return os.strerror(exc.errno) if exc.errno else str(exc)


def _fmt(addr: Addr) -> str:
    return str(HostPort(host=str(addr[0]), port=int(addr[1])))


def _cmd_name(cmd: int) -> str:
    try:
        return Cmd(cmd).name.lower()
    except ValueError:
        return f"{cmd:#04x}"


async def run_relay(
    cfg: RelayConfig,
    key: bytes | None,
    install_signals: Callable[[asyncio.Event], None],
) -> int:
    """Start, run until ``stop`` is set (signals), shut down; the exit status.

    Raises OSError when a socket cannot be bound or an address resolved."""
    notifier = Notifier()
    relay = Relay(cfg, key, notifier)
    install_signals(relay.stop)
    try:
        await relay.serve()
    finally:
        notifier.close()
    return 1 if relay.failed else 0
