"""The dashboard's aiohttp server: static page, WebSocket stream, debug endpoints.

Data path (all on the ground station's one event loop):

* ``Dashboard.publish(record)`` (called by the flight-log writer for every record)
  serialises the record once, appends it to the pending batch and to the history,
  and returns. It never awaits, never raises and never touches a socket.
* One broadcaster task wakes on an absolute 20 Hz schedule; when records are
  pending it builds ONE ``batch`` message and offers it to every client's bounded
  queue with ``put_nowait``. A full queue drops its oldest frame (counted), so a
  slow or stalled browser only loses frames of its own.
* One sender task per client drains its queue to the WebSocket, with a timeout;
  a client whose send stays stuck for ``CLIENT_SEND_TIMEOUT_S`` is disconnected
  (the page reconnects by itself and gets a fresh snapshot).
* On connect a client first receives a ``state`` message: the last record of every
  type, the recent events, and the last ``HISTORY_S`` seconds of records, so the
  charts fill at once after a reload.

The page only shows: there are no control endpoints, and whatever a client sends
over the WebSocket is read and discarded.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import json
import logging
import math
import socket
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from groundstation.errors import GroundStationError
from shared.httplog import http_logger
from shared.schedule import Periodic

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765

SEND_RATE_HZ = 20.0
"""Batches go out to the browsers at most this often (absolute schedule)."""
HISTORY_S = 30.0
"""Seconds of records (flight time ``t``) kept for the snapshot a new client gets."""
HISTORY_MAX_RECORDS = 20_000
"""Hard cap on the history, whatever the record rate."""
LAST_BY_TYPE_MAX = 64
"""Distinct record types remembered for the snapshot (the schema has 12)."""
EVENTS_KEPT = 50
"""Event/error records kept for the snapshot regardless of their age."""
PENDING_MAX_RECORDS = 5_000
"""Records waiting for the next batch; beyond this the oldest are dropped (counted)."""
CLIENT_QUEUE_FRAMES = 40
"""Per-client queue: 2 s of batches at 20 Hz. Full -> the oldest frame is dropped."""
CLIENT_SEND_TIMEOUT_S = 10.0
"""A client whose single send is stuck this long is disconnected."""
WS_HEARTBEAT_S = 10.0
WS_MAX_CLIENT_MSG_BYTES = 4096
"""Clients have nothing to say; anything they send is capped and discarded."""
CLOSE_TIMEOUT_S = 1.0
FLUSH_TIMEOUT_S = 0.5
"""On stop, how long the last batch may take to reach the clients."""
SHUTDOWN_TIMEOUT_S = 2.0
T_BACKWARDS_RESET_S = 1.0
"""A record whose ``t`` is this much older than the newest starts a new history."""

_STATIC_DIR = Path(str(resources.files("groundstation.dashboard") / "static"))
_SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; connect-src 'self'; img-src 'self' data:; "
        "style-src 'self'; script-src 'self'; frame-ancestors 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
_STATIC_TYPES = {
    ".html": "text/html",
    ".js": "text/javascript",
    ".css": "text/css",
    ".svg": "image/svg+xml",
    ".txt": "text/plain",
}


class DashboardBindError(GroundStationError, OSError):
    """The dashboard's port cannot be bound; ``str()`` is the one-line message alone."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


@dataclass(frozen=True, slots=True)
class _Entry:
    """One published record, serialised once."""

    seq: int
    t: float | None
    type: str
    text: str


@dataclass(eq=False)
class _Client:
    ws: web.WebSocketResponse
    peer: str
    queue: asyncio.Queue[str] = field(
        default_factory=lambda: asyncio.Queue(maxsize=CLIENT_QUEUE_FRAMES)
    )
    after_seq: int = 0
    """Records up to this seq were in the client's snapshot."""
    sent: int = 0
    dropped: int = 0
    task: asyncio.Task[None] | None = None
    """The sender task (made once the WebSocket is open)."""
    handler: asyncio.Task[Any] | None = None
    """The aiohttp handler task serving this WebSocket."""
    ended: asyncio.Future[None] | None = None
    """Done when the handler has finished with this client (sender ended too)."""


def _finite(value: Any) -> Any:
    """Replace NaN/inf (not JSON) by None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _dumps(record: Mapping[str, Any]) -> str:
    try:
        return json.dumps(record, allow_nan=False, separators=(",", ":"), default=str)
    except ValueError:
        return json.dumps(_finite(record), allow_nan=False, separators=(",", ":"), default=str)


_Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def _hostname(host_header: str) -> str:
    """The host part of a Host header (``[::1]:8765`` -> ``::1``)."""
    if host_header.startswith("["):
        return host_header[1:].partition("]")[0]
    return host_header.rpartition(":")[0] if host_header.count(":") == 1 else host_header


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """``host`` as an IP address literal (a scope ``%eth0`` ignored), else None."""
    try:
        return ipaddress.ip_address(host.partition("%")[0])
    except ValueError:
        return None


def _is_loopback_name(host: str) -> bool:
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _batch_text(batch: list[_Entry]) -> str:
    return '{"type":"batch","records":[' + ",".join(e.text for e in batch) + "]}"


class Dashboard:
    """Read-only live dashboard. ``publish`` from the flight loop; browse ``url``."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        send_rate_hz: float = SEND_RATE_HZ,
        history_s: float = HISTORY_S,
        client_queue_frames: int = CLIENT_QUEUE_FRAMES,
        client_send_timeout_s: float = CLIENT_SEND_TIMEOUT_S,
        mode: str = "live",
    ) -> None:
        """``mode``: "live" (a flight in progress) or "replay" (a log played back): the
        page labels itself with it."""
        if mode not in ("live", "replay"):
            raise ValueError(f"dashboard: mode must be 'live' or 'replay', not {mode!r}")
        self.mode = mode
        if send_rate_hz <= 0 or history_s <= 0 or client_queue_frames < 1:
            raise ValueError("dashboard: rates, history and queue size must be positive")
        self.host = host
        self.port = port
        # Bound to loopback: only loopback Host names are served (defeats DNS rebinding).
        # Decided again from the addresses actually bound once started (_bound_guard).
        self._loopback_only = _is_loopback_name(host)
        self._host_names: frozenset[str] = frozenset({"localhost"})
        self._period_s = 1.0 / send_rate_hz
        self._history_s = history_s
        self._client_queue_frames = client_queue_frames
        self._client_send_timeout_s = client_send_timeout_s
        self._seq = 0
        self._latest_t: float | None = None
        self._history: deque[_Entry] = deque()
        self._last_by_type: dict[str, _Entry] = {}
        self._events: deque[_Entry] = deque(maxlen=EVENTS_KEPT)
        self._pending: list[_Entry] = []
        self._clients: set[_Client] = set()
        """Clients broadcast to (their WebSocket open)."""
        self._handling: set[_Client] = set()
        """Every client whose WebSocket handler is running, opening or closing included:
        what :meth:`stop` waits for (and cancels when it will not end)."""
        self._stopping = False
        self._runner: web.AppRunner | None = None
        self._broadcaster: asyncio.Task[None] | None = None
        self._bound_port: int | None = None
        self._started_monotonic = time.monotonic()
        # Counters (also served at /healthz).
        self.published = 0
        self.publish_errors = 0
        self.pending_dropped = 0
        self.batches = 0
        self.frames_dropped = 0
        self.clients_total = 0
        self.clients_kicked = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8765/``."""
        port = self._bound_port if self._bound_port is not None else self.port
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{port}/"

    @property
    def running(self) -> bool:
        return self._runner is not None

    @property
    def client_count(self) -> int:
        return len(self._clients)

    async def start(self) -> None:
        """Bind and serve. Port 0 picks a free port (see ``url``)."""
        if self._runner is not None:
            return
        self._stopping = False
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._handle_index)
        app.router.add_get("/ws", self._handle_ws)
        app.router.add_get("/healthz", self._handle_healthz)
        app.router.add_get("/state.json", self._handle_state)
        app.router.add_get("/static/{name}", self._handle_static)
        runner = web.AppRunner(
            app,
            handle_signals=False,
            access_log=None,
            shutdown_timeout=SHUTDOWN_TIMEOUT_S,
            logger=http_logger(__name__),
        )
        await runner.setup()
        site = web.TCPSite(runner, self.host, self.port, reuse_address=True)
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            reason = exc.strerror or str(exc)
            if exc.errno == errno.EADDRINUSE:
                reason = "address already in use (another dashboard or program has that port)"
            raise DashboardBindError(
                exc.errno, f"dashboard: cannot listen on {self.host}:{self.port}: {reason}"
            ) from exc
        self._runner = runner
        addresses = runner.addresses
        if addresses:
            self._bound_port = int(addresses[0][1])
        self._bound_guard([str(a[0]) for a in addresses])
        self._broadcaster = asyncio.create_task(self._broadcast_loop(), name="dashboard-broadcast")
        log.info("dashboard: serving %s", self.url)

    def _bound_guard(self, bound: list[str]) -> None:
        """The Host-header guard, from the addresses the server is bound to (not the bind
        string: ``localhost``, the machine's own name or ``127.1`` may all be loopback).

        Bound to loopback only: Host must be a loopback IP literal, ``localhost`` or the
        bind string itself. Bound elsewhere: an IP literal (no DNS involved, so no
        rebinding), the bind string, or this machine's host name (``NAME``, ``NAME.local``).
        Any other name is what a DNS-rebinding page sends: 421."""
        ips = [_ip(a) for a in bound]
        self._loopback_only = bool(ips) and all(ip is not None and ip.is_loopback for ip in ips)
        names = {"localhost"}
        if _ip(self.host) is None and self.host:
            names.add(self.host.lower().rstrip("."))
        if not self._loopback_only:
            me = socket.gethostname().lower().rstrip(".")
            if me:
                names |= {me, me + ".local"}
        self._host_names = frozenset(names)

    def _host_allowed(self, host_header: str) -> bool:
        name = _hostname(host_header).lower().rstrip(".")
        ip = _ip(name)
        if ip is not None:
            return ip.is_loopback or not self._loopback_only
        return name in self._host_names

    async def stop(self) -> None:
        """Close every WebSocket and the server, cancel the dashboard's tasks.

        Owns everything it started: the broadcaster, every client's sender and WebSocket,
        and waits for every WebSocket handler (one still opening, or closing after a page
        reload, included) to end, cancelling one that does not within ``CLOSE_TIMEOUT_S``.
        A WebSocket arriving once stop has begun is closed at once (1001)."""
        runner, self._runner = self._runner, None
        if runner is None:
            return
        self._stopping = True
        if self._broadcaster is not None:
            self._broadcaster.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._broadcaster
            self._broadcaster = None
        clients = list(self._clients)
        # The last records (typically the flight's `end`) still go out, briefly.
        if self._pending:
            text = _batch_text(self._pending)
            self._pending = []
            for client in clients:
                self._offer(client, text)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(FLUSH_TIMEOUT_S):
                for client in clients:
                    if client.task is not None and not client.task.done():
                        await client.queue.join()
        for client in clients:
            if client.task is not None:
                client.task.cancel()
        for client in clients:
            if client.task is not None:
                with contextlib.suppress(asyncio.CancelledError):
                    await client.task
            with contextlib.suppress(Exception):
                await asyncio.wait_for(
                    client.ws.close(code=1001, message=b"dashboard stopping"), CLOSE_TIMEOUT_S
                )
        await self._end_handlers()
        self._clients.clear()
        self._pending.clear()
        await runner.cleanup()
        self._bound_port = None
        log.info("dashboard: stopped")

    async def _end_handlers(self) -> None:
        """Wait for every WebSocket handler to finish; cancel those that do not."""
        me = asyncio.current_task()
        live = [c for c in self._handling if c.handler is not me]
        ended = [c.ended for c in live if c.ended is not None]
        if not ended:
            return
        _, late = await asyncio.wait(ended, timeout=CLOSE_TIMEOUT_S)
        if not late:
            return
        for c in live:
            if c.ended in late and c.handler is not None:
                log.warning("dashboard: client %s did not close; cancelling it", c.peer)
                c.handler.cancel()
        await asyncio.wait(late, timeout=CLOSE_TIMEOUT_S)

    async def __aenter__(self) -> Dashboard:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # ------------------------------------------------------------------ publishing

    def publish(self, record: Mapping[str, Any]) -> None:
        """Queue one flight-log record for the browsers. Never blocks, never raises."""
        try:
            self._publish(record)
        except Exception:  # pragma: no cover - defensive: the flight loop must not see it
            self.publish_errors += 1
            if self.publish_errors <= 3:
                log.exception("dashboard: record dropped")

    def _publish(self, record: Mapping[str, Any]) -> None:
        if not isinstance(record, Mapping):
            self.publish_errors += 1
            return
        rtype = record.get("type")
        rtype = rtype if isinstance(rtype, str) else "?"
        t_raw = record.get("t")
        t = (
            float(t_raw)
            if isinstance(t_raw, int | float)
            and not isinstance(t_raw, bool)
            and math.isfinite(t_raw)
            else None
        )
        self._seq += 1
        entry = _Entry(self._seq, t, rtype, _dumps(record))
        self.published += 1

        if rtype == "start":
            # A new flight: forget the previous one's state.
            self._history.clear()
            self._last_by_type.clear()
            self._events.clear()
            self._latest_t = None
        if t is not None:
            if self._latest_t is not None and t < self._latest_t - T_BACKWARDS_RESET_S:
                self._history.clear()
                self._latest_t = None
            if self._latest_t is None or t > self._latest_t:
                self._latest_t = t
        self._history.append(entry)
        self._trim_history()
        if rtype in self._last_by_type or len(self._last_by_type) < LAST_BY_TYPE_MAX:
            self._last_by_type[rtype] = entry
        if rtype in ("event", "error", "start", "end"):
            self._events.append(entry)

        if self._runner is not None and self._clients:
            if len(self._pending) >= PENDING_MAX_RECORDS:
                del self._pending[0]
                self.pending_dropped += 1
            self._pending.append(entry)

    def _trim_history(self) -> None:
        hist = self._history
        while len(hist) > HISTORY_MAX_RECORDS:
            hist.popleft()
        if self._latest_t is None:
            return
        horizon = self._latest_t - self._history_s
        while hist and hist[0].t is not None and hist[0].t < horizon:
            hist.popleft()

    # ------------------------------------------------------------------ messages

    def snapshot_text(self) -> str:
        """The ``state`` message a new client gets: latest per type, events, history."""
        by_seq: dict[int, _Entry] = {}
        for group in (self._last_by_type.values(), self._events, self._history):
            for entry in group:
                by_seq[entry.seq] = entry
        records = ",".join(by_seq[s].text for s in sorted(by_seq))
        meta = json.dumps(
            {"history_s": self._history_s, "send_rate_hz": 1.0 / self._period_s, "mode": self.mode},
            separators=(",", ":"),
        )
        return f'{{"type":"state","meta":{meta},"records":[{records}]}}'

    def health(self) -> dict[str, Any]:
        return {
            "ok": self._runner is not None,
            "url": self.url,
            "uptime_s": round(time.monotonic() - self._started_monotonic, 3),
            "clients": len(self._clients),
            "clients_total": self.clients_total,
            "clients_kicked": self.clients_kicked,
            "published": self.published,
            "publish_errors": self.publish_errors,
            "pending_dropped": self.pending_dropped,
            "batches": self.batches,
            "frames_dropped": self.frames_dropped,
            "history_records": len(self._history),
            "latest_t": self._latest_t,
            "per_client": [
                {"peer": c.peer, "sent": c.sent, "dropped": c.dropped, "queued": c.queue.qsize()}
                for c in self._clients
            ],
        }

    async def _broadcast_loop(self) -> None:
        # one period after the start; fell behind (a suspended laptop): skip, don't burst
        await Periodic(self._period_s, self._broadcast, offset_s=self._period_s).run()

    def _broadcast(self, _k: int) -> bool:
        """One batch of the pending records to every client (a tick of the schedule)."""
        if not self._pending:
            return True
        batch, self._pending = self._pending, []
        text = _batch_text(batch)
        self.batches += 1
        for client in list(self._clients):
            if batch[0].seq <= client.after_seq:  # joined mid-batch: skip what it has
                fresh = [e for e in batch if e.seq > client.after_seq]
                if fresh:
                    self._offer(client, _batch_text(fresh))
            else:
                self._offer(client, text)
        return True

    def _offer(self, client: _Client, text: str) -> None:
        if client.queue.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                client.queue.get_nowait()
                client.queue.task_done()
            client.dropped += 1
            self.frames_dropped += 1
        client.queue.put_nowait(text)

    async def _send_loop(self, client: _Client) -> None:
        try:
            while True:
                text = await client.queue.get()
                try:
                    await asyncio.wait_for(client.ws.send_str(text), self._client_send_timeout_s)
                finally:
                    client.queue.task_done()
                client.sent += 1
        except TimeoutError:
            self.clients_kicked += 1
            log.warning("dashboard: client %s stalled, disconnecting it", client.peer)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.ws.close(code=1008), CLOSE_TIMEOUT_S)
        except (ConnectionError, RuntimeError) as exc:
            log.debug("dashboard: client %s gone: %s", client.peer, exc)

    # ------------------------------------------------------------------ handlers

    @web.middleware
    async def _guard(self, request: web.Request, handler: _Handler) -> web.StreamResponse:
        """Refuse DNS-rebinding and cross-site WebSocket reads (see docs/DASHBOARD.md)."""
        if not self._host_allowed(request.host):
            raise web.HTTPMisdirectedRequest(text="dashboard: unexpected Host header\n")
        origin = request.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc.lower() != request.host.lower():
            raise web.HTTPForbidden(text="dashboard: cross-origin request refused\n")
        return await handler(request)

    async def _handle_ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(
            heartbeat=WS_HEARTBEAT_S, max_msg_size=WS_MAX_CLIENT_MSG_BYTES, compress=False
        )
        if self._stopping:
            raise web.HTTPServiceUnavailable(text="dashboard: stopping\n")
        client = _Client(ws=ws, peer=str(request.remote))
        client.handler = asyncio.current_task()
        client.ended = asyncio.get_running_loop().create_future()
        self._handling.add(client)
        try:
            await ws.prepare(request)
            if self._stopping:  # stop() began while this one was opening
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(
                        ws.close(code=1001, message=b"dashboard stopping"), CLOSE_TIMEOUT_S
                    )
                return ws
            client.queue = asyncio.Queue(maxsize=self._client_queue_frames)
            # The snapshot goes first, before any batch can be queued for this client.
            client.queue.put_nowait(self.snapshot_text())
            client.after_seq = self._seq
            self._clients.add(client)
            self.clients_total += 1
            client.task = asyncio.create_task(self._send_loop(client), name="dashboard-client")
            log.info(
                "dashboard: client %s connected (%d watching)", client.peer, len(self._clients)
            )
            async for msg in ws:  # read-only page: whatever a client sends is discarded
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            try:
                if client.task is not None and not client.task.done():
                    client.task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await client.task
                if not ws.closed:
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(ws.close(code=1001), CLOSE_TIMEOUT_S)
            finally:
                self._handling.discard(client)
                client.ended.set_result(None)
            log.info("dashboard: client %s left (%d watching)", client.peer, len(self._clients))
        return ws

    async def _handle_index(self, request: web.Request) -> web.StreamResponse:
        return self._file_response("index.html")

    async def _handle_static(self, request: web.Request) -> web.StreamResponse:
        return self._file_response(request.match_info["name"])

    def _file_response(self, name: str) -> web.StreamResponse:
        path = _STATIC_DIR / name
        ctype = _STATIC_TYPES.get(path.suffix)
        if "/" in name or "\\" in name or "\0" in name or name.startswith(".") or ctype is None:
            raise web.HTTPNotFound()
        try:
            body = path.read_bytes()  # small files shipped in the package
        except (OSError, ValueError):  # ValueError: a name the file system cannot take
            raise web.HTTPNotFound() from None
        return web.Response(body=body, content_type=ctype, headers=_SECURITY_HEADERS)

    async def _handle_healthz(self, request: web.Request) -> web.StreamResponse:
        return web.json_response(self.health(), headers={"Cache-Control": "no-store"})

    async def _handle_state(self, request: web.Request) -> web.StreamResponse:
        return web.Response(
            text=self.snapshot_text(),
            content_type="application/json",
            headers={"Cache-Control": "no-store"},
        )
