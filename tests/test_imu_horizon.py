"""IMU_Horizon: frame convention against known rotations, convergence, weight, robustness."""

from __future__ import annotations

import itertools
import math
import random
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.imu_horizon import REF_DT_S, ImuHorizon
from shared import quaternion as Q

UP = (0.0, 0.0, 1.0)
ZERO = (0.0, 0.0, 0.0)
DT = 0.002


def accel_for(q: Q.Quat) -> Q.Vec3:
    """What a resting accelerometer reads (g, body frame) at attitude ``q``."""
    return Q.rotate_inv(q, UP)


def seed_filter() -> ImuHorizon:
    """The seed's filter path (the one the firmware flies on) also while not flying:
    the tests of its weight, rate limit, start-up and bias integrator use it."""
    est = ImuHorizon()
    est.acc_tau_s = 0.0
    return est


def gyro_only() -> ImuHorizon:
    est = seed_filter()
    est.acc_weight = 0.0
    est.startup_weight = 0.0
    return est


def no_startup() -> ImuHorizon:
    est = seed_filter()
    est.startup_s = 0.0
    return est


def test_tunables_are_attributes_with_sane_ranges() -> None:
    est = ImuHorizon()
    names = [t.name for t in ImuHorizon.TUNABLES]
    assert len(set(names)) == len(names)
    for t in ImuHorizon.TUNABLES:
        assert len(t.name) <= 32 and t.name.isascii()
        assert getattr(est, t.name) == t.default
        assert isinstance(getattr(est, t.name), float)
        assert t.check(t.default), t.name
        assert t.doc


@pytest.mark.parametrize(
    ("axis", "angle_deg"),
    [((1.0, 0.0, 0.0), 20.0), ((0.0, 1.0, 0.0), -35.0), ((1.0, 1.0, 0.0), 60.0)],
)
def test_static_tilt_converges_to_the_right_attitude(axis: Q.Vec3, angle_deg: float) -> None:
    truth = Q.from_axis_angle(axis, math.radians(angle_deg))
    est = ImuHorizon()
    a = accel_for(truth)
    for _ in range(int(3.0 / DT)):
        est.update(ZERO, a, DT)
    assert Q.tilt_error_deg(est.q, truth) < 0.05
    # the frame convention: a rotation about +X raises the body Y axis (angle_x > 0)
    ax_deg, ay_deg, _ = Q.attitude_angles(est.q)
    ax_true, ay_true, _ = Q.attitude_angles(truth)
    assert ax_deg == pytest.approx(ax_true, abs=0.1)
    assert ay_deg == pytest.approx(ay_true, abs=0.1)


def test_tilt_about_x_reads_as_positive_angle_x() -> None:
    # body rotated +20° about X: the accelerometer sees "up" tilted towards body +Y... no:
    # up in the body frame is R^T z = (0, sin 20°, cos 20°)
    a = (0.0, math.sin(math.radians(20.0)), math.cos(math.radians(20.0)))
    est = ImuHorizon()
    for _ in range(int(3.0 / DT)):
        est.update(ZERO, a, DT)
    assert Q.attitude_angles(est.q)[0] == pytest.approx(20.0, abs=0.05)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_pure_gyro_rotation_integrates_to_the_right_quaternion(axis: int) -> None:
    est = gyro_only()
    rate = [0.0, 0.0, 0.0]
    rate[axis] = 1.0  # rad/s for pi/2 s -> a quarter turn
    n = 785
    dt = (math.pi / 2.0) / n
    for _ in range(n):
        est.update((rate[0], rate[1], rate[2]), UP, dt)
    unit = [0.0, 0.0, 0.0]
    unit[axis] = 1.0
    expected = Q.from_axis_angle((unit[0], unit[1], unit[2]), math.pi / 2.0)
    assert math.degrees(Q.angle_between(est.q, expected)) < 1e-6
    # and body X rotated by +90° about world Z points along world +Y (q: body -> world)
    if axis == 2:
        x_world = Q.rotate(est.q, (1.0, 0.0, 0.0))
        assert x_world == pytest.approx((0.0, 1.0, 0.0), abs=1e-9)


def test_rotation_with_consistent_accel_tracks_truth() -> None:
    """Rotating about body X at 1 rad/s with the matching accelerometer: no lag, no error."""
    est = ImuHorizon()
    truth = Q.IDENTITY
    w = (1.0, 0.3, -0.2)
    worst = 0.0
    for _ in range(int(2.0 / DT)):
        truth = Q.normalize(Q.mul(truth, Q.from_rate(w, DT)))
        est.update(w, accel_for(truth), DT)
        worst = max(worst, math.degrees(Q.angle_between(est.q, truth)))
    assert worst < 0.01


def test_accel_lowpass_turns_with_the_body_so_rotation_causes_no_lag() -> None:
    est = seed_filter()
    est.acc_lpf_hz = 2.0
    truth = Q.IDENTITY
    w = (3.0, 0.5, -1.0)
    worst = 0.0
    for _ in range(int(4.0 / DT)):
        truth = Q.normalize(Q.mul(truth, Q.from_rate(w, DT)))
        est.update(w, accel_for(truth), DT)
        worst = max(worst, Q.tilt_error_deg(est.q, truth))
    assert worst < 0.01


def test_accel_lowpass_smooths_vibration() -> None:
    """A ±0.5 g, 80 Hz vibration along body X on a level vehicle: small tilt wobble."""
    wobble = {}
    for hz in (0.0, 2.0):
        est = seed_filter()
        est.acc_lpf_hz = hz
        worst = 0.0
        for k in range(int(5.0 / DT)):
            v = 0.5 * math.sin(2.0 * math.pi * 80.0 * k * DT)
            est.update(ZERO, (v, 0.0, 1.0), DT)
            if k * DT > 2.0:
                worst = max(worst, Q.tilt_deg(est.q))
        wobble[hz] = worst
    assert wobble[2.0] < 0.05
    assert wobble[2.0] < wobble[0.0] / 3.0


def test_heading_stays_put_without_yaw_rate() -> None:
    rng = random.Random(3)
    truth = Q.mul(Q.from_axis_angle(UP, math.radians(40.0)), Q.from_axis_angle((1, 0, 0), 0.3))
    est = ImuHorizon(truth)
    h0 = Q.heading_deg(est.q)
    for _ in range(int(10.0 / DT)):
        a = accel_for(truth)
        noisy = (a[0] + rng.gauss(0, 0.01), a[1] + rng.gauss(0, 0.01), a[2] + rng.gauss(0, 0.01))
        est.update(ZERO, noisy, DT)
    assert abs(Q.wrap_deg(Q.heading_deg(est.q) - h0)) < 0.5
    assert Q.tilt_error_deg(est.q, truth) < 0.5


def test_converges_from_a_wrong_start_at_the_normal_gain() -> None:
    """Without the start-up boost, at rest: rate-limited while far off, then first-order."""
    truth = Q.from_axis_angle((1.0, -0.5, 0.0), math.radians(30.0))
    est = no_startup()
    est.reset(Q.from_axis_angle((0.0, 1.0, 0.0), math.radians(-25.0)))
    a = accel_for(truth)
    errs = []
    for _ in range(int(60.0 / DT)):
        est.update(ZERO, a, DT)
        errs.append(Q.tilt_error_deg(est.q, truth))
    assert errs[0] > 20.0
    limit_deg_s = math.degrees(est.corr_rate_min)  # the limit at rest
    # far off: the correction runs at (about) the rate limit, never faster
    assert errs[int(10.0 / DT)] == pytest.approx(errs[0] - 10.0 * limit_deg_s, abs=0.5)
    first_in = next(i for i, e in enumerate(errs) if e < 0.5)
    assert all(e1 <= e0 + 1e-6 for e0, e1 in itertools.pairwise(errs[:first_in]))  # monotonic
    assert max(errs[first_in:]) < 1.0  # the bias integrator overshoots only a little...
    assert errs[-1] < 0.3  # ...and settles
    assert max(abs(b) for b in est.bias) < 0.01  # bias learning wound up only a little


def test_converges_first_order_without_the_rate_limit() -> None:
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(10.0))
    est = no_startup()
    est.max_corr_rate = 0.0
    est.bias_gain = 0.0  # the seed's filter alone: first order, time constant 2 ms / C_max
    tau = REF_DT_S / est.acc_weight
    a = accel_for(truth)
    errs = []
    for _ in range(int(5.0 * tau / DT)):
        est.update(ZERO, a, DT)
        errs.append(Q.tilt_error_deg(est.q, truth))
    assert errs[int(tau / DT)] == pytest.approx(errs[0] / math.e, rel=0.05)
    assert errs[-1] < errs[0] * 0.01


@pytest.mark.parametrize("seed", [True, False])
def test_startup_period_converges_fast(seed: bool) -> None:
    truth = Q.from_axis_angle((0.0, 1.0, 0.0), math.radians(25.0))
    est = seed_filter() if seed else ImuHorizon()  # starts level; default start-up period
    a = accel_for(truth)
    for _ in range(int(0.25 / DT)):
        est.update(ZERO, a, DT)
    assert Q.tilt_error_deg(est.q, truth) < 0.5
    # after a reset the start-up period begins again
    est.reset()
    for _ in range(int(0.25 / DT)):
        est.update(ZERO, a, DT)
    assert Q.tilt_error_deg(est.q, truth) < 0.5


def test_weight_full_at_1g_falls_linearly_and_is_zero_beyond_cutoff() -> None:
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(10.0))
    up_body = accel_for(truth)

    def one_step_correction(g: float) -> float:
        est = no_startup()
        est.acc_weight = 0.5
        est.max_corr_rate = 0.0
        est.update(ZERO, (up_body[0] * g, up_body[1] * g, up_body[2] * g), REF_DT_S)
        return math.degrees(Q.angle_between(est.q, Q.IDENTITY))

    full = one_step_correction(1.0)
    assert full == pytest.approx(5.0, abs=0.1)  # half of 10° at W = 0.5 (nlerp, nearly linear)
    cut = ImuHorizon.TUNABLES[[t.name for t in ImuHorizon.TUNABLES].index("acc_cutoff")].default
    assert one_step_correction(1.0 + cut / 2.0) == pytest.approx(full / 2.0, rel=0.05)
    assert one_step_correction(1.0 - cut / 2.0) == pytest.approx(full / 2.0, rel=0.05)
    assert one_step_correction(1.0 + cut * 1.01) == 0.0
    assert one_step_correction(0.0) == 0.0


def test_correction_rate_limit_grows_with_the_body_rate() -> None:
    truth = Q.from_axis_angle((0.0, 1.0, 0.0), math.radians(40.0))
    a = accel_for(truth)

    def tilt_step_deg(yaw_rate: float) -> float:
        est = no_startup()
        est.acc_weight = 1.0  # would snap in one step without the limit
        est.update((0.0, 0.0, yaw_rate), a, DT)  # a yaw rate does not change the tilt
        return Q.tilt_error_deg(Q.IDENTITY, truth) - Q.tilt_error_deg(est.q, truth)

    est = ImuHorizon()
    at_rest = tilt_step_deg(0.0)
    assert at_rest == pytest.approx(math.degrees(est.corr_rate_min * DT), rel=0.1)
    turning = tilt_step_deg(0.5)
    expected = min(est.max_corr_rate, est.corr_rate_min + est.corr_per_rad * 0.5)
    assert turning == pytest.approx(math.degrees(expected * DT), rel=0.1)
    fast = tilt_step_deg(20.0)
    assert fast == pytest.approx(math.degrees(est.max_corr_rate * DT), rel=0.1)


@pytest.mark.parametrize("seed", [True, False])
def test_a_3g_acceleration_does_not_yank_the_estimate(seed: bool) -> None:
    est = seed_filter() if seed else ImuHorizon()  # even during the start-up period
    level = est.q
    sideways_3g = (3.0, 0.0, 0.3)
    for _ in range(int(1.0 / DT)):
        est.update(ZERO, sideways_3g, DT)
    assert est.q == level


def test_gain_is_sample_rate_independent() -> None:
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(20.0))
    a = accel_for(truth)
    errs = {}
    for hz in (100.0, 500.0, 2000.0):
        est = no_startup()
        est.max_corr_rate = 0.0  # the seed's weight alone (the rate limit is per second anyway)
        est.bias_gain = 0.0
        dt = 1.0 / hz
        for _ in range(round(1.0 * hz)):
            est.update(ZERO, a, dt)
        errs[hz] = Q.tilt_error_deg(est.q, truth)
    assert errs[100.0] == pytest.approx(errs[500.0], rel=0.03)
    assert errs[2000.0] == pytest.approx(errs[500.0], rel=0.03)
    assert 2.0 < errs[500.0] < 18.0  # it did move, and did not finish (1 s ~ 1 time constant)


def test_gyro_bias_is_estimated_and_removed() -> None:
    bias = (0.02, -0.015, 0.0)  # rad/s, about 1 deg/s
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(5.0))
    a = accel_for(truth)
    with_bias = seed_filter()
    with_bias.reset(truth)
    without = seed_filter()
    without.reset(truth)
    without.bias_gain = 0.0
    for _ in range(int(120.0 / DT)):
        with_bias.update(bias, a, DT)
        without.update(bias, a, DT)
    assert with_bias.bias[0] == pytest.approx(bias[0], abs=0.002)
    assert with_bias.bias[1] == pytest.approx(bias[1], abs=0.002)
    assert Q.tilt_error_deg(with_bias.q, truth) < 0.05
    assert Q.tilt_error_deg(without.q, truth) > 0.3  # the plain seed filter lags a biased gyro


def test_bias_estimate_is_limited() -> None:
    est = no_startup()
    est.bias_gain = 10.0
    for _ in range(int(20.0 / DT)):
        est.update((3.0, 0.0, 0.0), UP, DT)
    assert all(abs(b) <= est.bias_max + 1e-12 for b in est.bias)
    assert all(math.isfinite(c) for c in est.q)


@pytest.mark.parametrize(
    ("gyro", "accel", "dt"),
    [
        ((math.nan, 0.0, 0.0), UP, DT),
        (ZERO, (0.0, math.inf, 1.0), DT),
        (ZERO, UP, math.nan),
        (ZERO, UP, -DT),
        ((1e200, 1e200, 0.0), UP, DT),
    ],
)
def test_non_finite_or_negative_dt_sample_is_ignored(
    gyro: Q.Vec3, accel: Q.Vec3, dt: float
) -> None:
    est = ImuHorizon(Q.from_axis_angle((0.0, 1.0, 0.0), 0.2))
    before = est.q
    assert est.update(gyro, accel, dt) == before
    assert est.rejected == 1
    est.update((0.1, 0.0, 0.0), UP, DT)  # and it carries on
    assert est.q != before


def test_zero_accel_and_huge_gyro_stay_finite() -> None:
    est = ImuHorizon()
    est.update(ZERO, ZERO, DT)
    assert est.q == Q.IDENTITY
    for _ in range(100):
        est.update((1e6, -3e5, 2e4), (0.0, 0.0, 0.0), DT)
        est.update((1e6, -3e5, 2e4), (1e3, 0.0, 0.0), DT)
    assert abs(Q.norm(est.q) - 1.0) < 1e-12
    assert est.rejected == 0


@pytest.mark.parametrize("seed", [True, False])
def test_upside_down_is_recovered_without_nan(seed: bool) -> None:
    est = seed_filter() if seed else ImuHorizon()
    for _ in range(int(2.0 / DT)):
        est.update(ZERO, (0.0, 0.0, -1.0), DT)
    assert all(math.isfinite(c) for c in est.q)
    assert Q.tilt_deg(est.q) == pytest.approx(180.0, abs=0.5)


@settings(max_examples=60, deadline=None)
@given(
    rates=st.lists(st.tuples(*[st.floats(-40.0, 40.0)] * 3), min_size=1, max_size=30),
    gravity=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    dt=st.floats(0.0, 0.05),
    q0=st.tuples(*[st.floats(-1.0, 1.0)] * 4),
    flying=st.booleans(),
)
def test_property_q_stays_unit_and_finite(
    rates: list[Q.Vec3], gravity: Q.Vec3, dt: float, q0: Q.Quat, flying: bool
) -> None:
    est = ImuHorizon(q0)
    est.flying = flying
    est.startup_s = 0.0 if flying else est.startup_s
    for w in rates:
        q = est.update(w, gravity, dt)
        assert all(math.isfinite(c) for c in q)
        assert abs(Q.norm(q) - 1.0) < 1e-9
    assert est.rejected == 0


@pytest.mark.parametrize(("seed", "rest_s", "bound"), [(True, 0.0, 2.0), (False, 3.0, 1.0)])
def test_regression_synthetic_flight_tilt_rms(seed: bool, rest_s: float, bound: float) -> None:
    """Smooth attitude motion, gyro noise + bias, accel noise + vibration: tilt RMS bound.

    The at-rest filter learns the gyro bias only at rest (docs/ESTIMATOR.md): its run
    starts with ``rest_s`` at rest (motors off: no vibration, the sensor's own noise),
    as every BROAD trial does; the RMS is taken from 2 s after the motion starts."""
    rng = random.Random(7)
    hz = 500.0
    dt = 1.0 / hz
    bias = (0.01, -0.008, 0.005)
    truth = Q.IDENTITY
    est = seed_filter() if seed else ImuHorizon()
    sq = 0.0
    n = int(20.0 * hz)
    for k in range(n):
        t = k * dt
        w = (
            0.6 * math.sin(2.0 * math.pi * 0.3 * (t - rest_s)),
            0.5 * math.sin(2.0 * math.pi * 0.21 * (t - rest_s) + 1.0),
            0.3 * math.sin(2.0 * math.pi * 0.1 * (t - rest_s)),
        )
        if t < rest_s:
            w = ZERO
        truth = Q.normalize(Q.mul(truth, Q.from_rate(w, dt)))
        g = (w[0] + bias[0] + rng.gauss(0, 0.003), w[1] + bias[1] + rng.gauss(0, 0.003),
             w[2] + bias[2] + rng.gauss(0, 0.003))  # fmt: skip
        up = accel_for(truth)
        moving = t >= rest_s
        vib = 0.3 * math.sin(2.0 * math.pi * 87.0 * t) if moving else 0.0  # motors
        sd = 0.02 if moving else 0.005  # (at rest: an MPU6050's noise, ~3 mg)
        a = (up[0] + rng.gauss(0, sd), up[1] + rng.gauss(0, sd),
             up[2] + vib + rng.gauss(0, sd))  # fmt: skip
        est.update(g, a, dt)
        if t > rest_s + 2.0:
            sq += Q.tilt_error_deg(est.q, truth) ** 2
    rms = math.sqrt(sq / (n - int((rest_s + 2.0) * hz) - 1))
    # measured: seed's filter 1.53° (0.48° without the unfiltered ±0.3 g vibration),
    # at-rest filter 0.54° (the bias learnt in the first 3 s, the vibration low-passed)
    assert rms < bound


def test_update_is_fast_enough_for_the_lockstep_simulator() -> None:
    est = ImuHorizon()
    w = (0.1, -0.2, 0.05)
    a = (0.01, 0.02, 0.99)
    t0 = time.perf_counter()
    for _ in range(20_000):
        est.update(w, a, DT)
    per_call = (time.perf_counter() - t0) / 20_000
    assert per_call < 100e-6  # generous (measured ~5 µs, see docs/PERFORMANCE.md)


# ---------------------------------------------------------------- in flight


def drag_flight(est: ImuHorizon, tilt_deg: float, seconds: float, tau: float = 2.0) -> float:
    """A vehicle holds a tilt about body X from rest; its accelerometer reads thrust +
    drag (the world-horizontal specific force is the tilt minus its low-pass by
    ``tau``, the rotor-drag model of docs/ESTIMATOR.md), not gravity. Returns the
    final tilt error (deg) of ``est``, which starts at the true attitude."""
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(tilt_deg))
    est.reset(truth)
    zx, zy, _ = Q.rotate(truth, UP)  # body Z in the world
    ux = uy = 0.0  # the vehicle starts at rest: no drag yet
    for _ in range(round(seconds / DT)):
        ux += DT / tau * (zx - ux)
        uy += DT / tau * (zy - uy)
        f_world = (zx - ux, zy - uy, 1.0)
        est.update(ZERO, Q.rotate_inv(truth, f_world), DT)
    return Q.tilt_error_deg(est.q, truth)


def test_flying_is_off_by_default_and_flight_settings_do_nothing_while_off() -> None:
    ref = no_startup()
    other = no_startup()
    assert ref.flying is False
    other.flight_corr_scale = 0.0
    other.flight_bias_scale = 0.0
    other.flight_drag_tau_s = 7.0
    other.flight_acc_lpf_hz = 30.0
    assert drag_flight(ref, 5.0, 3.0) == drag_flight(other, 5.0, 3.0)  # bit for bit
    assert ref.q == other.q and ref.bias == other.bias


def test_held_tilt_in_flight_pulls_towards_level_only_when_not_told_it_flies() -> None:
    at_rest = no_startup()
    err_rest = drag_flight(at_rest, 5.0, 3.0)
    assert err_rest > 0.5  # the seed's filter believes the accelerometer: "level"
    flying = no_startup()
    flying.flying = True
    err_flying = drag_flight(flying, 5.0, 3.0)
    assert err_flying < 0.05  # the rotor-drag model explains what the accelerometer reads
    # only the weaker correction (no drag model): in between
    scaled = no_startup()
    scaled.flying = True
    scaled.flight_drag_tau_s = 0.0
    assert err_flying < drag_flight(scaled, 5.0, 3.0) < err_rest


def test_in_flight_bias_learning_is_scaled() -> None:
    learnt = []
    for scale in (1.0, 0.3, 0.0):
        est = no_startup()
        est.flying = True
        est.flight_bias_scale = scale
        for _ in range(round(5.0 / DT)):
            est.update((0.01, 0.0, 0.0), UP, DT)  # a gyro bias on a level vehicle
        learnt.append(est.bias[0])
    assert learnt[0] > learnt[1] > 0.0
    assert learnt[2] == 0.0


def test_onboard_doc_lists_exactly_the_tunables() -> None:
    """docs/ONBOARD.md's IMU_HORIZON table: the ids, names, defaults and ranges of TUNABLES."""
    doc = (Path(__file__).resolve().parent.parent / "docs" / "ONBOARD.md").read_text("utf-8")
    section = doc.split("**IMU_HORIZON** (module 4)", 1)[1].split("\n**", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "`" in line]
    assert len(rows) == len(ImuHorizon.TUNABLES)
    for i, (row, t) in enumerate(zip(rows, ImuHorizon.TUNABLES, strict=True)):
        assert row.startswith(f"| {i} | `{t.name}` | {t.default:g} | {t.lo:g} .. {t.hi:g} |"), row


# ---------------------------------------------------------------- at rest / hand-held


def after_startup(est: ImuHorizon, a: Q.Vec3 = UP, gyro: Q.Vec3 = ZERO) -> ImuHorizon:
    """Run ``est`` through its start-up period (the seed's levelling) on ``a``, the
    at-rest filter taking over at once after it (``rest_wait_s`` 0)."""
    est.rest_wait_s = 0.0
    for _ in range(round(est.startup_s / DT) + 1):
        est.update(gyro, a, DT)
    return est


def test_the_at_rest_filter_takes_over_at_the_first_rest_or_after_rest_wait_s() -> None:
    still = ImuHorizon()
    moving = ImuHorizon()
    truth = Q.IDENTITY
    w = (0.0, 0.5, 0.0)
    entered = {}
    for k in range(int(6.0 / DT)):
        still.update(ZERO, UP, DT)
        truth = Q.normalize(Q.mul(truth, Q.from_rate(w, DT)))
        moving.update(w, accel_for(truth), DT)
        for name, est in (("still", still), ("moving", moving)):
            if est._vi_on and name not in entered:
                entered[name] = (k + 1) * DT
    assert entered["still"] == pytest.approx(still.startup_s + still.rest_min_s, abs=0.01)
    assert entered["moving"] == pytest.approx(moving.startup_s + moving.rest_wait_s, abs=0.01)
    assert still.rest and not moving.rest


def test_rest_is_detected_after_rest_min_s_and_ends_at_once_on_motion() -> None:
    rng = random.Random(5)
    est = after_startup(ImuHorizon())
    n_rest = None
    for k in range(int(4.0 / DT)):
        g = (rng.gauss(0, 0.002), rng.gauss(0, 0.002), rng.gauss(0, 0.002))
        a = (rng.gauss(0, 0.004), rng.gauss(0, 0.004), 1.0 + rng.gauss(0, 0.004))
        est.update(g, a, DT)  # a resting MPU6050's noise
        if est.rest and n_rest is None:
            n_rest = k
    assert n_rest is not None and n_rest * DT == pytest.approx(est.rest_min_s, abs=0.05)
    assert est.rest
    # a turn at 1 rad/s ends the rest within a few samples...
    for k in range(20):
        est.update((1.0, 0.0, 0.0), accel_for(Q.from_axis_angle((1, 0, 0), k * DT)), DT)
    assert not est.rest
    # ...and so does a shake of the accelerometer alone (a hand-held device, gyro still)
    est2 = after_startup(ImuHorizon())
    for _ in range(int(2.0 / DT)):
        est2.update(ZERO, UP, DT)
    assert est2.rest
    for k in range(20):
        est2.update(ZERO, (0.3 * (-1) ** k, 0.0, 1.0), DT)
    assert not est2.rest


def test_a_slow_steady_rotation_is_not_taken_for_rest() -> None:
    """A turn at 0.2 rad/s (beyond bias_max) with consistent accelerometer readings."""
    est = after_startup(ImuHorizon())
    truth = est.q
    w = (0.2, 0.0, 0.0)
    for _ in range(int(5.0 / DT)):
        truth = Q.normalize(Q.mul(truth, Q.from_rate(w, DT)))
        est.update(w, accel_for(truth), DT)
        assert not est.rest
    assert est.bias == (0.0, 0.0, 0.0)


def test_gyro_bias_is_learnt_at_rest_on_all_three_axes() -> None:
    bias = (0.02, -0.015, 0.01)  # rad/s (about 1 deg/s)
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(5.0))
    est = ImuHorizon(truth)
    for _ in range(int(10.0 / DT)):
        est.update(bias, accel_for(truth), DT)
    assert est.rest
    # all three (at rest even the one about "up", which no accelerometer shows)
    assert est.bias == pytest.approx(bias, abs=1e-4)
    assert Q.tilt_error_deg(est.q, truth) < 0.05
    off = ImuHorizon(truth)
    off.rest_bias_tau_s = 0.0
    off.bias_gain = 0.0  # (nor the seed's filter's, which runs until the first rest)
    for _ in range(int(10.0 / DT)):
        off.update(bias, accel_for(truth), DT)
    assert off.bias == (0.0, 0.0, 0.0)
    assert Q.tilt_error_deg(off.q, truth) > 1.0  # the low-pass lags a drifting gyro frame


def test_lag_compensation_reduces_the_error_of_a_drifting_gyro() -> None:
    """Without rest (so without bias learning) a gyro bias drifts the gyro frame at a
    constant rate; the low-pass lags that ramp by ~ acc_tau_s x rate, which acc_lead
    compensates (1 = exactly, for a ramp)."""
    bias = (0.005, -0.004, 0.0)  # rad/s
    truth = Q.from_axis_angle((1.0, 0.0, 0.0), math.radians(5.0))

    def final_err(lead: float) -> float:
        est = after_startup(ImuHorizon(truth), accel_for(truth))
        est.rest_min_s = 60.0  # never "at rest" here: no bias learning
        est.acc_lead = lead
        for _ in range(int(50.0 / DT)):
            est.update(bias, accel_for(truth), DT)
        return Q.tilt_error_deg(est.q, truth)

    without = final_err(0.0)
    assert without == pytest.approx(math.degrees(math.hypot(*bias) * 3.5), rel=0.1)
    assert final_err(1.0) < without / 10.0


def test_linear_acceleration_averages_out_of_the_inertial_low_pass() -> None:
    """A device carried back and forth (±0.3 g at 0.5 Hz, horizontal in the world) while
    turning about "up" at 1 rad/s: the at-rest filter's tilt error is far smaller than
    the seed's filter's (whose rate limit grows with the body rate)."""
    worst = {}
    w = (0.0, 0.0, 1.0)
    for tau in (0.0, 3.5):
        est = ImuHorizon()
        est.acc_tau_s = tau
        after_startup(est)
        truth = est.q
        worst[tau] = 0.0
        for k in range(int(20.0 / DT)):
            truth = Q.normalize(Q.mul(truth, Q.from_rate(w, DT)))
            push = 0.3 * math.cos(2.0 * math.pi * 0.5 * k * DT)
            est.update(w, Q.rotate_inv(truth, (push, 0.0, 1.0)), DT)
            if k * DT > 5.0:
                worst[tau] = max(worst[tau], Q.tilt_error_deg(est.q, truth))
    assert worst[3.5] < 1.0  # measured 0.63° (the seed's filter: 1.66°)
    assert worst[3.5] < worst[0.0] / 2.0


def test_switching_between_flight_and_ground_is_continuous() -> None:
    truth = Q.from_axis_angle((0.0, 1.0, 0.0), math.radians(3.0))
    est = after_startup(ImuHorizon(truth), accel_for(truth))
    assert est._vi_on
    q_ground = est.q
    est.flying = True  # armed: the seed's path (the one tested above)
    est.update(ZERO, accel_for(truth), DT)
    assert not est._vi_on
    assert math.degrees(Q.angle_between(est.q, q_ground)) < 0.01
    q_air = est.q
    est.flying = False  # landed: the at-rest filter starts again from the estimate
    est.update(ZERO, accel_for(truth), DT)
    assert est._vi_on
    assert math.degrees(Q.angle_between(est.q, q_air)) < 0.01
    for _ in range(int(5.0 / DT)):
        est.update(ZERO, accel_for(truth), DT)
    assert Q.tilt_error_deg(est.q, truth) < 0.05
