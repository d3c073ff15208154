"""The dashboard's WebSocket stream, tested with real aiohttp clients on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import statistics
from typing import Any

import aiohttp
import pytest

from groundstation.dashboard import Dashboard
from groundstation.dashboard.server import HISTORY_S
from tests.dashboard.conftest import Flight
from tests.dashboard.synth import event, stalled_ws_client, start_record, tick_records

NET_TIMEOUT_S = 5.0


async def _recv(ws: aiohttp.ClientWebSocketResponse) -> dict[str, Any]:
    msg = await asyncio.wait_for(ws.receive(), NET_TIMEOUT_S)
    assert msg.type == aiohttp.WSMsgType.TEXT, msg
    data = json.loads(msg.data)
    assert isinstance(data, dict)
    return data


async def _collect(
    ws: aiohttp.ClientWebSocketResponse, until_t: float, out: list[tuple[float, dict[str, Any]]]
) -> None:
    """Read batches until a record with t >= until_t arrived; note each arrival time."""
    loop = asyncio.get_running_loop()
    while True:
        msg = await _recv(ws)
        assert msg["type"] == "batch"
        out.append((loop.time(), msg))
        if any(r.get("t", 0) >= until_t for r in msg["records"]):
            return


async def test_snapshot_then_batches_at_10hz_or_more_with_all_fields(dash: Dashboard) -> None:
    # One second of flight before the browser connects: the snapshot must carry it.
    dash.publish(start_record())
    for k in range(20):
        for r in tick_records(k):
            dash.publish(r)
    fl = Flight(dash, k=20)
    async with aiohttp.ClientSession() as s, s.ws_connect(dash.url + "ws") as ws:
        snap = await _recv(ws)
        assert snap["type"] == "state"
        types = [r["type"] for r in snap["records"]]
        assert types[0] == "start"
        assert types.count("attitude") == 20 and "relay_status" in types and "progress" in types
        batches: list[tuple[float, dict[str, Any]]] = []
        pub = asyncio.create_task(fl.run(3.0))
        try:
            await asyncio.wait_for(_collect(ws, 3.0 + 19 / 20, batches), 10)
        finally:
            await pub
    records = [r for _, m in batches for r in m["records"]]
    # Every record published after the snapshot arrives once, in order, with its fields.
    sent = [r for k in range(20, 80) for r in tick_records(k)]
    assert records == sent
    att = next(r for r in records if r["type"] == "attitude")
    assert set(att) >= {
        "t",
        "utc",
        "angle_x",
        "angle_y",
        "angle_z",
        "rate_x",
        "unknown_future_field",
    }
    # Rate: >= 10 messages per second while publishing at 20 Hz (the server sends at 20 Hz).
    times = [t for t, _ in batches]
    span = times[-1] - times[0]
    rate = (len(times) - 1) / span
    assert rate >= 10.0, f"{rate:.1f} Hz"
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert statistics.median(gaps) <= 0.1


async def test_several_clients_each_get_everything(flight: Flight, dash: Dashboard) -> None:
    async with aiohttp.ClientSession() as s:
        socks = [await s.ws_connect(dash.url + "ws") for _ in range(4)]
        try:
            got: list[list[dict[str, Any]]] = []
            for ws in socks:
                assert (await _recv(ws))["type"] == "state"
            target = flight.k / 20 + 1.0
            for ws in socks:
                batches: list[tuple[float, dict[str, Any]]] = []
                await asyncio.wait_for(_collect(ws, target, batches), 10)
                got.append([r for _, m in batches for r in m["records"] if r["t"] <= target])
            assert dash.health()["clients"] == 4
            # All clients saw the same records after their snapshots (joined at the same tick
            # or within one; compare the common tail).
            tails = [g[-40:] for g in got]
            assert all(tl == tails[0] for tl in tails)
            assert all(len(g) >= 40 for g in got)
        finally:
            for ws in socks:
                await ws.close()


def _fat(k: int) -> dict[str, Any]:
    # 100 kB of padding per tick fills a stalled client's socket buffers within a second or two.
    return {"t": k / 20, "utc": "", "type": "debug_padding", "pad": "x" * 100_000}


async def test_stalled_client_does_not_slow_publish_and_its_frames_are_dropped(
    dash: Dashboard,
) -> None:
    port = int(dash.url.rsplit(":", 1)[1].strip("/"))
    stalled = await stalled_ws_client("127.0.0.1", port)
    try:
        async with aiohttp.ClientSession() as s, s.ws_connect(dash.url + "ws") as ws:
            assert (await _recv(ws))["type"] == "state"
            fl = Flight(dash, extra=lambda k: [_fat(k)])
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            batches: list[tuple[float, dict[str, Any]]] = []
            pub = asyncio.create_task(fl.run(4.0))
            try:
                await asyncio.wait_for(_collect(ws, 79 / 20, batches), 15)
            finally:
                await pub
            elapsed = loop.time() - t0
            health = dash.health()
    finally:
        stalled.close()
    per = {c["peer"]: c for c in health["per_client"]}
    assert len(per) >= 1
    # The flight loop kept its schedule and publish never waited on a socket.
    assert elapsed < 4.0 + 2.0, elapsed
    assert max(fl.publish_s) < 0.05, max(fl.publish_s)
    assert statistics.median(fl.publish_s) < 0.002
    assert max(fl.lateness_s) < 0.5, max(fl.lateness_s)
    # The stalled client lost frames, the healthy one lost none and got every record.
    assert health["frames_dropped"] > 0, health
    dropped = sorted(c["dropped"] for c in health["per_client"])
    assert dropped[0] == 0 and dropped[-1] > 0, health
    got = [r for _, m in batches for r in m["records"]]
    assert sum(1 for r in got if r["type"] == "attitude") == 80


async def test_client_stuck_too_long_is_disconnected() -> None:
    d = Dashboard("127.0.0.1", 0, client_send_timeout_s=0.3, client_queue_frames=4)
    await d.start()
    port = int(d.url.rsplit(":", 1)[1].strip("/"))
    stalled = await stalled_ws_client("127.0.0.1", port)
    try:
        fl = Flight(d, extra=lambda k: [_fat(k), _fat(k), _fat(k)])
        pub = asyncio.create_task(fl.run(None))
        try:
            for _ in range(100):
                if d.clients_kicked:
                    break
                await asyncio.sleep(0.05)
        finally:
            pub.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pub
        assert d.clients_kicked == 1
    finally:
        stalled.close()
        await d.stop()


async def test_reconnect_after_server_restart() -> None:
    d1 = Dashboard("127.0.0.1", 0)
    await d1.start()
    port = int(d1.url.rsplit(":", 1)[1].strip("/"))
    url = d1.url
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(url + "ws")
        assert (await _recv(ws))["type"] == "state"
        await d1.stop()
        msg = await asyncio.wait_for(ws.receive(), NET_TIMEOUT_S)
        assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
        assert d1.client_count == 0
        # A new ground station on the same port; the client reconnects as the page does.
        d2 = Dashboard("127.0.0.1", port)
        await d2.start()
        try:
            d2.publish(start_record())
            d2.publish(event(0.5, "armed"))
            ws2 = await asyncio.wait_for(s.ws_connect(url + "ws"), NET_TIMEOUT_S)
            snap = await _recv(ws2)
            assert [r["type"] for r in snap["records"]] == ["start", "event"]
            await ws2.close()
        finally:
            await d2.stop()


async def test_read_only_no_control_endpoints_and_client_input_ignored(
    dash: Dashboard, flight: Flight
) -> None:
    async with aiohttp.ClientSession() as s:
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            for path in ("", "ws", "state.json", "healthz"):
                async with s.request(method, dash.url + path) as r:
                    assert r.status == 405, (method, path)
        for path in ("static/..%2Fserver.py", "static/.hidden", "static/nope.js", "arm", "fly"):
            async with s.get(dash.url + path) as r:
                assert r.status == 404, path
        async with s.get(dash.url) as r:
            assert r.status == 200
            assert "Content-Security-Policy" in r.headers
            page = await r.text()
        assert "<form" not in page and "<button" not in page and "<input" not in page
        async with s.ws_connect(dash.url + "ws") as ws:
            await _recv(ws)
            await ws.send_str('{"type":"setpoint","power":1}')
            await ws.send_bytes(b"\x00\x01arm")
            await ws.send_str("x" * 100)
            published = dash.published
            batch = await _recv(ws)  # still streaming
            assert batch["type"] == "batch"
            assert all(r["type"] != "setpoint" or r["source"] == "table" for r in batch["records"])
            assert dash.published >= published


async def test_publish_never_raises_and_sanitises(dash: Dashboard) -> None:
    async with aiohttp.ClientSession() as s, s.ws_connect(dash.url + "ws") as ws:
        await _recv(ws)
        bad: list[Any] = [
            {"t": 1.0, "type": "attitude", "angle_x": float("nan"), "angle_y": float("inf")},
            {"t": 1.1, "type": "weird", "obj": object(), "b": b"\x00"},
            {"type": "no_t"},
            {"t": "later", "type": "bad_t"},
            42,
            None,
            {1: 2, "t": 1.2, "type": "intkey"},
        ]
        for r in bad:
            dash.publish(r)
        msg = await _recv(ws)
    types = [r["type"] for r in msg["records"]]
    assert types == ["attitude", "weird", "no_t", "bad_t", "intkey"]
    assert msg["records"][0]["angle_x"] is None and msg["records"][0]["angle_y"] is None
    assert dash.publish_errors == 2


async def test_publish_before_start_is_kept_for_the_snapshot() -> None:
    d = Dashboard("127.0.0.1", 0)
    d.publish(start_record())
    d.publish(event(0.1, "armed"))
    await d.start()
    try:
        async with aiohttp.ClientSession() as s, s.get(d.url + "state.json") as r:
            snap = await r.json()
        assert [x["type"] for x in snap["records"]] == ["start", "event"]
    finally:
        await d.stop()


async def test_history_keeps_last_30s_plus_latest_of_each_type_and_events(
    dash: Dashboard,
) -> None:
    dash.publish(start_record())
    dash.publish(event(0.5, "armed", "power 0"))
    for k in range(40 * 20):
        for r in tick_records(k):
            dash.publish(r)
    async with aiohttp.ClientSession() as s, s.get(dash.url + "state.json") as resp:
        assert resp.status == 200
        snap = await resp.json()
    recs = snap["records"]
    assert recs[0]["type"] == "start"
    assert any(x["type"] == "event" and x["name"] == "armed" for x in recs)
    att = [x["t"] for x in recs if x["type"] == "attitude"]
    assert min(att) >= 39.95 - HISTORY_S - 0.01 and max(att) == pytest.approx(39.95)
    seqs = [x["t"] for x in recs if x["type"] in ("attitude", "setpoint", "motors")]
    assert seqs == sorted(seqs)


async def test_new_flight_start_resets_history(dash: Dashboard) -> None:
    for k in range(20):
        for r in tick_records(k):
            dash.publish(r)
    dash.publish(event(0.9, "failsafe"))
    dash.publish(start_record())
    async with aiohttp.ClientSession() as s, s.get(dash.url + "state.json") as resp:
        snap = await resp.json()
    assert [x["type"] for x in snap["records"]] == ["start"]


async def test_busy_port_raises_clear_oserror(dash: Dashboard) -> None:
    port = int(dash.url.rsplit(":", 1)[1].strip("/"))
    other = Dashboard("127.0.0.1", port)
    with pytest.raises(
        OSError, match=r"dashboard: cannot listen on 127\.0\.0\.1:\d+: address"
    ) as e:
        await other.start()
    assert str(e.value).startswith("dashboard: cannot listen on 127.0.0.1:")  # one clean line
    assert e.value.errno == errno.EADDRINUSE
    assert not other.running


async def test_healthz_and_stop_closes_everything(dash: Dashboard, flight: Flight) -> None:
    async with aiohttp.ClientSession() as s:
        ws = await s.ws_connect(dash.url + "ws")
        await _recv(ws)
        async with s.get(dash.url + "healthz") as r:
            h = await r.json()
        assert h["ok"] is True and h["clients"] == 1 and h["published"] > 0
        await dash.stop()
        msg = await asyncio.wait_for(ws.receive(), NET_TIMEOUT_S)
        assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
        names = {t.get_name() for t in asyncio.all_tasks()}
        assert not any(n.startswith("dashboard-") for n in names), names
        with pytest.raises(aiohttp.ClientConnectionError):
            async with s.get(dash.url + "healthz") as r:
                pass
        # publish after stop still never raises
        dash.publish({"t": 1.0, "type": "attitude"})


async def test_stop_ends_every_websocket_handler_even_mid_reload(dash: Dashboard) -> None:
    """A page reload as stop() begins: the old WebSocket closing, a new one opening.

    stop() returns only once every handler and sender has ended (the autouse leak check
    fails the test otherwise); the newcomer is refused or closed."""
    async with aiohttp.ClientSession() as s:
        old = await s.ws_connect(dash.url + "ws")
        await _recv(old)
        closing = asyncio.create_task(old.close())
        opening = asyncio.create_task(s.ws_connect(dash.url + "ws"))
        await dash.stop()
        assert dash.client_count == 0 and not dash._handling
        await asyncio.wait_for(closing, NET_TIMEOUT_S)
        try:
            new = await asyncio.wait_for(opening, NET_TIMEOUT_S)
        except aiohttp.ClientError:
            return  # refused (503) or the server already gone
        async with new:
            msg = await asyncio.wait_for(new.receive(), NET_TIMEOUT_S)
            if msg.type == aiohttp.WSMsgType.TEXT:  # it was served just before stop began
                msg = await asyncio.wait_for(new.receive(), NET_TIMEOUT_S)
            assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED), msg


async def test_records_published_just_before_stop_still_reach_clients(dash: Dashboard) -> None:
    async with aiohttp.ClientSession() as s, s.ws_connect(dash.url + "ws") as ws:
        await _recv(ws)
        dash.publish({"t": 9.0, "utc": "", "type": "end", "result": "completed", "exit_code": 0})
        await dash.stop()  # before the broadcaster's next tick
        msg = await _recv(ws)
        assert msg["type"] == "batch" and msg["records"][0]["type"] == "end"
        closing = await asyncio.wait_for(ws.receive(), NET_TIMEOUT_S)
        assert closing.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)


async def test_cross_site_websocket_and_dns_rebinding_are_refused(dash: Dashboard) -> None:
    host = dash.url.split("//", 1)[1].strip("/")
    async with aiohttp.ClientSession() as s:
        # a web page from elsewhere, open in the operator's browser, tries to read the flight
        for origin in ("http://evil.example", "null", f"http://{host}.evil.example"):
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                await s.ws_connect(dash.url + "ws", headers={"Origin": origin})
            assert exc.value.status == 403, origin
        # a DNS name rebound to 127.0.0.1
        async with s.get(dash.url + "state.json", headers={"Host": "evil.example"}) as r:
            assert r.status == 421
        # the page's own origin, and the names an SSH tunnel gives, are fine
        port = host.rsplit(":", 1)[1]
        async with s.ws_connect(dash.url + "ws", headers={"Origin": f"http://{host}"}) as ws:
            assert (await _recv(ws))["type"] == "state"
        for name in (f"localhost:{port}", "127.0.0.1"):
            async with s.get(dash.url + "healthz", headers={"Host": name}) as r:
                assert r.status == 200, name


async def test_oversized_client_message_closes_only_that_client(
    dash: Dashboard, flight: Flight
) -> None:
    async with aiohttp.ClientSession() as s:
        good = await s.ws_connect(dash.url + "ws")
        bad = await s.ws_connect(dash.url + "ws")
        await _recv(good)
        await _recv(bad)
        await bad.send_str("x" * 10_000)
        for _ in range(100):  # the server closes it; batches may arrive before the close
            msg = await asyncio.wait_for(bad.receive(), NET_TIMEOUT_S)
            if msg.type != aiohttp.WSMsgType.TEXT:
                break
        assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
        assert (await _recv(good))["type"] == "batch"
        await good.close()
        await bad.close()
