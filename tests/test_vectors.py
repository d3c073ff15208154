"""The protocol's reference frames and envelopes (docs/PROTOCOL.md), byte for byte, and
the project's own v2 handshake and session vectors.

``tests/data/frames.json`` is a copy of the project's reference vectors so the suite
stands alone on a fresh clone; ``tests/data/sessions.json`` holds sealed handshake and
session datagrams for a fixed K, nonces and counters.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from pathlib import Path
from typing import Any

import pytest

from shared import messages as m
from shared.envelope import Direction, Session, open_datagram, seal, session_key
from shared.frame import Frame, decode_frame, encode_frame
from shared.ids import Cmd, RelayState, Status
from shared.stream import StreamDecoder

VECTORS: dict[str, Any] = json.loads((Path(__file__).parent / "data" / "frames.json").read_text())
KEY = bytes.fromhex(VECTORS["key_hex"])


@pytest.mark.parametrize("vec", VECTORS["frames"], ids=lambda v: v["name"])
def test_frame_vectors_byte_for_byte(vec: dict[str, Any]) -> None:
    raw = bytes.fromhex(vec["hex"])
    frame = decode_frame(raw)
    assert (frame.cmd, frame.seq, frame.status) == (vec["cmd"], vec["seq"], vec["status"])
    if "args_hex" in vec:
        assert frame.args.hex() == vec["args_hex"]
    assert encode_frame(frame) == raw
    msg = m.from_frame(frame)
    assert m.encode(msg, vec["seq"]) == raw
    if frame.cmd == Cmd.SETPOINT:
        assert isinstance(msg, m.Setpoint)
        assert msg.power == m.f32(vec["power"])
        assert (msg.angle_x, msg.angle_y, msg.angle_z) == (
            vec["angle_x"],
            vec["angle_y"],
            vec["angle_z"],
        )
        assert msg.flags == vec["flags"]
        # Built from the fields, not from the bytes:
        built = m.Setpoint(
            vec["power"], vec["angle_x"], vec["angle_y"], vec["angle_z"], vec["flags"]
        )
        assert m.encode(built, vec["seq"]) == raw


def test_typed_messages_match_vectors() -> None:
    by_name = {v["name"]: bytes.fromhex(v["hex"]) for v in VECTORS["frames"]}
    assert m.encode(m.Reset(), 1) == by_name["RESET request, seq 1"]
    assert m.encode(m.Ack(Cmd.RESET), 1) == by_name["RESET response OK, seq 1"]
    assert (
        m.encode(m.SetConfig.f32(5, 3, 1.5), 258)
        == by_name["SET_CONFIG AttitudeCtrl param 3 = 1.5, seq 258"]
    )
    assert (
        m.encode(m.ErrorResponse(Cmd.SET_CONFIG, Status.UNKNOWN_PARAM), 258)
        == by_name["SET_CONFIG response UNKNOWN_PARAM, seq 258"]
    )
    assert m.encode(m.RequestMeasurement(4), 7) == by_name["REQUEST_MEASUREMENT IMU_HORIZON, seq 7"]


@pytest.mark.parametrize("vec", VECTORS["envelopes"], ids=lambda v: v["name"])
def test_envelope_vectors(vec: dict[str, Any]) -> None:
    direction = Direction.UPLINK if vec["direction"] == "U" else Direction.DOWNLINK
    frame = bytes.fromhex(vec["frame_hex"])
    datagram = bytes.fromhex(vec["datagram_hex"])
    assert seal(KEY, direction, frame, vec["counter"]) == datagram
    assert open_datagram(KEY, direction, datagram) == (frame, vec["counter"])


def test_relay_status_vector_fields() -> None:
    vec = VECTORS["envelopes"][1]
    msg = m.decode(bytes.fromhex(vec["frame_hex"]))
    assert msg == m.RelayStatus(
        state=RelayState.LINKED,
        serial_up=True,
        uptime_ms=12345,
        rx_accepted=100,
        rx_rejected=2,
        serial_tx_frames=98,
        serial_rx_frames=10,
        failsafe_count=0,
    )


def test_corrupt_stream_yields_exactly_the_reset() -> None:
    dec = StreamDecoder()
    frames = dec.feed(bytes.fromhex(VECTORS["corrupt_stream"]["hex"])) + dec.flush()
    assert frames == [Frame(cmd=Cmd.RESET, seq=9)]
    assert sum(dec.rejects.values()) >= 1


# ------------------------------------------------------------------ v2 sessions

SESSIONS: dict[str, Any] = json.loads(
    (Path(__file__).parent / "data" / "sessions.json").read_text()
)
"""Sealed handshake and session datagrams (``tests/data/sessions.json``, docs/PROTOCOL.md)."""


def _independent_seal(key: bytes, direction: str, frame: bytes, counter: int) -> bytes:
    """The envelope straight from the spec's formula, without shared.envelope."""
    c = counter.to_bytes(8, "little")
    d = b"U" if direction == "U" else b"D"
    return frame + c + hmac.new(key, d + frame + c, hashlib.sha256).digest()[:16]


def test_session_key_vector() -> None:
    k = bytes.fromhex(SESSIONS["key_hex"])
    ng, nr = bytes.fromhex(SESSIONS["nonce_g_hex"]), bytes.fromhex(SESSIONS["nonce_r_hex"])
    want = bytes.fromhex(SESSIONS["session_key_hex"])
    assert hmac.new(k, b"quadlink-session-v2" + ng + nr, hashlib.sha256).digest() == want
    assert session_key(k, ng, nr) == want


@pytest.mark.parametrize(
    "vec", SESSIONS["handshake"] + SESSIONS["session"], ids=lambda v: f"{v['key']} {v['name']}"
)
def test_session_vectors_byte_for_byte(vec: dict[str, Any]) -> None:
    key = bytes.fromhex(SESSIONS["key_hex" if vec["key"] == "K" else "session_key_hex"])
    direction = Direction.UPLINK if vec["direction"] == "U" else Direction.DOWNLINK
    frame = bytes.fromhex(vec["frame_hex"])
    datagram = bytes.fromhex(vec["datagram_hex"])
    assert _independent_seal(key, vec["direction"], frame, vec["counter"]) == datagram
    assert seal(key, direction, frame, vec["counter"]) == datagram
    assert open_datagram(key, direction, datagram) == (frame, vec["counter"])
    assert (vec["counter"] == 0) == (vec["key"] == "K")  # counter 0 is the handshake's
    msg = m.decode(frame)
    assert m.encode(msg, vec["seq"]) == frame


def test_handshake_vectors_carry_the_nonces() -> None:
    ng, nr = bytes.fromhex(SESSIONS["nonce_g_hex"]), bytes.fromhex(SESSIONS["nonce_r_hex"])
    msgs = [m.decode(bytes.fromhex(v["frame_hex"])) for v in SESSIONS["handshake"]]
    assert msgs[:5] == [
        m.Hello(ng),
        m.Challenge(ng, nr),
        m.Join(ng, nr),
        m.JoinResponse(ng, nr),
        m.JoinResponse(ng, nr, busy=True),
    ]
    busy = bytes.fromhex(SESSIONS["handshake"][4]["frame_hex"])
    assert busy[7] == Status.BUSY  # the status byte of the frame


def test_session_vectors_open_in_a_session() -> None:
    """The session's receivers accept the vectors in order (counters rise, all fresh)."""
    k = bytes.fromhex(SESSIONS["key_hex"])
    ng, nr = bytes.fromhex(SESSIONS["nonce_g_hex"]), bytes.fromhex(SESSIONS["nonce_r_hex"])
    clock = [0]
    relay = Session(k, ng, nr, Direction.UPLINK, clock_us=lambda: clock[0])
    gs = Session(k, ng, nr, Direction.DOWNLINK, clock_us=lambda: clock[0])
    for vec in SESSIONS["session"]:
        clock[0] = vec["counter"]
        rx = relay if vec["direction"] == "U" else gs
        assert rx.receive(bytes.fromhex(vec["datagram_hex"])) == bytes.fromhex(vec["frame_hex"])
