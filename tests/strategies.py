"""Hypothesis strategies for every message of wire protocol v2 (and v3's SETPOINT_V)."""

from __future__ import annotations

from hypothesis import strategies as st

from shared import messages as m
from shared.frame import MAX_ARGS_LEN, Frame
from shared.ids import Cmd, ParamType, RelayState, Status, VerticalMode
from shared.ranges import OUTPUT_MAX_ABS, measurement_problem

u8 = st.integers(0, 255)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
f32 = st.floats(width=32, allow_nan=False)
names = st.text(max_size=20)
nonces = st.binary(min_size=m.NONCE_BYTES, max_size=m.NONCE_BYTES)


def _f32_in(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, width=32, allow_nan=False, allow_infinity=False)


power_setpoints = st.builds(
    m.Setpoint,
    power=_f32_in(0.0, 1.0),
    angle_x=_f32_in(-90.0, 90.0),
    angle_y=_f32_in(-90.0, 90.0),
    angle_z=_f32_in(-180.0, 180.0),
    flags=st.integers(0, 7),
)
vertical_setpoints = st.one_of(
    st.builds(
        m.Setpoint,
        power=_f32_in(0.0, 1.0),
        angle_x=_f32_in(-90.0, 90.0),
        angle_y=_f32_in(-90.0, 90.0),
        angle_z=_f32_in(-180.0, 180.0),
        flags=st.integers(0, 7),
        mode=st.just(VerticalMode.CLIMB),
        target=_f32_in(-m.MAX_CLIMB_MPS, m.MAX_CLIMB_MPS),
    ),
    st.builds(
        m.Setpoint,
        power=_f32_in(0.0, 1.0),
        angle_x=_f32_in(-90.0, 90.0),
        angle_y=_f32_in(-90.0, 90.0),
        angle_z=_f32_in(-180.0, 180.0),
        flags=st.integers(0, 7),
        mode=st.just(VerticalMode.HEIGHT),
        target=_f32_in(0.0, m.MAX_HEIGHT_M),
    ),
)
"""SETPOINT_V (0x11, protocol v3): climb and height setpoints."""
setpoints = st.one_of(power_setpoints, vertical_setpoints)

param_infos = st.one_of(
    st.builds(m.ParamInfo, u8, st.just(ParamType.F32), f32, names),
    st.builds(m.ParamInfo, u8, st.just(ParamType.I32), i32, names),
)

requests = st.one_of(
    st.just(m.Reset()),
    st.builds(m.EnableDevice, u8),
    st.builds(m.DisableDevice, u8),
    st.builds(m.SetConfig, u8, u8, st.binary(min_size=4, max_size=4)),
    st.just(m.ListActive()),
    st.just(m.ListSupported()),
    st.builds(m.ListParam, u8, u8),
    st.builds(
        m.Output,
        u8,
        st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), max_size=8).map(tuple),
    ),
    st.builds(m.CurrOutput, u8),
    st.just(m.ListChecker()),
    st.builds(m.RequestMeasurement, u8),
    setpoints,
    st.builds(
        m.RelayStatus, st.sampled_from(RelayState), st.booleans(), u32, u32, u32, u32, u32, u32
    ),
    st.builds(m.Hello, nonces),
    st.builds(m.Challenge, nonces, nonces),
    st.builds(m.Join, nonces, nonces),
)

responses = st.one_of(
    st.builds(m.Ack, st.sampled_from(sorted(m.ACK_COMMANDS))),
    st.builds(
        m.ErrorResponse,
        st.sampled_from(sorted(m.ANSWERED_COMMANDS)),
        st.sampled_from([s for s in Status if s not in (Status.OK, Status.BUSY)]),
    ),
    st.builds(m.JoinResponse, nonces, nonces, st.booleans()),
    st.builds(m.ListActiveResponse, st.lists(u8, max_size=20).map(tuple)),
    st.builds(
        m.ListSupportedResponse,
        st.lists(st.builds(m.ModuleInfo, u8, names), max_size=10).map(tuple),
    ),
    st.lists(param_infos, max_size=30).map(lambda ps: m.ListParamResponse.fill(ps)),
    st.builds(  # what a decoder accepts as outputs (shared.ranges)
        m.CurrOutputResponse,
        st.lists(_f32_in(-OUTPUT_MAX_ABS, OUTPUT_MAX_ABS), max_size=m.MAX_FLOATS).map(tuple),
    ),
    st.builds(
        m.ListCheckerResponse,
        st.lists(st.builds(m.CheckerEntry, u32, u8, u16), max_size=m.MAX_CHECKER_ENTRIES).map(
            tuple
        ),
    ),
    st.builds(  # measurements within their physical ranges (shared.ranges)
        m.MeasurementResponse, u8, st.lists(_f32_in(-1.0, 1.0), max_size=12).map(tuple)
    ).filter(lambda r: measurement_problem(r.module, r.values) is None),
)

messages = st.one_of(requests, responses)

raw_frames = st.builds(
    Frame,
    cmd=u8,
    seq=u16,
    status=u8,
    args=st.binary(max_size=MAX_ARGS_LEN),
)
"""Structurally valid frames with arbitrary content (not necessarily valid messages)."""

small_frames = st.builds(
    Frame, cmd=st.sampled_from(list(Cmd)), seq=u16, args=st.binary(max_size=40)
)
"""Short frames, for stream tests that split or corrupt many of them."""
