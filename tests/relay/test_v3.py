"""Protocol v3 against the real `relay` on a real pty and loopback UDP (PROTOCOL.md 8):
negotiation both ways, and a v2 ground station that sees v2 bytes only."""

from __future__ import annotations

from shared.ids import PROTOCOL_V2, PROTOCOL_V3, Cmd
from shared.messages import Challenge, from_frame
from tests.relay.conftest import Rig
from tests.relay.helpers import Ground


def _challenges(g: Ground) -> list[Challenge]:
    return [m for _, f in g.frames() if isinstance(m := from_frame(f), Challenge)]


async def _join(g: Ground, rig: Rig) -> None:
    """Join, retrying BUSY (at the next status of the rig's own ground station) while
    that session is still live (it goes quiet link_timeout after its last datagram)."""
    for _ in range(6):
        if await g.join():
            return
        await rig.ground.next_status()
    raise AssertionError("BUSY for too long")


async def test_negotiation_v2_and_v3_with_the_real_relay(rig: Rig) -> None:
    """The rig's v2 ground station got a 32-byte CHALLENGE and 26-byte statuses in a v2
    session; a v3 ground station gets the version echoed and a v3 session (-v3 key)."""
    v2 = rig.ground
    ch2 = [f for _, f in v2.frames() if f.cmd == Cmd.CHALLENGE]
    assert [len(f.args) for f in ch2] == [32]
    assert all(len(f.args) == 26 for _, f in v2.frames() if f.cmd == Cmd.RELAY_STATUS)
    assert v2.session is not None and v2.session.version == PROTOCOL_V2
    assert "session 1 (v2) started" in rig.relay.log()
    v3 = await Ground.open(rig.key, rig.relay.listen, version=PROTOCOL_V3)
    try:
        await _join(v3, rig)
        assert v3.session is not None and v3.session.version == PROTOCOL_V3
        assert {c.version for c in _challenges(v3)} == {PROTOCOL_V3}
        assert v3.session_statuses()  # opened with the -v3 session key
        assert "session 2 (v3) started" in rig.relay.log()
    finally:
        v3.close()
