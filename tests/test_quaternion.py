"""Quaternion math against known rotations."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import quaternion as qm
from shared.quaternion import Quat, Vec3

H = math.sqrt(0.5)


def close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-9) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def same_rotation(a: Quat, b: Quat, tol: float = 1e-9) -> bool:
    return close(qm.canonical(a), qm.canonical(b), tol)


@pytest.mark.parametrize(
    ("axis", "v", "expected"),
    [
        ((0, 0, 1), (1, 0, 0), (0, 1, 0)),  # yaw +90: X -> Y
        ((1, 0, 0), (0, 1, 0), (0, 0, 1)),  # about X: Y -> Z
        ((0, 1, 0), (0, 0, 1), (1, 0, 0)),  # about Y: Z -> X
        ((0, 1, 0), (1, 0, 0), (0, 0, -1)),  # about Y: X -> -Z
    ],
)
def test_rotate_by_90_degrees(axis: Vec3, v: Vec3, expected: Vec3) -> None:
    q = qm.from_axis_angle(axis, math.pi / 2)
    assert close(qm.rotate(q, v), expected)
    assert close(qm.rotate_inv(q, expected), v)


def test_hamilton_product_basis() -> None:
    i, j, k = (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    assert qm.mul(i, j) == k
    assert qm.mul(j, k) == i
    assert qm.mul(k, i) == j
    assert qm.mul(j, i) == (0.0, 0.0, 0.0, -1.0)
    assert qm.mul(i, i) == (-1.0, 0.0, 0.0, 0.0)


def test_composition_order() -> None:
    # a ⊗ b applies b first: yaw 90 then roll 90 maps body Y -> world...
    yaw = qm.from_axis_angle((0, 0, 1), math.pi / 2)
    roll = qm.from_axis_angle((1, 0, 0), math.pi / 2)
    v = (0.0, 1.0, 0.0)
    assert close(qm.rotate(qm.mul(yaw, roll), v), qm.rotate(yaw, qm.rotate(roll, v)))


def test_conjugate_is_inverse() -> None:
    q = qm.normalize((0.3, -0.2, 0.8, 0.1))
    assert close(qm.mul(q, qm.conj(q)), qm.IDENTITY)


def test_axis_angle_round_trip() -> None:
    axis, angle = qm.to_axis_angle(qm.from_axis_angle((1, 2, 2), 1.2))
    assert close(axis, (1 / 3, 2 / 3, 2 / 3)) and angle == pytest.approx(1.2)
    assert qm.to_axis_angle(qm.IDENTITY) == ((1.0, 0.0, 0.0), 0.0)


def test_from_rate_integrates_a_constant_rate() -> None:
    q = qm.IDENTITY
    omega = (0.0, 0.0, math.radians(90.0))  # 90 deg/s yaw
    for _ in range(500):
        q = qm.mul(q, qm.from_rate(omega, 0.002))  # 500 Hz for 1 s
    assert same_rotation(q, qm.from_axis_angle((0, 0, 1), math.pi / 2), 1e-9)
    assert qm.from_rate((0.0, 0.0, 0.0), 0.002) == qm.IDENTITY
    tiny = qm.from_rate((1e-9, 0.0, 0.0), 0.002)
    assert close(tiny, qm.from_axis_angle((1, 0, 0), 2e-12), 1e-15)


def test_body_rate_is_about_the_body_axis() -> None:
    # Yawed 90 deg, a body X rate rolls about world Y.
    q = qm.from_axis_angle((0, 0, 1), math.pi / 2)
    q = qm.mul(q, qm.from_rate((math.pi / 2, 0.0, 0.0), 1.0))
    assert close(qm.rotate(q, (0, 1, 0)), (0.0, 0.0, 1.0))


def test_shortest_arc() -> None:
    q = qm.from_two_vectors((0, 0, 1), (0, 1, 0))
    assert close(qm.rotate(q, (0, 0, 1)), (0, 1, 0))
    assert qm.angle_between(q, qm.IDENTITY) == pytest.approx(math.pi / 2)
    opposite = qm.from_two_vectors((0, 0, 2), (0, 0, -1))
    assert close(qm.rotate(opposite, (0, 0, 1)), (0, 0, -1))
    assert qm.from_two_vectors((0, 0, 0), (1, 0, 0)) == qm.IDENTITY
    assert close(qm.from_two_vectors((1, 0, 0), (3, 0, 0)), qm.IDENTITY)


def test_lerp_slerp() -> None:
    a = qm.IDENTITY
    b = qm.from_axis_angle((0, 0, 1), math.pi / 2)
    mid = qm.from_axis_angle((0, 0, 1), math.pi / 4)
    assert same_rotation(qm.slerp(a, b, 0.5), mid)
    assert same_rotation(qm.nlerp(a, b, 0.5), mid)  # symmetric, so nlerp agrees at 0.5
    assert same_rotation(qm.slerp(a, b, 0.25), qm.from_axis_angle((0, 0, 1), math.pi / 8))
    assert qm.lerp(a, b, 0.0) == a
    assert same_rotation(qm.slerp(a, qm.mul(b, (-1.0, 0.0, 0.0, 0.0)), 0.5), mid)  # -b == b


@pytest.mark.parametrize(
    ("axis", "deg", "expected"),
    [
        ((1, 0, 0), 10.0, (10.0, 0.0, 0.0)),
        ((0, 1, 0), -7.5, (0.0, -7.5, 0.0)),
        ((0, 0, 1), 135.0, (0.0, 0.0, 135.0)),
        ((0, 0, 1), -170.0, (0.0, 0.0, -170.0)),
    ],
)
def test_attitude_angles(axis: Vec3, deg: float, expected: Vec3) -> None:
    q = qm.from_axis_angle(axis, math.radians(deg))
    assert close(qm.attitude_angles(q), expected, 1e-9)


def test_tilt_and_heading() -> None:
    q = qm.mul(
        qm.from_axis_angle((0, 0, 1), math.radians(30)),
        qm.from_axis_angle((1, 0, 0), math.radians(20)),
    )
    assert qm.tilt_deg(q) == pytest.approx(20.0)
    assert qm.heading_deg(q) == pytest.approx(30.0)
    assert qm.tilt_deg(qm.IDENTITY) == 0.0


@pytest.mark.parametrize(
    ("a", "w"), [(190.0, -170.0), (-180.0, -180.0), (180.0, -180.0), (359.0, -1.0), (5.0, 5.0)]
)
def test_wrap(a: float, w: float) -> None:
    assert qm.wrap_deg(a) == pytest.approx(w)


def test_normalize_degenerate() -> None:
    assert qm.normalize((0.0, 0.0, 0.0, 0.0)) == qm.IDENTITY
    assert qm.normalize((math.nan, 0.0, 0.0, 0.0)) == qm.IDENTITY


unit = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: qm.norm(q) > 1e-3).map(qm.normalize)
vec = st.tuples(*[st.floats(-10, 10)] * 3)


@settings(max_examples=300)
@given(a=unit, b=unit, v=vec)
def test_rotation_properties(a: Quat, b: Quat, v: Vec3) -> None:
    # rotation preserves length and composes like the product
    r = qm.rotate(a, v)
    assert math.dist(r, (0, 0, 0)) == pytest.approx(math.dist(v, (0, 0, 0)), abs=1e-9)
    assert close(qm.rotate(qm.mul(a, b), v), qm.rotate(a, qm.rotate(b, v)), 1e-8)
    assert close(qm.rotate_inv(a, r), v, 1e-8)
    s = qm.slerp(a, b, 0.5)
    assert qm.norm(s) == pytest.approx(1.0)
    assert qm.angle_between(a, s) == pytest.approx(qm.angle_between(s, b), abs=1e-6)
