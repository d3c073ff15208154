"""The dashboard's Host guard keys on the bound address; bad static paths are 404s.

Real HTTP requests over real sockets, written by hand so the Host header and the path
are exactly what a hostile page (or a fuzzer) would send.
"""

from __future__ import annotations

import asyncio
import logging
import socket

import pytest

from groundstation.dashboard import Dashboard

TIMEOUT_S = 5.0


async def _get(port: int, path: str, host: str) -> tuple[int, str]:
    async with asyncio.timeout(TIMEOUT_S):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        await writer.drain()
        data = await reader.read()
        writer.close()
        await writer.wait_closed()
    head, _, body = data.decode(errors="replace").partition("\r\n\r\n")
    return int(head.split()[1]), body


def _loopback_names() -> list[str]:
    """Bind strings that are loopback without being a loopback literal or ``localhost``."""
    names = ["127.1"]  # inet_aton shorthand: getaddrinfo gives 127.0.0.1
    me = socket.gethostname()
    try:
        addrs = {str(i[4][0]) for i in socket.getaddrinfo(me, None, socket.AF_INET)}
    except OSError:
        addrs = set()
    if addrs and all(a.startswith("127.") for a in addrs):
        names.append(me)  # Debian maps the machine's own name to 127.0.1.1
    return names


@pytest.mark.parametrize("bind", _loopback_names())
async def test_binding_by_a_loopback_name_keeps_the_rebinding_guard(bind: str) -> None:
    dash = Dashboard(bind, 0)
    await dash.start()
    try:
        port = int(dash.url.rsplit(":", 1)[1].strip("/"))
        assert (await _get(port, "/healthz", "evil.example"))[0] == 421
        assert (await _get(port, "/state.json", f"evil.example:{port}"))[0] == 421
        assert (await _get(port, "/healthz", "10.1.2.3"))[0] == 421  # not where we are bound
        for ok in (f"localhost:{port}", f"127.0.0.1:{port}", f"{bind}:{port}", "LOCALHOST."):
            assert (await _get(port, "/healthz", ok))[0] == 200, ok
    finally:
        await dash.stop()


async def test_wildcard_bind_serves_addresses_and_own_names_only() -> None:
    dash = Dashboard("0.0.0.0", 0)
    await dash.start()
    try:
        port = int(dash.url.rsplit(":", 1)[1].strip("/"))
        assert (await _get(port, "/healthz", f"evil.example:{port}"))[0] == 421
        me = socket.gethostname()
        for ok in (f"192.0.2.7:{port}", f"127.0.0.1:{port}", f"{me}:{port}", f"{me}.local"):
            assert (await _get(port, "/healthz", ok))[0] == 200, ok
    finally:
        await dash.stop()


async def test_nul_and_odd_static_paths_are_404_without_a_traceback(
    dash: Dashboard, caplog: pytest.LogCaptureFixture
) -> None:
    port = int(dash.url.rsplit(":", 1)[1].strip("/"))
    host = f"127.0.0.1:{port}"
    caplog.set_level(logging.DEBUG)
    for path in ("/static/dash%00.js", "/static/index.html%00.js", "/static/%00", "/static/%ff.js"):
        status, _ = await _get(port, path, host)
        assert status == 404, path
    assert (await _get(port, "/static/dash.js", host))[0] == 200
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]


async def test_oversize_header_is_one_warning_line(
    dash: Dashboard, caplog: pytest.LogCaptureFixture
) -> None:
    port = int(dash.url.rsplit(":", 1)[1].strip("/"))
    caplog.set_level(logging.DEBUG)
    async with asyncio.timeout(TIMEOUT_S):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: " + b"a" * 9216 + b"\r\n\r\n")
        await writer.drain()
        answer = await reader.read()
        writer.close()
    assert b" 400 " in answer.split(b"\r\n", 1)[0]
    bad = [r for r in caplog.records if "bad request" in r.getMessage()]
    assert len(bad) == 1 and bad[0].levelname == "WARNING", caplog.records
    assert "Got more than 8190 bytes" in bad[0].getMessage()
    assert not [r for r in caplog.records if r.exc_info]
