"""Quaternion math for the whole project, on plain tuples (fast in a 500 Hz loop).

Conventions (one set, used everywhere; see docs/DESIGN.md):

* A quaternion is ``(w, x, y, z)``, Hamilton product, right-handed axes.
* An attitude quaternion ``q`` rotates **body** vectors into the **world**
  frame: ``v_world = q ⊗ v_body ⊗ q*`` (:func:`rotate`); :func:`rotate_inv`
  goes the other way. World Z points up (gravity is along -Z).
* A body rate ``ω`` (rad/s) over ``dt`` updates ``q ← q ⊗ from_rate(ω, dt)``.
* Angles for display and control (seed eq. 63, 69): ``angle_x`` is the
  rotation about body X, read as the elevation of the rotated body Y axis;
  ``angle_y`` the rotation about body Y, read as minus the elevation of the
  rotated body X axis; ``heading`` the direction of the rotated body X axis
  projected on the horizontal plane, from world X towards world Y.
"""

from __future__ import annotations

import math

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]

IDENTITY: Quat = (1.0, 0.0, 0.0, 0.0)
_NORM_EPS = 1e-12


def mul(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a ⊗ b`` (apply ``b`` first, then ``a``, to vectors)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def conj(q: Quat) -> Quat:
    """Conjugate; the inverse of a unit quaternion."""
    return (q[0], -q[1], -q[2], -q[3])


def norm(q: Quat) -> float:
    return math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


def normalize(q: Quat) -> Quat:
    """``q`` scaled to unit length; the identity for a (near) zero quaternion."""
    n = norm(q)
    if n < _NORM_EPS or not math.isfinite(n):
        return IDENTITY
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def canonical(q: Quat) -> Quat:
    """The same rotation with ``w >= 0`` (q and -q are one rotation)."""
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def rotate(q: Quat, v: Vec3) -> Vec3:
    """``q ⊗ v ⊗ q*`` for a unit ``q``: body -> world for an attitude."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 * (q_vec × v); v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def rotate_inv(q: Quat, v: Vec3) -> Vec3:
    """``q* ⊗ v ⊗ q`` for a unit ``q``: world -> body for an attitude."""
    return rotate(conj(q), v)


def from_axis_angle(axis: Vec3, angle_rad: float) -> Quat:
    """Rotation by ``angle_rad`` (right hand) about ``axis`` (need not be unit)."""
    ax, ay, az = axis
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n < _NORM_EPS:
        return IDENTITY
    s = math.sin(0.5 * angle_rad) / n
    return (math.cos(0.5 * angle_rad), ax * s, ay * s, az * s)


def to_axis_angle(q: Quat) -> tuple[Vec3, float]:
    """Unit axis and angle in 0..π of a unit quaternion (axis X for the identity)."""
    w, x, y, z = canonical(normalize(q))
    s = math.sqrt(x * x + y * y + z * z)
    if s < _NORM_EPS:
        return (1.0, 0.0, 0.0), 0.0
    return (x / s, y / s, z / s), 2.0 * math.atan2(s, w)


def from_rate(omega: Vec3, dt: float) -> Quat:
    """The rotation a body rate ``omega`` (rad/s) makes in ``dt`` seconds (seed eq. 35).

    The angle is ``|ω|·dt`` about ``ω/|ω|``; for tiny angles a series keeps it exact.
    """
    wx, wy, wz = omega
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * rate * dt
    if half < 1e-6:
        # sin(h)/|ω| ≈ dt/2 (1 - h²/6); cos(h) ≈ 1 - h²/2
        s = 0.5 * dt * (1.0 - half * half / 6.0)
        return (1.0 - 0.5 * half * half, wx * s, wy * s, wz * s)
    s = math.sin(half) / rate
    return (math.cos(half), wx * s, wy * s, wz * s)


def from_two_vectors(u: Vec3, v: Vec3) -> Quat:
    """Shortest-arc rotation taking the direction of ``u`` onto that of ``v`` (seed eq. 37-40).

    ``w = |u||v| + u·v``, ``xyz = u × v``, normalised (the thesis prints ``*`` for
    that ``+``). Opposite vectors give a half turn about an axis orthogonal to ``u``.
    """
    ux, uy, uz = u
    vx, vy, vz = v
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    nu = math.sqrt((ux * ux + uy * uy + uz * uz) * (vx * vx + vy * vy + vz * vz))
    w = nu + ux * vx + uy * vy + uz * vz
    if nu < _NORM_EPS:
        return IDENTITY
    if w < 1e-9 * nu:
        # u and v are opposite: any axis orthogonal to u will do.
        if abs(ux) < 0.9 * math.sqrt(ux * ux + uy * uy + uz * uz):
            ax = (0.0, uz, -uy)  # u × X
        else:
            ax = (-uz, 0.0, ux)  # u × Y
        return from_axis_angle(ax, math.pi)
    return normalize((w, cx, cy, cz))


def lerp(a: Quat, b: Quat, t: float) -> Quat:
    """Component-wise ``(1-t)·a + t·b``, not normalised."""
    s = 1.0 - t
    return (s * a[0] + t * b[0], s * a[1] + t * b[1], s * a[2] + t * b[2], s * a[3] + t * b[3])


def nlerp(a: Quat, b: Quat, t: float) -> Quat:
    """Normalised lerp along the shorter way round (seed eq. 45)."""
    if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
    return normalize(lerp(a, b, t))


def slerp(a: Quat, b: Quat, t: float) -> Quat:
    """Spherical linear interpolation between unit quaternions, the shorter way round."""
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if dot < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
        dot = -dot
    if dot > 0.9995:
        return normalize(lerp(a, b, t))
    theta = math.acos(min(1.0, dot))
    sin_t = math.sin(theta)
    wa = math.sin((1.0 - t) * theta) / sin_t
    wb = math.sin(t * theta) / sin_t
    return (
        wa * a[0] + wb * b[0],
        wa * a[1] + wb * b[1],
        wa * a[2] + wb * b[2],
        wa * a[3] + wb * b[3],
    )


def angle_between(a: Quat, b: Quat) -> float:
    """The angle (rad, 0..π) of the rotation that takes ``a`` to ``b``."""
    dot = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, dot))


def _asin_deg(x: float) -> float:
    return math.degrees(math.asin(max(-1.0, min(1.0, x))))


def attitude_angles(q: Quat) -> tuple[float, float, float]:
    """``(angle_x, angle_y, heading)`` in degrees, as the controller reads them.

    angle_x = asin(z of the rotated body Y axis), angle_y = -asin(z of the
    rotated body X axis) (seed eq. 63; valid below 90° of tilt), heading =
    atan2 of the rotated body X axis's projection (seed eq. 69), in -180..180.
    """
    w, x, y, z = q
    # third components of rotate(q, (0,1,0)) and rotate(q, (1,0,0)), and x/y of the latter
    y_up = 2.0 * (y * z + w * x)
    x_up = 2.0 * (x * z - w * y)
    xx = 1.0 - 2.0 * (y * y + z * z)
    xy = 2.0 * (x * y + w * z)
    return _asin_deg(y_up), -_asin_deg(x_up), math.degrees(math.atan2(xy, xx))


def tilt_deg(q: Quat) -> float:
    """Angle in degrees between the body Z axis and world up (0 = level)."""
    _w, x, y, _z = q
    zz = 1.0 - 2.0 * (x * x + y * y)
    return math.degrees(math.acos(max(-1.0, min(1.0, zz))))


def _up_in_body(q: Quat) -> Vec3:
    """World up (0, 0, 1) expressed in the body frame of attitude ``q``."""
    w, x, y, z = q
    return (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


def tilt_error_deg(a: Quat, b: Quat) -> float:
    """Inclination error in degrees between two attitudes, heading ignored.

    The angle between the "up" directions the two attitudes put in the body
    frame: what an estimator without a magnetometer can be judged on (the
    BROAD benchmark's inclination error).
    """
    ua, ub = _up_in_body(a), _up_in_body(b)
    dot = ua[0] * ub[0] + ua[1] * ub[1] + ua[2] * ub[2]
    return math.degrees(math.acos(max(-1.0, min(1.0, dot))))


def heading_deg(q: Quat) -> float:
    """Heading in degrees, -180..180 (see :func:`attitude_angles`)."""
    return attitude_angles(q)[2]


def wrap_deg(angle: float) -> float:
    """``angle`` wrapped into [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0
