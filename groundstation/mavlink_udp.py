"""The MAVLink endpoint's UDP socket, on the event loop: pymavlink's URLs, our own I/O.

pymavlink's connection objects do blocking socket I/O; the ground station runs one event
loop and no I/O threads, so this is its own asyncio datagram endpoint for the two URL
forms a GCS setup uses, written as pymavlink writes them:

* ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port (QGroundControl and
  MAVProxy listen on 14550 by default: ``udpout:127.0.0.1:14550`` for one on this PC);
  answers come back to that port;
* ``udpin:HOST:PORT`` (``udp:`` is the same, as in pymavlink): bind HOST:PORT and send to
  whoever sent the last datagram (a GCS dialling in, ``mavproxy.py --master
  udpout:PI:14551``); nothing is sent before the first datagram arrives.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from groundstation.errors import GroundStationError
from shared.models import HostPort, parse_hostport

log = logging.getLogger(__name__)

SCHEMES = {"udpout": "udpout", "udpin": "udpin", "udp": "udpin"}


class MavlinkUrlError(GroundStationError, ValueError):
    """A MAVLink URL we cannot use; one line."""


class MavlinkSocketError(GroundStationError):
    """The MAVLink socket cannot be opened (address in use, no such address); one line."""


@dataclass(frozen=True, slots=True)
class MavlinkUrl:
    mode: str
    """``udpout`` (send to ``addr``) or ``udpin`` (bind ``addr``, answer the last sender)."""
    addr: HostPort

    def __str__(self) -> str:
        return f"{self.mode}:{self.addr}"


def parse_mavlink_url(text: str) -> MavlinkUrl:
    scheme, sep, rest = text.strip().partition(":")
    if not sep or scheme.lower() not in SCHEMES:
        raise MavlinkUrlError(
            f"{text!r}: give udpout:HOST:PORT (to a GCS listening there, e.g. "
            "udpout:127.0.0.1:14550) or udpin:HOST:PORT (wait for a GCS here)"
        )
    try:
        addr = parse_hostport(rest)
    except ValueError as exc:
        raise MavlinkUrlError(f"{text!r}: {exc}") from None
    if scheme.lower() == "udpout" and addr.port == 0:
        raise MavlinkUrlError(f"{text!r}: udpout needs the GCS's port, not 0")
    return MavlinkUrl(SCHEMES[scheme.lower()], addr)


class MavlinkUdp(asyncio.DatagramProtocol):
    """One UDP socket for MAVLink; ``on_datagram`` gets every datagram received."""

    def __init__(self, url: MavlinkUrl, on_datagram: Callable[[bytes], None]) -> None:
        self.url = url
        self.on_datagram = on_datagram
        self.peer: tuple[Any, ...] | None = None
        """Where datagrams go: the GCS (udpout: fixed; udpin: the last sender)."""
        self._transport: asyncio.DatagramTransport | None = None
        self.sent = 0
        self.unsent = 0
        """udpin before any GCS sent anything: nowhere to send."""

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        pair = self.url.addr.pair
        try:
            if self.url.mode == "udpout":
                transport, _ = await loop.create_datagram_endpoint(lambda: self, remote_addr=pair)
                self.peer = pair
            else:
                transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=pair)
        except OSError as exc:
            raise MavlinkSocketError(
                f"--mavlink {self.url}: cannot open the UDP socket: {exc.strerror or exc}"
            ) from None
        self._transport = transport

    @property
    def local(self) -> HostPort | None:
        if self._transport is None:
            return None
        name = self._transport.get_extra_info("sockname")
        return HostPort(host=str(name[0]), port=int(name[1]))

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def send(self, data: bytes) -> None:
        t = self._transport
        if t is None or self.peer is None:
            self.unsent += 1
            return
        if self.url.mode == "udpout":
            t.sendto(data)
        else:
            t.sendto(data, self.peer)
        self.sent += 1

    # asyncio.DatagramProtocol
    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        if self.url.mode == "udpin" and addr != self.peer:
            log.info("MAVLink: GCS at %s:%s", addr[0], addr[1])
            self.peer = addr
        self.on_datagram(data)

    def error_received(self, exc: Exception) -> None:
        # nobody listening at a udpout address yet (ICMP port unreachable): a lost datagram
        log.debug("MAVLink udp: %s", exc)
