"""The client handshake (shared/handshake.py) in virtual time, against the relay's own
pure rules (relay/sessions.py): negotiation v2/v3 both ways, the v2 bytes a v2 ground
station sends and gets, the fallback from a v2 relay, what is not ours."""

from __future__ import annotations

import json
from pathlib import Path

from relay.sessions import Gate
from shared.envelope import (
    Direction,
    Opener,
    Session,
    seal_handshake,
    session_key,
)
from shared.frame import FrameError
from shared.handshake import FALLBACK_AFTER, Busy, ClientHandshake, Joined, Reply
from shared.ids import PROTOCOL_V2, PROTOCOL_V3
from shared.messages import Challenge, Hello, Join, JoinResponse, Message, Setpoint, decode, encode

VECTORS = json.loads((Path(__file__).parent / "data" / "sessions.json").read_text())
KEY = bytes(range(32))
NG = bytes(range(0xA0, 0xB0))
NR = bytes(range(0xB0, 0xC0))


class Clock:
    def __init__(self) -> None:
        self.us = 0

    def __call__(self) -> int:
        return self.us


class Relay:
    """The relay's side in virtual time: the Gate plus the daemon's one rule of the
    handshake (the CHALLENGE echoes the version only when the HELLO asked). ``v2_only``:
    a version-2 relay, which drops a 17-byte HELLO (``long_args``) and never answers it."""

    def __init__(self, clock: Clock, v2_only: bool = False, nonce_r: bytes = NR) -> None:
        self.gate = Gate(KEY, 0.5, 1.0, clock_us=clock, nonce=lambda: nonce_r)
        self.open_k = Opener(KEY, Direction.UPLINK).open
        self.v2_only = v2_only
        self.dropped = 0

    def receive(self, datagram: bytes, now: float) -> Message | None:
        msg = decode(self.open_k(datagram)[0])
        if isinstance(msg, Hello):
            if self.v2_only and msg.version is not None:
                self.dropped += 1
                return None
            version = msg.session_version(PROTOCOL_V2 if self.v2_only else PROTOCOL_V3)
            nr = self.gate.hello(msg.nonce_g, now, ("gs", 1), version)
            assert nr is not None
            return Challenge(msg.nonce_g, nr, None if msg.version is None else version)
        assert isinstance(msg, Join)
        joined = self.gate.join(msg.nonce_g, msg.nonce_r, ("gs", 1), now)
        assert joined is not None
        return JoinResponse(msg.nonce_g, msg.nonce_r, busy=not joined)


def down(msg: Message) -> Message:
    """A relay message as the ground station reads it (sealed with K, opened with K)."""
    data = seal_handshake(KEY, Direction.DOWNLINK, encode(msg, 1))
    return decode(Opener(KEY, Direction.DOWNLINK).open(data)[0])


def run_round(hs: ClientHandshake, relay: Relay, now: float) -> Joined | Busy | None:
    answer = relay.receive(hs.hello(now), now)
    if answer is None:
        return None
    step = hs.answer(down(answer), now + 0.05)
    assert isinstance(step, Reply)
    answer = relay.receive(step.datagram, now + 0.05)
    assert answer is not None
    done = hs.answer(down(answer), now + 0.1)
    assert isinstance(done, Joined | Busy)
    return done


def test_v3_ground_station_and_v3_relay_open_a_v3_session() -> None:
    clock = Clock()
    hs = ClientHandshake(KEY, nonce=lambda: NG, clock_us=clock)
    relay = Relay(clock)
    hello = hs.hello(0.0)
    assert decode(Opener(KEY, Direction.UPLINK).open(hello)[0]) == Hello(NG, 3)
    ch = relay.receive(hello, 0.0)
    assert isinstance(ch, Challenge) and ch.version == PROTOCOL_V3
    assert len(ch.encode_args()) == 33
    step = hs.answer(down(ch), 0.05)
    assert isinstance(step, Reply)
    answer = relay.receive(step.datagram, 0.05)
    done = hs.answer(down(answer), 0.1)  # type: ignore[arg-type]
    assert isinstance(done, Joined)
    s = done.session
    assert s.version == PROTOCOL_V3 and hs.relay_version == PROTOCOL_V3 and not hs.fell_back
    cur = relay.gate.current
    assert cur is not None and cur.version == PROTOCOL_V3
    assert s.key == cur.session.key == session_key(KEY, NG, NR, PROTOCOL_V3)
    assert s.key != session_key(KEY, NG, NR)  # the -v3 label
    clock.us = 1000
    assert cur.session.receive(s.seal(encode(Setpoint(0.0)))) == encode(Setpoint(0.0))


def test_v2_ground_station_sends_and_gets_v2_bytes() -> None:
    """version=2: the HELLO is the v2 vector byte for byte, the CHALLENGE has no version
    byte, the session key is the v2 vector's."""
    clock = Clock()
    hs = ClientHandshake(KEY, version=PROTOCOL_V2, nonce=lambda: NG, clock_us=clock)
    relay = Relay(clock)
    hello = hs.hello(0.0, seq=1)
    assert hello.hex() == VECTORS["handshake"][0]["datagram_hex"]
    ch = relay.receive(hello, 0.0)
    assert isinstance(ch, Challenge) and ch.version is None
    assert (
        seal_handshake(KEY, Direction.DOWNLINK, encode(ch, 1)).hex()
        == (VECTORS["handshake"][1]["datagram_hex"])
    )
    step = hs.answer(down(ch), 0.05)
    assert isinstance(step, Reply)
    done = hs.answer(down(relay.receive(step.datagram, 0.05)), 0.1)  # type: ignore[arg-type]
    assert isinstance(done, Joined) and done.session.version == PROTOCOL_V2
    assert done.session.key.hex() == VECTORS["session_key_hex"]
    assert relay.gate.current is not None and relay.gate.current.version == PROTOCOL_V2


def test_v3_ground_station_falls_back_to_a_v2_relay_and_stays_there() -> None:
    clock = Clock()
    hs = ClientHandshake(KEY, clock_us=clock)
    relay = Relay(clock, v2_only=True)
    t = 0.0
    for _ in range(FALLBACK_AFTER):  # v3 HELLOs: dropped by the v2 relay
        assert run_round(hs, relay, t) is None
        t += 0.5
    assert relay.dropped == FALLBACK_AFTER and not hs.fell_back
    done = run_round(hs, relay, t)  # the next round asks with a v2 HELLO
    assert isinstance(done, Joined) and done.session.version == PROTOCOL_V2
    assert hs.fell_back and hs.relay_version == PROTOCOL_V2
    relay.gate.current = None  # the relay restarted: a rejoin asks v2 at once
    again = run_round(hs, relay, t + 5.0)
    assert isinstance(again, Joined) and again.session.version == PROTOCOL_V2
    assert relay.dropped == FALLBACK_AFTER


def test_a_silent_relay_is_asked_v3_v3_v2_in_turn() -> None:
    hs = ClientHandshake(KEY)
    opener = Opener(KEY, Direction.UPLINK)
    asked = []
    for k in range(6):
        msg = decode(opener.open(hs.hello(k * 0.5))[0])
        assert isinstance(msg, Hello)
        asked.append(msg.version)
    assert asked == [3, 3, None, 3, 3, None]


def test_a_known_v3_relay_is_never_asked_v2_however_lossy() -> None:
    clock = Clock()
    hs = ClientHandshake(KEY, clock_us=clock)
    relay = Relay(clock)
    assert isinstance(run_round(hs, relay, 0.0), Joined)
    opener = Opener(KEY, Direction.UPLINK)
    for k in range(6):  # a long outage: every HELLO lost
        msg = decode(opener.open(hs.hello(10.0 + k * 0.5))[0])
        assert isinstance(msg, Hello) and msg.version == PROTOCOL_V3


def test_answers_that_are_not_ours_are_refused() -> None:
    clock = Clock()
    hs = ClientHandshake(KEY, nonce=lambda: NG, clock_us=clock)
    other = bytes(16)
    assert hs.answer(Challenge(NG, NR, 3), 0.0) is None  # no round yet
    hs.hello(0.0)
    assert hs.answer(Challenge(other, NR, 3), 0.0) is None  # another nonce_g
    assert hs.answer(JoinResponse(NG, NR), 0.0) is None  # no JOIN sent yet
    assert isinstance(hs.answer(Challenge(NG, NR, 3), 0.1), Reply)
    assert hs.answer(Challenge(NG, NR, 3), 0.1) is None  # a duplicate CHALLENGE
    assert hs.answer(JoinResponse(NG, other), 0.2) is None  # not our nonce_r
    assert hs.waited(0.6) == 0.6 - 0.1
    assert isinstance(hs.answer(JoinResponse(NG, NR, busy=True), 0.2), Busy)
    assert not hs.in_round
    assert hs.answer(JoinResponse(NG, NR), 0.3) is None  # the round is over


def test_busy_then_joined_after_the_holder_went_quiet() -> None:
    clock = Clock()
    relay = Relay(clock)
    first = ClientHandshake(KEY, clock_us=clock)
    assert isinstance(run_round(first, relay, 0.0), Joined)
    relay.gate.heard(("gs", 1), 1.0)
    relay.gate.challenges = Gate(KEY, 0.5, 1.0).challenges  # fresh nonce_r values
    second = ClientHandshake(KEY, clock_us=clock)
    assert isinstance(run_round(second, relay, 1.2), Busy)
    assert isinstance(run_round(second, relay, 1.6), Joined)  # silent 0.6 s: taken over


def test_bad_versions_are_rejected_on_the_wire() -> None:
    for args in (NG + b"\x00", NG + b"\x01"):
        try:
            Hello.decode_args(args)
        except FrameError as exc:
            assert str(exc.kind) == "bad_value"
        else:
            raise AssertionError("a version below 2 was accepted")
    assert Hello.decode_args(NG + b"\x09").session_version() == PROTOCOL_V3
    assert Hello.decode_args(NG).session_version() == PROTOCOL_V2
    assert Session(KEY, NG, NR, Direction.UPLINK).version == PROTOCOL_V2
