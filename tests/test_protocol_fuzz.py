"""Property tests of the frame codec, the message layer and the stream decoder.

Budgets (CI): 20k + 5k + 30k + 20k + 10k + 10k + 10k (v2 handshake frames) here and
10k in test_envelope.py: 115,000 generated inputs in all.
"""

from __future__ import annotations

import contextlib
import random

from hypothesis import given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared.frame import Frame, FrameError, decode_frame, encode_frame
from shared.ids import Status
from shared.stream import StreamDecoder
from tests.fuzzing import fuzz_examples
from tests.strategies import messages, raw_frames, small_frames


@settings(max_examples=fuzz_examples(20_000))
@given(msg=messages, seq=st.integers(0, 0xFFFF))
def test_every_message_round_trips(msg: m.Message, seq: int) -> None:
    raw = m.encode(msg, seq)
    frame = decode_frame(raw)
    assert frame.seq == seq
    assert m.from_frame(frame) == msg
    assert encode_frame(frame) == raw


@settings(max_examples=fuzz_examples(5_000))
@given(frames=st.lists(small_frames, min_size=1, max_size=4))
def test_split_at_every_byte_boundary(frames: list[Frame]) -> None:
    data = b"".join(encode_frame(f) for f in frames)
    for cut in range(len(data) + 1):
        dec = StreamDecoder()
        assert dec.feed(data[:cut]) + dec.feed(data[cut:]) == frames
        assert not dec.rejects


@settings(max_examples=fuzz_examples(30_000))
@given(data=st.binary(max_size=2000))
def test_random_bytes_never_raise(data: bytes) -> None:
    dec = StreamDecoder()
    frames = dec.feed(data) + dec.flush()
    assert dec.buffered < 4  # nothing is held back after a flush but a partial magic
    for f in frames:
        with contextlib.suppress(FrameError):
            m.from_frame(f)
    with contextlib.suppress(FrameError):
        m.from_frame(decode_frame(data))


_GARBAGE = st.binary(min_size=1, max_size=40)


@st.composite
def corrupted_streams(draw: st.DrawFn) -> tuple[bytes, list[Frame]]:
    """A stream of valid frames, some mutated: flipped bits, cut, duplicated, garbage between."""
    frames = draw(st.lists(small_frames, min_size=1, max_size=6))
    rng = random.Random(draw(st.integers(0, 2**32 - 1)))
    out = bytearray()
    for f in frames:
        raw = bytearray(encode_frame(f))
        op = rng.randrange(6)
        if op == 1:  # flip 1..3 bits
            for _ in range(rng.randint(1, 3)):
                i = rng.randrange(len(raw))
                raw[i] ^= 1 << rng.randrange(8)
        elif op == 2:  # cut short
            raw = raw[: rng.randrange(len(raw))]
        elif op == 3:  # duplicated
            raw = raw + raw
        elif op == 4:  # garbage before
            raw = bytearray(draw(_GARBAGE)) + raw
        elif op == 5:  # a random slice of another frame before it
            other = encode_frame(frames[rng.randrange(len(frames))])
            a = rng.randrange(len(other))
            raw = bytearray(other[a : rng.randrange(a, len(other) + 1)]) + raw
        out += raw
    return bytes(out), frames


@settings(max_examples=fuzz_examples(20_000))
@given(case=corrupted_streams(), tail=small_frames, chunk=st.integers(1, 64))
def test_corruption_never_invents_frames_and_recovers_after_a_pause(
    case: tuple[bytes, list[Frame]], tail: Frame, chunk: int
) -> None:
    data, sent = case
    dec = StreamDecoder()
    got: list[Frame] = []
    for i in range(0, len(data), chunk):
        got += dec.feed(data[i : i + chunk])
    got += dec.flush()  # the link goes quiet: what never completed is dropped
    assert all(f in sent for f in got), "decoder yielded a frame that was never sent"
    assert dec.feed(encode_frame(tail)) == [tail], "the next valid frame was not recovered"


_NO_MAGIC = st.binary(max_size=300).filter(lambda b: b"\x57\xc9\xb7\xa5" not in b)


@settings(max_examples=fuzz_examples(10_000))
@given(garbage=_NO_MAGIC, frames=st.lists(small_frames, min_size=1, max_size=3))
def test_valid_frames_right_after_garbage_are_recovered(
    garbage: bytes, frames: list[Frame]
) -> None:
    data = garbage + b"".join(encode_frame(f) for f in frames)
    dec = StreamDecoder()
    assert dec.feed(data) == frames


@settings(max_examples=fuzz_examples(10_000))
@given(frame=raw_frames)
def test_arbitrary_frames_decode_or_reject_cleanly(frame: Frame) -> None:
    raw = encode_frame(frame)
    assert decode_frame(raw) == frame
    try:
        msg = m.from_frame(frame)
    except FrameError:
        return
    # Whatever the message layer accepts, it re-encodes to the same meaning.
    assert m.from_frame(m.to_frame(msg, frame.seq)) == msg


@settings(max_examples=fuzz_examples(10_000))
@given(
    cmd=st.sampled_from([0x21, 0x22, 0x23, 0xA1, 0xA2, 0xA3, 0x85, 0x8A]),
    status=st.integers(0, 255),
    args=st.one_of(st.binary(max_size=40), st.binary(min_size=32, max_size=32)),
)
def test_handshake_frames_never_raise_and_busy_is_join_only(
    cmd: int, status: int, args: bytes
) -> None:
    """v2's handshake messages: any bytes decode to the message or a FrameError; only a
    JOIN response may carry BUSY, and then (unlike other errors) it keeps its nonces."""
    frame = Frame(cmd=cmd, status=status, args=args)
    try:
        msg = m.from_frame(frame)
    except FrameError:
        return
    assert m.encode(msg, frame.seq) == encode_frame(frame)
    if status == Status.BUSY:
        assert isinstance(msg, m.JoinResponse) and msg.busy
        assert msg.nonce_g + msg.nonce_r == args
