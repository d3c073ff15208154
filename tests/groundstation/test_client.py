"""LinkClient on real loopback UDP: matching, timeouts, retries, junk; CLI usage errors."""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.client import (
    ControllerError,
    LinkClient,
    LinkError,
    RequestTimeout,
)
from shared.envelope import (
    Direction,
    generate_key,
    seal,
    seal_handshake,
    session_key,
    write_key_file,
)
from shared.ids import PROTOCOL_V2, PROTOCOL_V3, Cmd, Module, RelayState, Status
from shared.messages import (
    ErrorResponse,
    ListActive,
    ListActiveResponse,
    MeasurementResponse,
    RelayStatus,
    RequestMeasurement,
    encode,
)
from shared.models import HostPort
from shared.schedule import Periodic

from .fakepeer import FakePeer, start_peer
from .helpers import TABLES, run_gs

KEY = generate_key()


@pytest.fixture
async def peer() -> AsyncIterator[FakePeer]:
    p, beat = await start_peer(KEY)
    yield p
    beat.cancel()
    assert p.transport is not None
    p.transport.close()


@pytest.fixture
async def client(peer: FakePeer) -> AsyncIterator[LinkClient]:
    c = LinkClient(HostPort(host="127.0.0.1", port=peer.port), KEY)
    await c.open()
    yield c
    c.close()


async def test_link_check_and_pipelined_requests(peer: FakePeer, client: LinkClient) -> None:
    st_ = await client.check_link(2.0)
    assert st_.state == RelayState.LINKED and st_.serial_up
    futs = [client.submit(RequestMeasurement(Module.IMU_HORIZON)) for _ in range(20)]
    res = await asyncio.gather(*futs)
    assert all(isinstance(r, MeasurementResponse) and r.values[0] == 1.0 for r in res)
    snap = client.stats.snapshot()
    assert snap.responses == 20 and snap.loss_pct == 0.0 and snap.rtt_p50_ms is not None


async def test_timeout_retry_and_error_status(peer: FakePeer, client: LinkClient) -> None:
    await client.check_link(2.0)
    peer.answer = False
    with pytest.raises(RequestTimeout, match=r"3 x 0\.1 s"):
        await client.request(RequestMeasurement(Module.PWM_OUT), 0.1, retries=2)
    assert client.stats.timeouts == 3 and client.stats.snapshot().loss_pct == 100.0
    assert peer.requests.count(Cmd.REQUEST_MEASUREMENT) == 3
    # a late answer to a timed-out request is counted as unmatched, not delivered
    assert peer.transport is not None and peer.peer is not None
    peer.answer = True
    fut = client.submit(ListActive(), 1.0)
    seq = client.pending.last_seq
    peer.send(ErrorResponse(Cmd.LIST_ACTIVE, Status.NOT_ALLOWED), seq)
    with pytest.raises(ControllerError, match="LIST_ACTIVE answered NOT_ALLOWED"):
        await fut
    peer.send(ListActiveResponse((1, 2)), seq)  # a duplicate
    await client.wait_status(1.0)
    assert client.rejects["unmatched"] >= 1


async def test_v3_session_with_a_v3_relay(peer: FakePeer, client: LinkClient) -> None:
    peer.version = PROTOCOL_V3
    await client.check_link(2.0)
    assert client.version == PROTOCOL_V3
    assert peer.session is not None and peer.session.key == client.session.key  # type: ignore[union-attr]


async def test_v3_client_falls_back_to_a_v2_relay_and_says_so_once(
    peer: FakePeer, client: LinkClient, caplog: pytest.LogCaptureFixture
) -> None:
    peer.v2_only = True
    await client.check_link(3.0)
    assert client.version == PROTOCOL_V2
    said = [r for r in caplog.records if "speaks protocol v2 only" in r.getMessage()]
    assert len(said) == 1
    hellos = peer.handshakes.count(Cmd.HELLO)
    await client.join(2.0)  # a rejoin asks v2 at once, and says nothing again
    assert client.version == PROTOCOL_V2 and peer.handshakes.count(Cmd.HELLO) == hellos + 1
    assert len([r for r in caplog.records if "speaks protocol v2 only" in r.getMessage()]) == 1


async def test_silent_relay_and_junk_are_refused(peer: FakePeer, client: LinkClient) -> None:
    peer.serial_up = False
    with pytest.raises(LinkError, match="serial link to the flight controller is down"):
        await client.check_link(1.0)
    peer.serial_up = True
    peer.state = RelayState.FAILSAFE
    with pytest.raises(LinkError, match="FAILSAFE"):
        await client.check_link(3.0)  # in the session: the next status (2 a second)
    # a status sealed with another key, in the wrong direction, with K (the dial-mode
    # hint), another session's, or junk: never counts as the relay's state
    assert peer.transport is not None and client.session is not None
    frame = encode(RelayStatus(RelayState.LANDED, True))
    here = client._transport.get_extra_info("sockname")  # type: ignore[union-attr]
    client.status = None
    s_key = client.session.key
    peer.mute = True  # only what this test sends
    for forged in (
        seal(generate_key(), Direction.DOWNLINK, frame, 10**7),
        seal(s_key, Direction.UPLINK, frame, 10**7),
        seal(KEY, Direction.DOWNLINK, frame, 10**7),
        seal(session_key(KEY, bytes(16), bytes(16)), Direction.DOWNLINK, frame, 10**7),
        b"\x00" * 40,
        seal_handshake(KEY, Direction.DOWNLINK, frame),
    ):
        peer.transport.sendto(forged, here)
    genuine = seal(s_key, Direction.DOWNLINK, frame, client.session.freshness.high + 1)
    peer.transport.sendto(genuine, here)
    assert await client.wait_status(2.0) is not None  # loopback keeps the order
    assert client.rejects["envelope"] == 5 and client.rejects["hint"] == 1
    peer.transport.sendto(genuine, here)  # replayed
    peer.mute = False
    assert await client.wait_status(2.0) is not None
    assert client.rejects["replay"] == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_datagram_fuzz_never_raises(data: bytes) -> None:
    c = LinkClient(HostPort(host="127.0.0.1", port=9), KEY)
    c._on_datagram(data)
    c._on_datagram(seal(KEY, Direction.DOWNLINK, data, 5 + len(data)))
    c._on_datagram(seal_handshake(KEY, Direction.DOWNLINK, data))
    assert sum(c.rejects.values()) >= 3 and c.status is None and c.session is None


async def test_periodic_skips_instead_of_bursting() -> None:
    ks: list[int] = []
    loop = asyncio.get_running_loop()

    def tick(k: int) -> bool:
        ks.append(k)
        if k == 2:
            t_end = loop.time() + 0.35  # a stall of 3.5 periods inside one tick
            while loop.time() < t_end:
                pass
        return len(ks) < 6

    p = Periodic(0.1, tick)
    await p.run()
    assert ks[:3] == [0, 1, 2] and ks[3] >= 5 and p.stats.skipped >= 2
    assert ks == sorted(set(ks))


async def test_usage_errors_are_one_line(tmp_path: Path) -> None:
    t = str(TABLES / "thesis-table1.csv")
    cases = [
        ["fly", t],
        ["fly", t, "--relay", "nohost", "--key", "k"],
        ["fly", t, "--sim", "--relay", "127.0.0.1:1"],
        ["fly", t, "--sim", "--failsafe-power", "2"],
        ["fly", t, "--sim", "--max-tilt", "120"],
        ["bogus"],
    ]
    for args in cases:
        r = await run_gs(*args)
        assert r.rc == 2, (args, r.err)
        assert len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err, r.err
    key = tmp_path / "key"
    r = await run_gs("keygen", str(key))
    assert r.rc == 0 and (key.stat().st_mode & 0o777) == 0o600
    r = await run_gs("keygen", str(key))
    assert r.rc == 2 and "already exists" in r.err
    os.chmod(key, 0o644)
    r = await run_gs("modules", "--relay", "127.0.0.1:9", "--key", str(key))
    assert r.rc == 2 and "chmod 600" in r.err
    write_key_file(tmp_path / "k2")
    r = await run_gs(
        "fly", str(tmp_path / "nope.csv"), "--relay", "127.0.0.1:9", "--key", str(tmp_path / "k2")
    )
    assert r.rc == 2 and "nope.csv: No such file or directory" in r.err
