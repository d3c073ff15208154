"""Fuzz of the relay's datagram path, in process: it never raises, and nothing reaches
the serial link that was not sealed with the current session's key and is not a valid
request frame (handshake datagrams, other sessions' and unauthenticated ones never do)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from relay.config import RelayConfig
from relay.daemon import Relay
from relay.notify import Notifier
from shared.envelope import (
    Direction,
    Opener,
    Session,
    generate_key,
    new_nonce,
    open_datagram,
    seal,
    seal_handshake,
    write_key_file,
)
from shared.frame import FrameError, decode_frame
from shared.ids import Module
from shared.messages import (
    Challenge,
    Hello,
    Join,
    ListParam,
    Output,
    RequestMeasurement,
    SetConfig,
    Setpoint,
    encode,
    from_frame,
)
from tests.fuzzing import fuzz_examples

VALID = [
    encode(Setpoint(0.25, 1.0, -1.0, 30.0, 1), 1),
    encode(Setpoint(0.0), 2),
    encode(RequestMeasurement(Module.MPU6050), 3),
    encode(SetConfig.i32(Module.CONFIG_PARAM, 1, 7), 4),
    encode(ListParam(Module.ATTITUDE_CTRL), 5),
    encode(Output(Module.PWM_OUT, (0.1, 0.2, 0.3, 0.4)), 6),
    encode(Hello(bytes(16)), 7),
    encode(Join(bytes(16), bytes(range(16))), 8),
    encode(Challenge(bytes(16), bytes(16)), 9),
]


def _mutate(data: bytes, pos: int, value: int, cut: int) -> bytes:
    b = bytearray(data)
    b[pos % len(b)] ^= value or 1
    return bytes(b[: len(b) - cut]) if cut else bytes(b)


async def test_datagram_path_never_forwards_unsealed_or_invalid(tmp_path: Path) -> None:
    key_path = tmp_path / "k"
    key = write_key_file(key_path)
    cfg = RelayConfig(
        serial=str(tmp_path / "absent"),
        listen="127.0.0.1:0",  # type: ignore[arg-type]
        key=key_path,
    )
    relay = Relay(cfg, key, Notifier({}))
    forwarded: list[bytes] = []

    def fake_send(data: bytes, *, setpoint: bool = False, t_in: float | None = None) -> bool:
        forwarded.append(data)
        return True

    relay.backend.send = fake_send  # type: ignore[method-assign]
    gate = relay.gate
    assert gate is not None
    addr = ("127.0.0.1", 40000)
    # An earlier session (recorded by an attacker), then ours.
    sessions = []
    for _ in range(2):
        nonce_g = new_nonce()
        nonce_r = gate.hello(nonce_g, relay.loop.time())
        assert nonce_r is not None
        relay.on_datagram(
            seal_handshake(key, Direction.UPLINK, encode(Join(nonce_g, nonce_r))), addr
        )
        sessions.append(Session(key, nonce_g, nonce_r, Direction.DOWNLINK))
        assert gate.current is not None
        gate.current.last_accepted -= cfg.link_timeout  # silent: the next JOIN takes over
    old, ours = sessions
    assert gate.current is not None and gate.current.session.key == ours.key
    recorded = [old.seal(f) for f in VALID]
    sealed_with_session: set[bytes] = set()
    counter = [10_000]

    def next_counter() -> int:
        counter[0] += 1
        return counter[0]

    other_key = generate_key()
    datagrams = st.one_of(
        st.binary(max_size=700),
        st.sampled_from(recorded),
        st.builds(
            lambda f: seal(other_key, Direction.UPLINK, f, next_counter()), st.sampled_from(VALID)
        ),
        st.builds(  # the long-term key instead of the session key, any counter
            lambda f, c: seal(key, Direction.UPLINK, f, c),
            st.sampled_from(VALID),
            st.sampled_from([0, 1, 10**6, 2**64 - 1]),
        ),
        st.builds(lambda f: ours.seal(f)[:-16] + bytes(16), st.sampled_from(VALID)),  # bad tag
        st.builds(  # reflected: our own session's downlink direction
            lambda f: seal(ours.key, Direction.DOWNLINK, f, next_counter()),
            st.sampled_from(VALID),
        ),
        st.tuples(
            st.sampled_from(VALID), st.integers(0, 600), st.integers(0, 255), st.integers(0, 30)
        ).map(lambda t: _mutate(ours.seal(t[0]), *t[1:])),
        st.binary(min_size=12, max_size=520).map(lambda f: (f, ours.seal(f))),
        st.sampled_from(VALID).map(lambda f: (f, ours.seal(f))),
        st.integers(0, 2000).map(  # old counters: replays
            lambda c: seal(ours.key, Direction.UPLINK, VALID[2], c)
        ),
        st.builds(  # the session key with the handshake's counter
            lambda f: seal(ours.key, Direction.UPLINK, f, 0), st.sampled_from(VALID)
        ),
    )

    @settings(max_examples=fuzz_examples(5_000))
    @given(datagrams)
    def check(item: bytes | tuple[bytes, bytes]) -> None:
        if isinstance(item, tuple):
            frame, data = item
            sealed_with_session.add(frame)
        else:
            data = item
        before = len(forwarded)
        relay.on_datagram(data, addr)
        for out in forwarded[before:]:
            assert out in sealed_with_session
            from_frame(decode_frame(out))  # a valid request frame, or this raises
        assert gate.current is not None and gate.current.session.key == ours.key

    try:
        check()
    finally:
        await relay.shutdown()  # its watchdog timer, armed by an accepted SETPOINT
    assert relay.metrics.rx_rejected_total > 0
    assert relay.metrics.rx_accepted > 0
    assert forwarded


def test_long_lived_opener_is_open_datagram() -> None:
    """The relay keeps one precomputed-HMAC Opener for its whole life: after any
    sequence of datagrams it gives exactly what a fresh open_datagram does (the
    same (frame, counter), or a FrameError of the same kind): no state leaks from
    one datagram to the next."""
    key = generate_key()
    opener = Opener(key, Direction.UPLINK)
    other = generate_key()
    datagrams = st.one_of(
        st.binary(max_size=700),
        st.tuples(
            st.sampled_from(VALID), st.integers(0, 2**64 - 1), st.sampled_from([key, other])
        ).map(lambda t: seal(t[2], Direction.UPLINK, t[0], t[1])),
        st.tuples(st.binary(min_size=12, max_size=520), st.integers(0, 2**64 - 1)).map(
            lambda t: seal(key, Direction.UPLINK, t[0], t[1])
        ),
        st.sampled_from(VALID).map(lambda f: seal(key, Direction.DOWNLINK, f, 5)),
        st.tuples(
            st.sampled_from(VALID), st.integers(0, 600), st.integers(0, 255), st.integers(0, 30)
        ).map(lambda t: _mutate(seal(key, Direction.UPLINK, t[0], 77), *t[1:])),
    )

    def outcome(f: Callable[[bytes], tuple[bytes, int]], data: bytes) -> object:
        try:
            return f(data)
        except FrameError as exc:
            return exc.kind

    @settings(max_examples=fuzz_examples(3_000))
    @given(datagrams)
    def check(data: bytes) -> None:
        want = outcome(lambda d: open_datagram(key, Direction.UPLINK, d), data)
        assert outcome(opener.open, data) == want

    check()
    frame = VALID[0]
    assert opener.open(seal(key, Direction.UPLINK, frame, 2**64 - 1)) == (frame, 2**64 - 1)
