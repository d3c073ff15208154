"""shared.bf_descent in virtual time: a point-mass vehicle with Betaflight's baro filter.

The plant: thrust = weight x (throttle / true hover)², linear drag, an inelastic ground
at 0; Betaflight's altitude is the height through a 3 Hz PT2 at 100 Hz
(``flight/position.c``); the relay samples it at 10 Hz, as its polls do, with a jitter.
"""

from __future__ import annotations

import math
import random

import pytest

from shared.bf_descent import (
    AccScale,
    BfVertical,
    DescentConfig,
    HoverLearner,
    Landing,
    Sample,
    TouchdownDetector,
    VerticalSpeed,
    descent_problem,
    hover_prior,
)

G = 9.80665
DT = 0.001
POLL_S = 0.1
ONE_G = 256.0
MAX_HOP_M = 0.01


class Pt2:
    def __init__(self, hz: float, dt: float) -> None:
        rc = 1.0 / (2 * math.pi * hz * 1.553774)  # Betaflight's pt2FilterGain cutoff correction
        self.k = dt / (rc + dt)
        self.s1 = 0.0
        self.s2 = 0.0

    def apply(self, x: float) -> float:
        self.s1 += (x - self.s1) * self.k
        self.s2 += (self.s1 - self.s2) * self.k
        return self.s2


class Vehicle:
    """Point mass + Betaflight's altitude/vario filters (100 Hz altitude task)."""

    def __init__(
        self,
        hover: float,
        z: float = 0.0,
        drag: float = 0.08,
        acc_noise_g: float = 0.0,
        baro_noise_m: float = 0.0,
    ) -> None:
        self.hover = hover
        self.acc_noise_g = acc_noise_g
        self.baro_noise_m = baro_noise_m
        """The pressure's noise as height, before Betaflight's filter: uniform."""
        """The accelerometer's vibration, as SITL's after Betaflight's filter: uniform."""
        self._rng = random.Random(7)
        self.z = z
        self.vz = 0.0
        self.drag = drag
        self.t = 0.0
        self.alt_f = Pt2(3.0, 0.01)
        for _ in range(300):
            self.alt_f.apply(z)
        self.alt = z
        self.impact = 0.0
        self.touchdown_v: float | None = None
        self.touchdown_t: float | None = None
        self.hop_m = 0.0
        """The highest the vehicle rose again after its first touchdown (a hop)."""
        self._k = 0

    def step(self, throttle: float, n: int) -> None:
        for _ in range(n):
            a = G * ((throttle / self.hover) ** 2 - 1.0) - self.drag * self.vz
            on_ground = self.z <= 0.0 and a <= 0.0 and self.vz <= 0.0
            if on_ground:
                self.vz = 0.0
                self.z = 0.0
            else:
                self.vz += a * DT
                self.z += self.vz * DT
                if self.touchdown_t is not None:
                    self.hop_m = max(self.hop_m, self.z)
                if self.z < 0.0:
                    if self.touchdown_v is None:
                        self.touchdown_v, self.touchdown_t = -self.vz, self.t
                    self.impact = -self.vz / 0.02 / G  # landing gear: 20 ms to stop
                    self.z, self.vz = 0.0, 0.0
            self.t += DT
            self._k += 1
            if self._k % 10 == 0:
                noise = (
                    self.baro_noise_m * self._rng.uniform(-1.0, 1.0) if self.baro_noise_m else 0.0
                )
                self.alt = round(self.alt_f.apply(self.z + noise), 2)  # MSP_ALTITUDE: cm

    def sample(self, throttle: float) -> Sample:
        fz = 1.0 + (self.impact if self.impact > 0 else 0.0)
        if self.z > 0.0 or self.impact:
            fz = (throttle / self.hover) ** 2 + self.impact
        self.impact = 0.0
        fz += self.acc_noise_g * self._rng.uniform(-1.0, 1.0)
        return Sample(
            throttle=throttle,
            roll_deg=0.0,
            pitch_deg=0.0,
            gyro_dps=(0.5, -0.3, 0.2),
            acc=(0.0, 0.0, fz * ONE_G),
            altitude_m=self.alt,
        )


def scale() -> AccScale:
    s = AccScale()
    for _ in range(10):
        s.rest((1.0, -2.0, ONE_G))
    return s


def polls(seconds: float, t0: float = 0.0) -> list[float]:
    """Poll times: every 0.1 s with a 0-40 ms delay (a loaded machine's serial task)."""
    out, k = [], 1
    while k * POLL_S <= seconds + 1e-9:
        out.append(t0 + k * POLL_S + 0.04 * ((k * 7919) % 11) / 10)
        k += 1
    return out


def fly(vehicle: Vehicle, bv: BfVertical, throttle_of: object, seconds: float) -> None:
    t = vehicle.t
    for tp in polls(seconds, t):
        thr = throttle_of(tp, vehicle)  # type: ignore[operator]
        vehicle.step(thr, round((tp - vehicle.t) / DT))
        bv.sample(tp, vehicle.sample(thr), True)


def learn(vehicle: Vehicle, throttle_of: object, seconds: float) -> HoverLearner:
    bv = BfVertical()
    bv.scale = scale()
    fly(vehicle, bv, throttle_of, seconds)
    return bv.learner


def hold_height(target: float) -> object:
    def f(t: float, v: Vehicle) -> float:
        return v.hover * math.sqrt(max(0.2, 1.0 + 0.4 * (target - v.z) - 0.8 * v.vz))

    return f


def land(
    vehicle: Vehicle, hover: float, limit_s: float = 60.0, max_sink: float = 1.15
) -> tuple[float, float]:
    """Fly a landing; (touchdown speed, seconds from the touchdown to the disarm)."""
    bv = BfVertical()
    bv.scale = scale()
    # polls before the landing (the vertical speed needs a window of them)
    fly(vehicle, bv, lambda t, v: v.hover * math.sqrt(max(0.2, 1 - 0.8 * v.vz)), 1.0)
    bv.learner.hover = hover
    landing = bv.start_landing(vehicle.t)
    fastest_descent = 0.0
    for t in polls(limit_s, vehicle.t):
        vehicle.step(landing.throttle, round((t - vehicle.t) / DT))
        fastest_descent = max(fastest_descent, -vehicle.vz)
        if bv.sample(t, vehicle.sample(landing.throttle), True):
            assert vehicle.z == 0.0 and vehicle.vz == 0.0, "disarmed in the air"
            assert fastest_descent <= max_sink, fastest_descent
            assert vehicle.hop_m <= MAX_HOP_M, (
                f"it hopped {vehicle.hop_m:.3f} m after touching down"
            )
            if vehicle.touchdown_t is None:  # it never left the ground
                return 0.0, 0.0
            assert vehicle.touchdown_v is not None
            return vehicle.touchdown_v, t - vehicle.touchdown_t
    raise AssertionError(f"no touchdown in {limit_s} s (z {vehicle.z:.2f} m)")


def test_hover_is_learned_in_a_hover_and_in_a_climb() -> None:
    learner = learn(Vehicle(0.364), hold_height(5.0), 20.0)
    assert learner.hover == pytest.approx(0.364, abs=0.01)

    heavy = learn(Vehicle(0.45), hold_height(8.0), 6.0)  # climbing and settling: f_z counts
    assert heavy.hover == pytest.approx(0.45, abs=0.015)


def test_nothing_is_learned_on_the_ground_or_tilted() -> None:
    learner = learn(Vehicle(0.364), lambda t, v: 0.2, 5.0)
    assert learner.hover is None
    cfg = DescentConfig()
    tilted = HoverLearner(cfg)
    s = Sample(0.4, 20.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 3.0)
    for k in range(30):
        tilted.update(k * 0.1, s, (0.0, 0.0, 1.0), 0.0)
    assert tilted.hover is None


@pytest.mark.parametrize(
    ("height", "true_hover", "assumed"),
    [(3.0, 0.364, 0.364), (10.0, 0.364, 0.364), (10.0, 0.364, 0.38), (6.0, 0.40, 0.38)],
)
def test_landing_from_a_hover_is_gentle_and_disarms_within_3_s(
    height: float, true_hover: float, assumed: float
) -> None:
    v = Vehicle(true_hover, z=height)
    speed, after = land(v, assumed)
    assert speed <= 1.0
    assert 0.0 < after <= 3.0


def test_a_prior_12_percent_low_still_touches_down_gently() -> None:
    v = Vehicle(0.364, z=8.0)
    speed, after = land(v, 0.32, max_sink=2.0)  # nothing learned, the pilot was low
    assert speed <= 1.0
    assert after <= 3.0


def test_landing_while_climbing_fast() -> None:
    v = Vehicle(0.364, z=5.0)
    v.step(0.5, 1000)  # climbing at several m/s when the abort comes
    assert v.vz > 3.0
    speed, after = land(v, 0.364, max_sink=1.5)  # stopping the climb overshoots a little
    assert speed <= 1.0
    assert after <= 3.0


def test_on_the_ground_it_disarms_quickly() -> None:
    v = Vehicle(0.364, z=0.0)
    speed, after = land(v, 0.364, limit_s=3.0)
    assert speed < 0.1
    assert after <= 2.5


def test_a_hover_is_never_a_touchdown() -> None:
    cfg = DescentConfig()
    det = TouchdownDetector(cfg)
    det.descended = True
    s = Sample(0.364, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 5.0)
    assert not any(det.update(k * 0.1, s, (0.0, 0.0, 1.0), 0.0, 1.0) for k in range(100))


def test_a_spinning_vehicle_is_not_still() -> None:
    det = TouchdownDetector(DescentConfig())
    s = Sample(0.1, 0.0, 0.0, (0, 0, 90.0), (0, 0, ONE_G), 0.0)
    assert not any(det.update(k * 0.1, s, (0.0, 0.0, 1.0), 0.0, 1.0 - k / 50) for k in range(50))


def test_an_impact_shortens_the_wait() -> None:
    det = TouchdownDetector(DescentConfig())
    hit = Sample(0.3, 0.0, 0.0, (0, 0, 0), (0, 0, 4 * ONE_G), 0.0)
    rest = Sample(0.2, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 0.0)
    det.update(0.0, hit, (0.0, 0.0, 4.0), 0.0, 1.0)
    assert det.impact
    t = 0.1
    while not det.update(t, rest, (0.0, 0.0, 1.0), 0.0, 1.0 - t):  # the thrust runs down
        t += 0.1
        assert t < 2.0
    cfg = DescentConfig()  # the wait, then the thrust run down to land_thrust_max
    assert t <= 0.1 + max(cfg.impact_land_time_s, 1.0 - cfg.land_thrust_max) + 0.1 + 1e-9


def test_vertical_speed_follows_a_steady_climb_and_needs_a_window() -> None:
    cfg = DescentConfig()
    est = VerticalSpeed(cfg)
    s0 = Sample(0.4, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 0.0)
    assert est.update(0.0, s0, (0.0, 0.0, 1.0)) is None
    vz = None
    for k in range(1, 10):
        s = Sample(0.4, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 0.7 * k * 0.1)
        vz = est.update(k * 0.1, s, (0.0, 0.0, 1.0))
    assert vz == pytest.approx(0.7)
    nobaro = Sample(0.4, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), None)
    assert est.update(1.0, nobaro, None) is None


def test_acc_scale_and_prior_and_problem() -> None:
    s = scale()
    assert s.one_g == pytest.approx(math.sqrt(1 + 4 + ONE_G**2))
    s.rest((0.0, 0.0, 2 * ONE_G))  # a knock: not rest
    assert s.one_g == pytest.approx(math.sqrt(1 + 4 + ONE_G**2))
    assert AccScale().g((0.0, 0.0, 1.0)) is None
    cfg = DescentConfig()
    assert hover_prior(None, 0.37, cfg) == 0.37
    assert hover_prior(0.35, 0.9, cfg) == 0.35
    assert hover_prior(None, 0.0, cfg) == cfg.hover_min
    assert descent_problem(True) is None
    problem = descent_problem(False)
    assert problem is not None and "barometer" in problem


def test_a_shaking_accelerometer_on_the_ground_still_ends_in_a_disarm() -> None:
    """Vibration at low throttle keeps the speed estimate's lead term (and so the
    stillness) from settling; the barometer's rule sees the thrust far below hover and
    the altitude not moving for ground_time_s: down."""
    cfg = DescentConfig()
    det = TouchdownDetector(cfg)
    det.descended = True
    t, k = 0.0, 0
    while True:
        shake = 0.4 if k % 2 else -0.4  # ±0.4 g: never still by the accelerometer
        s = Sample(0.25, 0.0, 0.0, (1.0, -2.0, 1.0), (0, 0, (1 + shake) * ONE_G), 0.02 * (k % 3))
        if det.update(t, s, (0.0, 0.0, 1.0 + shake), 0.6 * shake, 0.5):
            break
        t, k = t + 0.1, k + 1
        assert t < cfg.ground_time_s + 0.5
    assert t >= cfg.ground_time_s - 1e-9 and det.touchdown_t == 0.0


def test_the_barometer_rule_never_fires_in_a_descent() -> None:
    """Low thrust in the air is a fall: the altitude moves, the rule starts again."""
    det = TouchdownDetector(DescentConfig())
    det.descended = True
    for k in range(100):
        s = Sample(0.25, 0.0, 0.0, (0, 0, 0), (0, 0, ONE_G), 20.0 - 0.4 * k * 0.1)
        assert not det.update(k * 0.1, s, (0.0, 0.0, 1.0), -0.4, 0.6)


def test_ground_contact_caps_the_thrust_while_the_altitude_slope_lags() -> None:
    """A 0.9 m/s touchdown (as in SITL): the specific force jumps beyond what the thrust
    explains; the slope of the altitude still reads a sink for a quarter second, which
    alone would ask for more than hover (a hop). From the contact on the throttle stays at
    most contact_thrust of the hover thrust; the touchdown follows."""
    cfg = DescentConfig()
    hover = 0.362
    landing = Landing(cfg, hover, 0.0)
    landing.detector.descended = True
    alt, t = 0.5, 0.0
    for _ in range(5):  # sinking at 0.9 m/s, thrust a little above hover (braking)
        t += 0.1
        alt -= 0.09
        s = Sample(landing.throttle, 0.0, 0.0, (1.0, 0.0, 0.0), (0, 0, 1.1 * ONE_G), alt)
        landing.update(t, s, (0.0, 0.0, 1.1), -0.9)
    assert landing.detector.contact_t is None and landing.throttle > hover
    t += 0.1
    hit = Sample(landing.throttle, 0.0, 0.0, (1.0, 0.0, 0.0), (0, 0, 1.7 * ONE_G), 0.0)
    landing.update(t, hit, (0.0, 0.0, 1.7), 1.9)  # the lead term's jump at the impact
    assert landing.detector.contact_t == t
    cap = hover * math.sqrt(cfg.contact_thrust)
    lagging = [-0.6, -0.55, -0.5, -0.35, -0.2, -0.1] + [0.0] * 14
    rest = Sample(0.0, 0.0, 0.0, (1.0, 0.0, 0.0), (0, 0, ONE_G), 0.0)
    t_contact = t
    for vz in lagging:
        assert landing.throttle <= cap + 1e-12
        t += 0.1
        if landing.update(t, rest, (0.0, 0.0, 1.0), vz):
            break
    assert landing.detector.down and t - t_contact <= 2.0


def test_a_contact_that_keeps_sinking_was_in_the_air() -> None:
    """A false contact (a gust's push while sinking): after contact_hold_s the vehicle
    still sinks, the cap is released and the descent controller brakes again."""
    cfg = DescentConfig()
    det = TouchdownDetector(cfg)
    det.descended = True
    s = Sample(0.36, 0.0, 0.0, (1.0, 0.0, 0.0), (0, 0, ONE_G), 2.0)
    det.update(0.0, s, (0.0, 0.0, 1.0), -0.5, 1.0)
    det.update(0.1, s, (0.0, 0.0, 1.5), -0.5, 1.0)
    assert det.contact_t == 0.1
    t = 0.1
    while det.contact_t is not None:
        t += 0.1
        det.update(t, s, (0.0, 0.0, 1.0), -0.9, 0.88)
        assert t < 0.1 + cfg.contact_hold_s + 0.15
    assert not det.impact and not det.down


@pytest.mark.parametrize(
    ("acc_noise_g", "baro_noise_m", "max_after_s", "max_sink", "max_touchdown"),
    [(0.2, 0.0, 2.5, 1.3, 1.0), (0.15, 0.3, 3.0, 1.3, 1.0), (0.25, 0.3, 8.0, 1.5, 1.2)],
)
@pytest.mark.parametrize("height", [2.0, 4.0, 10.0])
def test_a_vibrating_accelerometer_and_a_wandering_barometer_land_without_a_hop(
    height: float,
    acc_noise_g: float,
    baro_noise_m: float,
    max_after_s: float,
    max_sink: float,
    max_touchdown: float,
) -> None:
    """SITL's accelerometer at hover power reads ±0.15 g from poll to poll and its
    barometer wanders ±0.1 m on the ground (baro_noise 0.3 before the 3 Hz filter): the
    speed estimate's lead must not turn the vibration into a sink the controller brakes
    with more than hover on the ground (a hop), neither noise may keep the stillness from
    settling, and no noise may make a swing in the air a touchdown (``land`` checks)."""
    for seed in range(5):
        v = Vehicle(0.364, z=height, acc_noise_g=acc_noise_g, baro_noise_m=baro_noise_m)
        v._rng.seed(seed)
        speed, after = land(v, 0.362, max_sink=max_sink)  # the noise: a rougher descent
        assert speed <= max_touchdown
        assert after <= max_after_s, (seed, after)


def test_the_top_of_a_swing_after_braking_is_not_a_touchdown() -> None:
    """CI, SITL: a landing braked a 1 m/s sink at 1.3 m, the vehicle stopped near 1.0 m
    and rose 10 cm; the thrust fell back from the braking (115 % of hover) to 84 % while
    the speed read near 0 for a second, and the old rule (a 12 % drop from the streak's
    top) disarmed it 1 m up. In the air that thrust shows in the accelerometer (the
    specific force is the thrust), on the ground it does not (the legs carry the rest)."""
    cfg = DescentConfig()
    det = TouchdownDetector(cfg)
    det.descended = True
    t = 0.0
    for k in range(12):  # 1.2 s: thrust from 1.15 to 0.84 of hover, the vehicle in the air
        frac = 1.15 - 0.31 * k / 11
        s = Sample(0.35, 0.0, 0.0, (3.0, 1.0, 0.0), (0, 0, frac * ONE_G), 1.0 + 0.01 * (k % 3))
        assert not det.update(t, s, (0.0, 0.0, frac), 0.02 * (k % 3) - 0.02, frac), k
        t += 0.1
    for k in range(10):  # and then the same thrust, held: it sinks (and is never down)
        s = Sample(0.33, 0.0, 0.0, (3.0, 1.0, 0.0), (0, 0, 0.84 * ONE_G), 1.0 - 0.05 * k)
        assert not det.update(t, s, (0.0, 0.0, 0.84), -0.1 * k, 0.84)
        t += 0.1
