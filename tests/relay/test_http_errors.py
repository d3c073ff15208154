"""The real relay's ``--http``: a request it cannot parse is one log line, no traceback."""

from __future__ import annotations

import asyncio

from tests.relay.conftest import Rig
from tests.relay.helpers import http_get

HEADER_BYTES = 9 * 1024
"""Over aiohttp's 8 KiB limit for one header line."""


async def _raw(hostport: str, data: bytes) -> bytes:
    host, _, port = hostport.rpartition(":")
    async with asyncio.timeout(5):
        reader, writer = await asyncio.open_connection(host, int(port))
        writer.write(data)
        await writer.drain()
        answer = await reader.read()
        writer.close()
    return answer


async def test_oversize_header_is_one_log_line(rig: Rig) -> None:
    big = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * HEADER_BYTES + b"\r\n\r\n"
    answer = await _raw(rig.relay.http, big)
    assert answer.startswith(b"HTTP/1.") and b" 400 " in answer.split(b"\r\n", 1)[0]
    junk = await _raw(rig.relay.http, b"\x16\x03\x01 not http at all\r\n\r\n")
    assert b" 400 " in junk.split(b"\r\n", 1)[0]
    code, _ = await http_get(rig.relay.http, "/healthz")  # still serving
    assert code in (200, 503)
    await rig.relay.stop()  # the log is complete once the process has exited
    log = rig.relay.log()
    lines = [ln for ln in log.splitlines() if "bad request" in ln]
    assert len(lines) == 1, log  # the oversize header; the junk is answered 400 silently
    assert "WARNING relay.http: http: bad request from 127.0.0.1: 400 Got more than" in lines[0]
    assert len(lines[0]) < 300
    assert "Traceback" not in log and "aiohttp.server" not in log, log
