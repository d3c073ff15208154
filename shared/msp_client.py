"""MSP request/response over a byte link: one outstanding request per command.

MSP v1 has no sequence number, so a reply is matched to its request by the
command id alone. The client therefore lets only one request per command be in
flight (a second caller of the same command waits its turn, inside its own
timeout), fails a request on a ``$M!`` reply (:class:`MspError`), on its
timeout (:class:`MspTimeout`) and when the link goes down (:class:`MspLinkDown`).
A reply that nothing waits for (the acks of the fire-and-forget RC stream, a
late reply after a timeout) is counted and dropped; so is a ``$M<`` frame (our own
request echoed back by the wire: never an answer).

The client does no I/O itself: ``write`` queues a frame, :meth:`MspClient.on_frames`
takes the decoded frames, so it runs over the relay's :class:`relay.serial_link.SerialLink`
and over an asyncio stream (quad-sim's SITL probe, :func:`request_over_stream`) alike.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Callable, Iterable

from shared.msp import MspDecoder, MspDirection, MspFailure, MspFrame, cmd_name, encode_request

log = logging.getLogger(__name__)

MSP_TIMEOUT_S = 0.25
"""Default time for one MSP request's reply (SITL over TCP: p50 10 ms, max ~130 ms)."""


class MspClientError(MspFailure):
    """A request that got no usable answer; ``cmd`` is its command id."""

    def __init__(self, cmd: int, message: str) -> None:
        super().__init__(f"{cmd_name(cmd)}: {message}")
        self.cmd = cmd


class MspError(MspClientError):
    """The controller answered ``$M!``: it does not know or refused the command."""


class MspTimeout(MspClientError):
    """No reply within the request's timeout."""


class MspLinkDown(MspClientError):
    """The link was down, or went down with the request in flight."""


class MspClient:
    def __init__(self, write: Callable[[bytes], bool]) -> None:
        """``write`` queues one frame on the link; False when the link is down."""
        self._write = write
        self._pending: dict[int, asyncio.Future[bytes]] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self.unmatched: Counter[int] = Counter()
        self.errors: Counter[str] = Counter()

    async def request(
        self,
        cmd: int,
        payload: bytes = b"",
        timeout: float = MSP_TIMEOUT_S,  # noqa: ASYNC109
    ) -> bytes:
        """Send ``cmd`` and return its reply payload."""
        try:
            async with asyncio.timeout(timeout):
                lock = self._locks.setdefault(cmd, asyncio.Lock())
                async with lock:
                    fut: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
                    self._pending[cmd] = fut
                    try:
                        if not self._write(encode_request(cmd, payload)):
                            raise MspLinkDown(cmd, "serial link down")
                        return await fut
                    finally:
                        if self._pending.get(cmd) is fut:
                            del self._pending[cmd]
        except TimeoutError:
            self.errors["timeout"] += 1
            raise MspTimeout(cmd, f"no reply within {timeout:g} s") from None
        except MspClientError as exc:
            self.errors[type(exc).__name__] += 1
            raise

    def on_frames(self, frames: Iterable[MspFrame]) -> None:
        for f in frames:
            if f.direction == MspDirection.TO_FC:
                self.unmatched[f.cmd] += 1  # an echo of a request, never its answer
                continue
            fut = self._pending.get(f.cmd)
            if fut is None or fut.done():
                self.unmatched[f.cmd] += 1
                continue
            if f.direction == MspDirection.ERROR:
                fut.set_exception(MspError(f.cmd, "refused by the controller ($M!)"))
            else:
                fut.set_result(f.payload)

    def link_lost(self) -> None:
        """Fail every request in flight (their replies can no longer come)."""
        for cmd, fut in list(self._pending.items()):
            if not fut.done():
                fut.set_exception(MspLinkDown(cmd, "serial link lost"))
        self._pending.clear()


async def request_over_stream(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    cmd: int,
    payload: bytes = b"",
    timeout: float = MSP_TIMEOUT_S,  # noqa: ASYNC109
) -> bytes:
    """One request over an asyncio stream that nothing else reads (a probe): the
    reply's payload, or :class:`MspClientError` (closed connection: MspLinkDown)."""
    decoder = MspDecoder()

    def write(data: bytes) -> bool:
        if writer.is_closing():
            return False
        writer.write(data)
        return True

    client = MspClient(write)

    async def pump() -> None:
        with contextlib.suppress(OSError):  # a reset connection is a closed one
            while data := await reader.read(4096):
                client.on_frames(decoder.feed(data))
        client.link_lost()

    # the failure is raised after the task group, as itself: inside it, it would come out
    # wrapped in an ExceptionGroup, which an ``except MspClientError`` does not catch
    # (quad-sim's boot retry missed a silent SITL that way in CI)
    failure: MspClientError | None = None
    reply = b""
    async with asyncio.TaskGroup() as tg:
        reading = tg.create_task(pump())
        try:
            reply = await client.request(cmd, payload, timeout)
        except MspClientError as exc:
            failure = exc
        finally:
            reading.cancel()
    if failure is not None:
        raise failure
    return reply
