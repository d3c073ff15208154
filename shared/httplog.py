"""Loggers for aiohttp servers (the relay's ``--http``, the dashboard): a bad request is
one line.

aiohttp logs a request it cannot parse (a header line over 8 KiB, junk on the port) with
``logger.exception``: an ERROR and a traceback (in the relay's journal, on the pilot's
terminal) for every such request, from anyone who can reach the port.
:func:`http_logger` gives a logger whose records of that kind (exceptions that aiohttp
raises for malformed HTTP, ``HttpProcessingError``) become one WARNING line naming the
peer and the reason, e.g. ``http: bad request from 127.0.0.1: 400 Got more than 8190
bytes when reading``; pass it as ``logger=`` to ``web.AppRunner``. Any other exception
keeps its traceback: that would be our bug.
"""

from __future__ import annotations

import logging

from aiohttp.http_exceptions import HttpProcessingError

REASON_MAX_CHARS = 120
"""The reason is cut here (aiohttp quotes the offending bytes)."""


def _reason(exc: HttpProcessingError) -> str:
    text = " ".join((exc.message or type(exc).__name__).split())
    text = text.split(": b'", 1)[0].split(': b"', 1)[0]  # not the offending bytes
    return text[:REASON_MAX_CHARS]


class _OneLineBadRequests(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            msg = record.getMessage()
            peer = msg.rpartition(" from ")[2] if " from " in msg else "a client"
            record.msg = "http: bad request from %s: %s %s"
            record.args = (peer, exc.code, _reason(exc))
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info = None
            record.exc_text = None
        return True


def http_logger(name: str) -> logging.Logger:
    """The logger ``name`` with bad requests turned into one line (idempotent)."""
    logger = logging.getLogger(name)
    if not any(isinstance(f, _OneLineBadRequests) for f in logger.filters):
        logger.addFilter(_OneLineBadRequests())
    return logger
