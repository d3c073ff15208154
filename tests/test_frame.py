"""Unit tests of the frame codec, the message layer and the stream decoder."""

from __future__ import annotations

import math

import pytest

from shared import messages as m
from shared.frame import (
    MAX_FRAME_LEN,
    Frame,
    FrameError,
    RejectKind,
    crc16,
    decode_frame,
    encode_frame,
)
from shared.ids import (
    Cmd,
    Module,
    ParamType,
    Status,
    VerticalMode,
    base_cmd,
    is_relay_level,
    is_response,
)
from shared.stream import StreamDecoder


def test_crc_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1


def test_frame_layout() -> None:
    raw = encode_frame(Frame(cmd=0x0B, seq=0x0201, args=b"\x04"))
    assert raw[:4] == bytes.fromhex("57c9b7a5")
    assert int.from_bytes(raw[4:6], "little") == len(raw) == 13
    assert raw[6] == 0x0B and raw[7] == 0 and raw[8:10] == b"\x01\x02"
    assert int.from_bytes(raw[-2:], "little") == crc16(raw[4:-2])


def test_largest_frame() -> None:
    f = Frame(cmd=1, args=bytes(MAX_FRAME_LEN - 12))
    assert decode_frame(encode_frame(f)) == f
    with pytest.raises(ValueError):
        Frame(cmd=1, args=bytes(MAX_FRAME_LEN - 11))


@pytest.mark.parametrize(
    ("data", "kind"),
    [
        (b"", RejectKind.TRUNCATED),
        (b"\x00" * 12, RejectKind.BAD_MAGIC),
        (bytes.fromhex("57c9b7a50b00010001007640"), RejectKind.BAD_LENGTH),
        (bytes.fromhex("57c9b7a50c00010001007641"), RejectKind.BAD_CRC),
        (bytes.fromhex("57c9b7a50d000b000700042f"), RejectKind.TRUNCATED),
        (bytes.fromhex("57c9b7a50c0001000100764000"), RejectKind.BAD_LENGTH),
    ],
)
def test_decode_frame_rejects(data: bytes, kind: RejectKind) -> None:
    with pytest.raises(FrameError) as exc:
        decode_frame(data)
    assert exc.value.kind == kind


def test_id_helpers() -> None:
    assert is_response(0x81) and not is_response(0x01)
    assert base_cmd(0x8B) == Cmd.REQUEST_MEASUREMENT
    assert is_relay_level(Cmd.RELAY_STATUS) and is_relay_level(0xA1)
    assert not is_relay_level(Cmd.SETPOINT)


@pytest.mark.parametrize(
    ("frame", "kind"),
    [
        (Frame(cmd=0x7F), RejectKind.UNKNOWN_CMD),
        (Frame(cmd=0x90), RejectKind.UNKNOWN_CMD),  # SETPOINT is never answered
        (Frame(cmd=0xA0), RejectKind.UNKNOWN_CMD),
        (Frame(cmd=Cmd.RESET, status=3), RejectKind.BAD_STATUS),
        (Frame(cmd=0x81, status=99), RejectKind.BAD_STATUS),
        (Frame(cmd=0x81, status=2, args=b"x"), RejectKind.LONG_ARGS),
        (Frame(cmd=Cmd.RESET, args=b"\x00"), RejectKind.LONG_ARGS),
        (Frame(cmd=Cmd.ENABLE_DEVICE), RejectKind.SHORT_ARGS),
        (Frame(cmd=Cmd.SET_CONFIG, args=b"\x05\x03\x00"), RejectKind.SHORT_ARGS),
        (Frame(cmd=Cmd.SETPOINT, args=bytes(16)), RejectKind.SHORT_ARGS),
        (Frame(cmd=Cmd.SETPOINT, args=bytes(16) + b"\x08"), RejectKind.BAD_VALUE),
        (Frame(cmd=Cmd.SETPOINT, args=bytes(22)), RejectKind.LONG_ARGS),
        (Frame(cmd=Cmd.SETPOINT_V, args=bytes(17)), RejectKind.SHORT_ARGS),
        (Frame(cmd=Cmd.SETPOINT_V, args=bytes(23)), RejectKind.LONG_ARGS),
        (Frame(cmd=Cmd.SETPOINT_V, args=bytes(22)), RejectKind.BAD_VALUE),  # mode 0 = power
        (Frame(cmd=Cmd.SETPOINT_V, args=bytes(17) + b"\x03" + bytes(4)), RejectKind.BAD_VALUE),
        (Frame(cmd=0x91), RejectKind.UNKNOWN_CMD),  # SETPOINT_V is never answered
        (Frame(cmd=Cmd.OUTPUT, args=b"\x06\x02" + bytes(4)), RejectKind.SHORT_ARGS),
        (Frame(cmd=Cmd.LIST_PARAM, args=b"\x05\x00\x00"), RejectKind.LONG_ARGS),
        (Frame(cmd=0x85, args=b"\x03\x01"), RejectKind.SHORT_ARGS),
        (Frame(cmd=0x86, args=b"\x01\x02\x02\xff\xfe"), RejectKind.BAD_VALUE),
        (Frame(cmd=0x87, args=b"\x01\x00\x07\x00\x00\x00\x00\x00"), RejectKind.BAD_VALUE),
        (Frame(cmd=Cmd.RELAY_STATUS, args=b"\x09" + bytes(25)), RejectKind.BAD_VALUE),
    ],
)
def test_message_layer_rejects(frame: Frame, kind: RejectKind) -> None:
    with pytest.raises(FrameError) as exc:
        m.from_frame(frame)
    assert exc.value.kind == kind


@pytest.mark.parametrize(
    "values",
    [
        {"power": math.nan},
        {"power": 1.5},
        {"power": -0.1},
        {"power": 0.5, "angle_x": 91.0},
        {"power": 0.5, "angle_y": math.inf},
        {"power": 0.5, "angle_z": 181.0},
        {"power": 0.5, "flags": 8},
    ],
)
def test_bad_setpoints_cannot_be_built_or_decoded(values: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        m.Setpoint(**values)  # type: ignore[arg-type]
    ok = m.Setpoint(0.5)
    args = bytearray(ok.encode_args())
    import struct

    merged = {"power": 0.5, "angle_x": 0.0, "angle_y": 0.0, "angle_z": 0.0, "flags": 0, **values}
    args[:] = struct.pack(
        "<ffffB",
        merged["power"],
        merged["angle_x"],
        merged["angle_y"],
        merged["angle_z"],
        int(merged["flags"]),
    )
    with pytest.raises(FrameError) as exc:
        m.from_frame(Frame(cmd=Cmd.SETPOINT, args=bytes(args)))
    assert exc.value.kind == RejectKind.BAD_VALUE


def test_set_config_value_types() -> None:
    msg = m.SetConfig.i32(Module.ATTITUDE_CTRL, 1, -7)
    assert msg.value_as(ParamType.I32) == -7
    assert m.SetConfig.f32(5, 3, 1.5).value_as(ParamType.F32) == 1.5


def test_list_param_optional_first() -> None:
    assert m.ListParam(5).encode_args() == b"\x05"
    assert m.ListParam(5, 3).encode_args() == b"\x05\x03"
    assert m.ListParam.decode_args(b"\x05") == m.ListParam(5, 0)


def test_list_param_fill_stops_at_frame_size() -> None:
    params = [
        m.ParamInfo(i, ParamType.F32, 1.0, f"param_with_a_long_name_{i:03d}") for i in range(100)
    ]
    first = m.ListParamResponse.fill(params)
    assert 0 < len(first.params) < 100
    assert len(m.encode(first)) <= MAX_FRAME_LEN
    rest = m.ListParamResponse.fill(params[len(first.params) :])
    assert rest.params[0].param == len(first.params)


def test_error_response_needs_error() -> None:
    with pytest.raises(ValueError):
        m.ErrorResponse(Cmd.RESET, Status.OK)


def test_stream_counts_and_resyncs() -> None:
    good = encode_frame(Frame(cmd=Cmd.RESET, seq=5))
    bad_len = bytes.fromhex("57c9b7a5ff7f")  # length 32767
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    dec = StreamDecoder()
    assert dec.feed(b"junk" + bad_len + bytes(bad_crc) + good) == [Frame(cmd=Cmd.RESET, seq=5)]
    assert dec.rejects[RejectKind.BAD_LENGTH] == 1
    assert dec.rejects[RejectKind.BAD_CRC] == 1
    assert dec.garbage_bytes > 0


def test_corrupt_frame_does_not_swallow_the_next() -> None:
    # A header claiming 200 bytes, then a good frame: the good frame comes out
    # once enough bytes show the big candidate to be bad (or on flush).
    fake = bytes.fromhex("57c9b7a5c800")
    good = encode_frame(Frame(cmd=Cmd.LIST_ACTIVE, seq=1))
    dec = StreamDecoder()
    assert dec.feed(fake + good) == []
    assert dec.flush() == [Frame(cmd=Cmd.LIST_ACTIVE, seq=1)]
    assert dec.rejects[RejectKind.TRUNCATED] == 1
    dec2 = StreamDecoder()
    assert dec2.feed(fake + good + bytes(300)) == [Frame(cmd=Cmd.LIST_ACTIVE, seq=1)]


def test_buffer_stays_bounded() -> None:
    dec = StreamDecoder()
    dec.feed(bytes(100_000))
    assert dec.buffered <= 3
    dec.feed(bytes.fromhex("57c9b7a5ff01") + bytes(10_000))  # length 511, never valid
    assert dec.buffered < MAX_FRAME_LEN


@pytest.mark.parametrize(
    ("mode", "target"),
    [
        (1, math.nan),
        (1, m.MAX_CLIMB_MPS * 1.01),
        (1, -m.MAX_CLIMB_MPS * 1.01),
        (2, -0.5),
        (2, m.MAX_HEIGHT_M + 1.0),
        (2, math.inf),
    ],
)
def test_bad_vertical_setpoints_cannot_be_built_or_decoded(mode: int, target: float) -> None:
    """SETPOINT_V range checks at decode: a bad climb rate or height is a bad frame."""
    import struct

    with pytest.raises(ValueError):
        m.Setpoint(0.5, mode=VerticalMode(mode), target=target)
    args = struct.pack("<ffffBBf", 0.5, 0.0, 0.0, 0.0, 1, mode, target)
    with pytest.raises(FrameError) as exc:
        m.from_frame(Frame(cmd=Cmd.SETPOINT_V, args=args))
    assert exc.value.kind == RejectKind.BAD_VALUE


def test_power_setpoint_keeps_the_v2_frame_and_vertical_ones_use_0x11() -> None:
    sp = m.Setpoint(0.5, 1.0, -2.0, 3.0, 1)
    assert sp.cmd == Cmd.SETPOINT and len(sp.encode_args()) == 17
    assert m.encode(sp, 7) == encode_frame(
        Frame(Cmd.SETPOINT, 7, 0, struct_pack_setpoint(0.5, 1.0, -2.0, 3.0, 1))
    )
    v = m.Setpoint(1.0, 0.0, 5.0, 0.0, 1, VerticalMode.HEIGHT, 3.0)
    assert v.cmd == Cmd.SETPOINT_V and v.vertical and len(v.encode_args()) == 22
    assert m.decode(m.encode(v)) == v
    assert m.Setpoint(0.5, flags=4).hold
    with pytest.raises(ValueError):
        m.Setpoint(0.5, target=1.0)  # a power-mode setpoint has no target


def struct_pack_setpoint(*values: float) -> bytes:
    import struct

    return struct.pack("<ffffB", *values[:4], int(values[4]))
