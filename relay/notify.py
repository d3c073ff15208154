"""sd_notify in a few lines: READY=1, WATCHDOG=1, STATUS=..., STOPPING=1.

systemd (Type=notify) and the tests give the relay a unix datagram socket in
``NOTIFY_SOCKET``; a name starting with ``@`` is in the abstract namespace.
Without the variable every call is a no-op. Sending never blocks and never
raises: a missing listener must not take the relay down.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def watchdog_period_s(env: Mapping[str, str] | None = None) -> float | None:
    """Half of ``WATCHDOG_USEC`` in seconds (how often to send WATCHDOG=1), or None."""
    env = os.environ if env is None else env
    raw = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if pid and pid != str(os.getpid()):
        return None
    if not raw.isdigit() or int(raw) == 0:
        return None
    return int(raw) / 1e6 / 2


class Notifier:
    """Sends state lines to the service manager's notify socket, if there is one."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self._addr: str | None = None
        self._sock: socket.socket | None = None
        if not path:
            return
        if path.startswith("@"):
            path = "\0" + path[1:]
        try:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        except OSError as exc:
            log.warning("NOTIFY_SOCKET: cannot create socket: %s", exc)
            return
        self._addr = path

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *lines: str) -> bool:
        if self._sock is None or self._addr is None:
            return False
        try:
            self._sock.sendto("\n".join(lines).encode("utf-8", "replace"), self._addr)
        except OSError as exc:
            log.debug("sd_notify %s failed: %s", lines, exc)
            return False
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
