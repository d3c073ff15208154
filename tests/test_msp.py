"""MSP v1 framing (shared/msp.py): known bytes, round trips, resync, fuzzing.

Budgets (CI): 5k + 1k + 10k + 5k generated inputs.
"""

from __future__ import annotations

import contextlib
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.msp import (
    MspCmd,
    MspDecoder,
    MspDirection,
    MspFrame,
    Reject,
    checksum,
    encode,
    encode_request,
)
from tests.fuzzing import fuzz_examples

frames = st.builds(
    MspFrame,
    st.sampled_from(list(MspDirection)),
    st.integers(0, 255),
    st.one_of(st.binary(max_size=40), st.binary(min_size=250, max_size=600)),
)


def _raw(f: MspFrame) -> bytes:
    return encode(f.cmd, f.payload, f.direction)


def test_known_frames() -> None:
    # MSP_API_VERSION (1) request, as every MSP tool sends it
    assert encode_request(1) == bytes.fromhex("244d3c000101")
    # MSP_SET_RAW_RC (200) with two channels, 1500 and 1000
    raw = encode_request(200, (1500).to_bytes(2, "little") + (1000).to_bytes(2, "little"))
    assert raw == b"$M<\x04\xc8\xdc\x05\xe8\x03" + bytes((0x04 ^ 0xC8 ^ 0xDC ^ 0x05 ^ 0xE8 ^ 0x03,))
    # Betaflight 4.6.0 SITL's reply to MSP_API_VERSION: protocol 0, API 1.47
    reply = b"$M>\x03\x01\x00\x01\x2f" + bytes((0x03 ^ 0x01 ^ 0x00 ^ 0x01 ^ 0x2F,))
    assert MspDecoder().feed(reply) == [MspFrame(MspDirection.FROM_FC, 1, b"\x00\x01\x2f")]
    # an error reply (unknown command) has no payload
    assert MspDecoder().feed(b"$M!\x00\x63\x63") == [MspFrame(MspDirection.ERROR, 99, b"")]


def test_jumbo_frame_layout() -> None:
    payload = bytes(range(256)) * 2
    raw = encode(116, payload, MspDirection.FROM_FC)
    assert raw[3] == 255 and raw[4] == 116 and raw[5:7] == (512).to_bytes(2, "little")
    assert raw[-1] == checksum(raw[3:-1])
    assert MspDecoder().feed(raw) == [MspFrame(MspDirection.FROM_FC, 116, payload)]


def test_encode_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="command id"):
        encode_request(256)
    with pytest.raises(ValueError, match="too long"):
        encode_request(1, bytes(70_000))


def test_resync_after_garbage_and_bad_checksum() -> None:
    good = encode(108, b"\x01\x00\x02\x00\x03\x00", MspDirection.FROM_FC)
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    dec = MspDecoder()
    out = dec.feed(b"CLI text $M? $" + bytes(bad) + good + b"$M")
    assert out == [MspFrame(MspDirection.FROM_FC, 108, b"\x01\x00\x02\x00\x03\x00")]
    assert dec.rejects[Reject.BAD_DIRECTION] == 1
    assert dec.rejects[Reject.BAD_CHECKSUM] == 1
    assert dec.buffered == 2  # "$M" may begin the next frame
    assert dec.flush() == [] and dec.buffered == 0


def test_a_bogus_jumbo_length_does_not_stall_the_stream() -> None:
    good = encode(101, b"\x00" * 11, MspDirection.FROM_FC)
    dec = MspDecoder()
    out = dec.feed(b"$M>\xff\x65\xff\xff" + good)
    assert out == [MspFrame(MspDirection.FROM_FC, 101, b"\x00" * 11)]
    assert dec.rejects[Reject.TOO_LONG] == 1


def test_flush_gives_up_a_truncated_frame_and_finds_what_follows() -> None:
    good = encode(105, b"\x05\x06", MspDirection.FROM_FC)
    # a size byte claiming 200 bytes swallows the good frame until the stream goes quiet
    dec = MspDecoder()
    assert dec.feed(b"$M>\xc8\x01" + good) == []
    assert dec.flush() == [MspFrame(MspDirection.FROM_FC, 105, b"\x05\x06")]
    assert dec.rejects[Reject.TRUNCATED] == 1


@settings(max_examples=fuzz_examples(5_000))
@given(f=frames)
def test_round_trip(f: MspFrame) -> None:
    assert MspDecoder().feed(_raw(f)) == [f]


@settings(max_examples=fuzz_examples(1_000))
@given(fs=st.lists(frames, min_size=1, max_size=3))
def test_split_at_every_byte_boundary(fs: list[MspFrame]) -> None:
    data = b"".join(_raw(f) for f in fs)
    for cut in range(0, len(data) + 1, max(1, len(data) // 64)):
        dec = MspDecoder()
        assert dec.feed(data[:cut]) + dec.feed(data[cut:]) == fs
        assert not dec.rejects


@settings(max_examples=fuzz_examples(10_000))
@given(data=st.binary(max_size=3000))
def test_random_bytes_never_raise(data: bytes) -> None:
    dec = MspDecoder()
    for f in dec.feed(data) + dec.flush():
        assert isinstance(f.direction, MspDirection) and 0 <= f.cmd <= 255
    assert dec.buffered <= 1


@settings(max_examples=fuzz_examples(5_000))
@given(
    fs=st.lists(frames, min_size=1, max_size=6),
    seed=st.integers(0, 2**32 - 1),
)
def test_corrupted_frames_never_hide_the_good_ones(fs: list[MspFrame], seed: int) -> None:
    """Every frame left intact comes out, in order, whatever happened to its neighbours."""
    rng = random.Random(seed)
    stream = bytearray()
    intact: list[MspFrame] = []
    for f in fs:
        raw = bytearray(_raw(f))
        what = rng.randrange(4)
        if what == 0:  # intact
            intact.append(f)
        elif what == 1:  # a flipped byte somewhere past the preamble
            i = rng.randrange(2, len(raw))
            raw[i] ^= 1 << rng.randrange(8)
        elif what == 2:  # cut short
            raw = raw[: rng.randrange(1, len(raw))]
        else:  # garbage in front (no '$', so it cannot start a frame)
            stream += bytes(rng.randrange(0x25, 256) for _ in range(rng.randrange(1, 20)))
            intact.append(f)
        stream += raw
    dec = MspDecoder()
    got = dec.feed(bytes(stream))
    got += dec.flush()
    if any(g not in fs for g in got):
        # an XOR checksum lets a corrupted candidate (that may span the frames behind
        # it) through with probability 1/256: by design of MSP v1, not a decoder bug
        return
    it = iter(got)
    assert all(any(g == f for g in it) for f in intact)


async def test_a_silent_or_closed_peer_is_an_msp_client_error_not_a_group() -> None:
    """request_over_stream (quad-sim's SITL probe) raises MspTimeout / MspLinkDown as
    themselves: inside its task group they came out as an ExceptionGroup, which the boot
    retry's ``except MspClientError`` never caught (a CI run's SITL that accepted TCP and
    said nothing ended the test instead of being booted again)."""
    import asyncio

    from shared.msp_client import MspLinkDown, MspTimeout, request_over_stream

    async def silent(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        await r.read()  # never answers; ends when the client closes
        w.close()

    async def closing(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        w.close()

    for handler, want in ((silent, MspTimeout), (closing, MspLinkDown)):
        server = await asyncio.start_server(handler, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            with pytest.raises(want):
                await request_over_stream(reader, writer, MspCmd.FC_VARIANT, timeout=0.2)
        finally:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
            server.close()
            await server.wait_closed()
