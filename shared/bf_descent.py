"""The relay's landing of a Betaflight vehicle: hover learner, descent controller, touchdown.

Betaflight in ANGLE mode holds attitude, not height: a failsafe or an abort at a fixed
throttle either falls (below hover) or climbs away (above it). The relay's Betaflight
backend (``relay/betaflight.py``) therefore flies the descent itself from what
Betaflight reports over MSP, polled at 10 Hz (docs/BETAFLIGHT.md "Abort, link loss and
the end of a table"):

* :class:`HoverLearner`, while the pilot flies: the hover throttle from the throttle the
  relay sends, corrected by the accelerometer's body-Z reading (thrust ∝ throttle², so
  ``hover = throttle / sqrt(f_z)``: right while accelerating too), only while level,
  airborne and not climbing or sinking fast; as the project's controller learns it
  (``onboard/vertical.py``).
* :class:`VerticalSpeed`: the vertical speed from Betaflight's barometric altitude
  (``MSP_ALTITUDE``): the least-squares slope of the last ``vz_window_s`` of samples
  (by their arrival times), led by ``vz_lead_s`` times the vertical acceleration from
  the accelerometer (the window's and the baro filter's lag). Betaflight's own vario in
  the same reply is not used: in SITL it read about twice the true speed and lagged by
  about 0.5 s (docs/BETAFLIGHT.md "What the relay does on the way down").
* :class:`DescentController`: a vertical-speed PI around the learned hover thrust,
  flying ``-descent_rate`` (half of it in the last ``final_height_m`` above the take-off
  point), at most ``ceiling`` throttle and at least ``min_throttle``.
* :class:`TouchdownDetector`: the vehicle is down when, for ``land_time_s``, the vertical
  speed is near 0 (the altitude's slope or the lead-corrected speed: each is blind to one
  sensor's noise), the gyro still and the accelerometer at 1 g, and meanwhile the
  descent controller ran the thrust down to ``land_thrust_max`` of the hover thrust while
  the accelerometer kept reading 1 g on average (the ground carries the rest; in the air
  the specific force is the thrust), having descended (or being within ``near_ground_m``
  of the take-off height). An impact (a sample beyond
  ``impact_g``) or a ground contact (``contact_excess_g``, which also caps the thrust
  below hover: no hop) shortens the wait; the barometer's rule stands beside it.
* :class:`BfVertical`: the three fed from one stream of polls (what the backend uses).
* :func:`descent_problem`: why no controlled descent can be had (no barometer: no
  altitude), to refuse the arm before take-off.

Pure: no I/O, no clock of its own; every method takes ``now`` (seconds, any monotonic
origin) and the unit tests run it in virtual time (``tests/test_bf_descent.py``).
Throttle is Betaflight's throttle channel as a fraction, ``(µs - 1000) / 1000``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G = 9.80665


@dataclass(frozen=True, slots=True)
class DescentConfig:
    """The landing's settings (docs/BETAFLIGHT.md "What the relay does on the way down")."""

    descent_rate_mps: float = 0.8
    """Target sink rate (m/s), half of it in the final stage: 0.8 so that the overshoot
    the estimate's lag leaves keeps the sink at or near 1 m/s (tests/test_bf_descent.py)."""
    final_height_m: float = 3.0
    final_rate_fraction: float = 0.5
    rate_slew_mps2: float = 0.7
    """The target sink rate moves towards the stage's rate at this (m/s²), from the
    vertical speed at the start (no step the estimate's lag would overshoot)."""
    vz_window_s: float = 0.5
    vz_lead_s: float = 0.4
    """The altitude slope over vz_window_s lags by half of it, Betaflight's altitude filter
    (a 3 Hz PT2) by about 0.15 s: the estimate adds vz_lead_s x the vertical acceleration."""
    vz_acc_tau_s: float = 0.3
    """The vertical acceleration of the lead term is low-passed with this time constant:
    the accelerometer at 10 Hz polls reads vibration (0.8-1.2 g from poll to poll in SITL
    at hover power), which the lead would otherwise turn into ±0.6 m/s of speed."""
    vz_kp: float = 2.0
    """Acceleration command per m/s of vertical-speed error (1/s)."""
    vz_ki: float = 1.5
    i_limit: float = 3.0
    i_err_mps: float = 0.5
    """Integrator limit (m/s²): covers a hover estimate 15 % off."""
    acc_down: float = 1.5
    acc_down_climbing: float = 4.0
    """Acceleration command limits (m/s²): down while sinking or level (a gentle start:
    the estimate's lag would otherwise overshoot the rate), down while still climbing (stop
    the climb fast), up."""
    acc_up: float = 4.0
    min_throttle: float = 0.08
    """Rotors keep turning until the touchdown is confirmed."""
    ceiling_factor: float = 1.6
    ceiling_max: float = 0.9
    """The descent never asks for more than ceiling_factor x hover (and never above this)."""
    hover_tau_s: float = 2.0
    hover_min: float = 0.1
    hover_max: float = 0.8
    learn_max_tilt_deg: float = 10.0
    learn_max_vz_mps: float = 1.5
    learn_min_height_m: float = 0.5
    """Hover learning needs the vehicle this far above the take-off point (off the ground)."""
    land_time_s: float = 1.0
    impact_land_time_s: float = 0.4
    land_vz_mps: float = 0.25
    still_slope_mps: float = 0.12
    """Still: the altitude's slope (no lead) within this (m/s): half the final stage's
    0.4 m/s target sink with margin, above the slope of a barometer at rest (cm steps)."""
    land_thrust_max: float = 0.65
    land_acc_mean_g: float = 0.9
    """Down only once the commanded thrust is at most land_thrust_max of the hover thrust
    while, over the stillness, the accelerometer read at least land_acc_mean_g on
    average (ArduPilot's "throttle at the lower limit"). In the air the specific force is
    the thrust: 0.65 of hover reads 0.65 g and a fall at once; on the ground the legs
    carry the rest and it reads 1 g. (A drop of 12 % from the thrust at the start of the
    stillness was the rule before: at the top of a swing after braking a sink the thrust
    falls back from the braking by more than that in the air, and a CI run disarmed a
    vehicle 1 m up: tests/test_bf_descent.py, the swing after braking.)"""
    contact_thrust: float = 0.88
    """The most a vehicle in ground contact is given (of the hover thrust)."""
    ground_rundown_mps2_per_s: float = 3.0
    """While it does not sink (TouchdownDetector.not_sinking), the integrator also runs
    down at this rate (m/s² per s): on the ground the thrust then reaches land_thrust_max
    within about a second (the PI alone, against a speed error of a quarter m/s, took
    2-4 s for a smaller drop); in the air the same drop is a sink that ends it at once."""
    ground_thrust: float = 0.76
    ground_time_s: float = 2.0
    ground_span_m: float = 0.3
    """The barometer's rule, beside the stillness: with the commanded thrust at most
    ground_thrust of the hover thrust for ground_time_s (in the air that is a fall of
    ~5 m), the altitude within ground_span_m all that time and the gyro still, the
    vehicle is down, whatever the accelerometer says (its vibration at low throttle can
    keep the speed estimate's lead term, and so the stillness, from settling)."""
    contact_excess_g: float = 0.35
    contact_hold_s: float = 0.6
    """Ground contact: a sample whose specific force exceeds what the commanded thrust
    explains by contact_excess_g (the ground pushing back; or beyond impact_g) while
    sinking, after the descent or near the take-off height. From then on the thrust stays
    at most contact_thrust of the hover thrust (a vehicle on its legs cannot sink
    further, and the altitude slope, lagging by a quarter second, would otherwise read a
    sink and ask for more than hover: a hop, seen in SITL after a 0.9 m/s touchdown);
    released when, after contact_hold_s (the slope's window and more), the vehicle still
    sinks faster than descended_vz_mps: it was in the air after all."""
    still_gyro_dps: float = 25.0
    still_acc_g: float = 0.3
    impact_g: float = 2.0
    descended_vz_mps: float = 0.3
    near_ground_m: float = 1.0


@dataclass(frozen=True, slots=True)
class Sample:
    """One poll of what Betaflight reports (MSP_ATTITUDE, MSP_RAW_IMU, MSP_ALTITUDE)."""

    throttle: float
    """The throttle the relay sent (0..1)."""
    roll_deg: float
    pitch_deg: float
    gyro_dps: tuple[float, float, float]
    acc: tuple[float, float, float]
    """Accelerometer, Betaflight's raw MSP units (body frame, Z up at rest)."""
    altitude_m: float | None
    """Height above the take-off point (Betaflight zeroes it on arming); None: no baro."""


def descent_problem(has_baro: bool) -> str | None:
    """Why the relay cannot land this vehicle at a controlled rate, or None."""
    if not has_baro:
        return (
            "no barometer: Betaflight reports no altitude (MSP_ALTITUDE), so an "
            "abort or a link loss could not descend at a controlled rate"
        )
    return None


def tilt_cos(roll_deg: float, pitch_deg: float) -> float:
    return math.cos(math.radians(roll_deg)) * math.cos(math.radians(pitch_deg))


class AccScale:
    """1 g in the accelerometer's raw units, the mean magnitude at rest (disarmed).

    MSP_RAW_IMU's scale depends on the board (512 per g on most, 256 in SITL)."""

    def __init__(self) -> None:
        self.one_g: float | None = None
        self._n = 0

    def rest(self, acc: tuple[float, float, float]) -> None:
        m = math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2)
        if m <= 0.0:
            return
        if self.one_g is not None and abs(m / self.one_g - 1.0) > 0.05:
            return  # moved: not at rest
        self._n = min(self._n + 1, 50)
        self.one_g = m if self.one_g is None else self.one_g + (m - self.one_g) / self._n

    def g(self, acc: tuple[float, float, float]) -> tuple[float, float, float] | None:
        if self.one_g is None:
            return None
        k = 1.0 / self.one_g
        return (acc[0] * k, acc[1] * k, acc[2] * k)


class VerticalSpeed:
    """Vertical speed (m/s, up) from the altitude samples and the accelerometer."""

    def __init__(self, cfg: DescentConfig) -> None:
        self.cfg = cfg
        self._samples: list[tuple[float, float]] = []
        self.vz: float | None = None
        self.slope: float | None = None
        """The altitude's slope alone (no lead): one of the stillness's two speeds, and
        what the run-down and a contact's release are judged by."""
        self._az: tuple[float, float] | None = None
        """(time, low-passed vertical acceleration in m/s²)"""

    def reset(self) -> None:
        self._samples.clear()
        self.vz = self.slope = None
        self._az = None

    def _filtered_az(self, now: float, az: float) -> float:
        if self._az is None:
            self._az = (now, az)
            return az
        t, f = self._az
        k = min(1.0, max(0.0, now - t) / self.cfg.vz_acc_tau_s)
        f += (az - f) * k
        self._az = (now, f)
        return f

    def update(
        self, now: float, s: Sample, acc_g: tuple[float, float, float] | None
    ) -> float | None:
        c = self.cfg
        if s.altitude_m is None:
            self.vz = self.slope = None
            return None
        pts = self._samples
        pts.append((now, s.altitude_m))
        while pts and pts[0][0] < now - c.vz_window_s - 1e-9:
            pts.pop(0)
        if len(pts) < 3 or pts[-1][0] - pts[0][0] < 0.5 * c.vz_window_s:
            self.vz = self.slope = None
            return None
        n = len(pts)
        mt = sum(t for t, _ in pts) / n
        mz = sum(z for _, z in pts) / n
        stt = sum((t - mt) ** 2 for t, _ in pts)
        vz = sum((t - mt) * (z - mz) for t, z in pts) / stt
        self.slope = vz
        if acc_g is not None:
            az = (acc_g[2] * tilt_cos(s.roll_deg, s.pitch_deg) - 1.0) * G
            vz += c.vz_lead_s * self._filtered_az(now, max(-G, min(G, az)))
        self.vz = vz
        return vz


class HoverLearner:
    """The hover throttle, learned while the pilot flies (a slow filter, as ArduPilot's
    MOT_THST_HOVER): ``throttle² / f_z`` is the hover throttle² (thrust ∝ throttle²)."""

    def __init__(self, cfg: DescentConfig) -> None:
        self.cfg = cfg
        self.hover: float | None = None
        self.learned_s = 0.0
        self._p2 = 0.0
        self._fz = 1.0
        self._t: float | None = None

    def update(
        self, now: float, s: Sample, acc_g: tuple[float, float, float] | None, vz: float | None
    ) -> None:
        c = self.cfg
        dt = 0.0 if self._t is None else now - self._t
        self._t = now
        if not 0.0 < dt < 1.0 or acc_g is None:
            return
        if s.altitude_m is None or vz is None or s.altitude_m < c.learn_min_height_m:
            return
        if tilt_cos(s.roll_deg, s.pitch_deg) < math.cos(math.radians(c.learn_max_tilt_deg)):
            return
        if abs(vz) > c.learn_max_vz_mps or s.throttle <= c.min_throttle:
            return
        fz = acc_g[2]
        if not 0.3 < fz < 3.0:
            return
        k = min(1.0, dt / c.hover_tau_s)
        if self.learned_s == 0.0:
            self._p2, self._fz = s.throttle * s.throttle, fz
        else:
            self._p2 += (s.throttle * s.throttle - self._p2) * k
            self._fz += (fz - self._fz) * k
        self.learned_s += dt
        h = math.sqrt(self._p2 / self._fz)
        self.hover = min(c.hover_max, max(c.hover_min, h))


class DescentController:
    """Vertical-speed PI around the hover thrust (see the module doc)."""

    def __init__(self, cfg: DescentConfig, hover: float) -> None:
        self.cfg = cfg
        self.hover = hover
        self.ceiling = min(cfg.ceiling_max, hover * cfg.ceiling_factor)
        self.throttle = hover
        self.target_mps = -cfg.descent_rate_mps
        self._vi = 0.0
        self._t: float | None = None
        self._t0: float | None = None

    def thrust_fraction(self) -> float:
        """The commanded thrust over the hover thrust (below 1: it would sink)."""
        return (self.throttle / self.hover) ** 2

    def contact_throttle(self) -> float:
        """The most a vehicle in ground contact is given (``contact_thrust``)."""
        return self.hover * math.sqrt(self.cfg.contact_thrust)

    def update(
        self,
        now: float,
        s: Sample,
        vz: float | None,
        rundown: bool = False,
        contact: bool = False,
    ) -> float:
        """The throttle to fly until the next sample (``vz``: :class:`VerticalSpeed`'s;
        ``rundown``: the touchdown detector says it does not sink (run the thrust down);
        ``contact``: the detector has seen ground contact)."""
        c = self.cfg
        dt = 0.0 if self._t is None else min(0.5, max(0.0, now - self._t))
        self._t = now
        if contact and self.throttle > self.contact_throttle():
            self.throttle = self.contact_throttle()  # at once, estimate or not
        if vz is None:
            return self.throttle  # no estimate this poll: hold
        if rundown:  # it does not sink: run the thrust down (see the config)
            self._vi = max(-c.i_limit, self._vi - c.ground_rundown_mps2_per_s * dt)
        rate = c.descent_rate_mps
        if s.altitude_m is not None and s.altitude_m < c.final_height_m:
            rate *= c.final_rate_fraction
        if self._t0 is None:
            self._t0 = now
            self.target_mps = max(-rate, min(0.0, vz))
        step = c.rate_slew_mps2 * dt
        self.target_mps = max(self.target_mps - step, min(self.target_mps + step, -rate))
        err = self.target_mps - vz
        # the integrator sees at most ±i_err_mps: stopping a fast climb must not wind it
        ei = max(-c.i_err_mps, min(c.i_err_mps, err))
        vi = max(-c.i_limit, min(c.i_limit, self._vi + c.vz_ki * ei * dt))
        # the limits shape the P part only: the integrator is the correction of the hover
        # estimate and stays whole (a hover 15 % off is corrected at any speed error)
        down = c.acc_down_climbing if vz > c.descended_vz_mps else c.acc_down
        a = max(-down, min(c.acc_up, c.vz_kp * err)) + vi
        ct = max(0.7, tilt_cos(s.roll_deg, s.pitch_deg))
        thrust = self.hover * self.hover * (1.0 + a / G) / ct
        p = math.sqrt(thrust) if thrust > 0.0 else 0.0
        p = max(c.min_throttle, p)
        if p >= self.ceiling:
            p = self.ceiling
            if err > 0.0:
                vi = self._vi  # at the ceiling: no integration upwards
        elif p <= c.min_throttle and err < 0.0:
            vi = self._vi  # at the floor (on the ground): no integration downwards
        if contact and p >= self.contact_throttle():
            p = self.contact_throttle()
            vi = min(vi, self._vi)  # on its legs: no integration upwards
        self._vi = vi
        self.throttle = p
        return p


class TouchdownDetector:
    """Down when still for land_time_s with the thrust run down (see the module doc);
    ``touchdown_t`` is when the stillness began (the estimate of the moment of touchdown)."""

    def __init__(self, cfg: DescentConfig) -> None:
        self.cfg = cfg
        self.descended = False
        self.down = False
        self.still_since: float | None = None
        self._acc_sum = 0.0
        self._acc_n = 0
        """The accelerometer's magnitude (g) summed over the stillness."""
        self.impact = False
        self.touchdown_t: float | None = None
        self._low: tuple[float, float, float] | None = None
        """(since, lowest, highest altitude) while the thrust is at most ground_thrust."""
        self.contact_t: float | None = None
        """When ground contact was seen (DescentConfig.contact_excess_g), None: not now."""
        self._vz_before: float | None = None
        self._rundown = False
        """This sample: not sinking by the barometer, after a contact or near the ground."""

    def update(
        self,
        now: float,
        s: Sample,
        acc_g: tuple[float, float, float] | None,
        vz: float | None,
        thrust: float,
        slope: float | None = None,
    ) -> bool:
        """``thrust``: the commanded thrust over the hover thrust, (throttle / hover)²;
        ``slope``: the altitude's slope without the acceleration's lead (default ``vz``),
        one of the stillness's two speeds (the lead's vibration, ±0.5 m/s at 10 Hz polls
        even filtered, broke the stillness again and again on the ground) and what a
        contact's release is judged by; the slope's lag is covered by the thrust and
        accelerometer condition of the touchdown (DescentConfig.land_thrust_max)."""
        c = self.cfg
        if self.down:
            return True
        if vz is not None and vz < -c.descended_vz_mps:
            self.descended = True
        if slope is None:
            slope = vz
        near = s.altitude_m is not None and s.altitude_m < c.near_ground_m
        mag = None if acc_g is None else math.sqrt(sum(a * a for a in acc_g))
        if mag is not None and mag > c.impact_g:
            self.impact = True
        self._contact(now, near, mag, vz, slope, thrust)
        settling = self.descended or near
        gyro_still = max(abs(g) for g in s.gyro_dps) < c.still_gyro_dps
        not_falling = slope is not None and slope > -c.still_slope_mps and gyro_still
        self._rundown = not_falling and (self.contact_t is not None or near)
        if self._on_the_ground(now, s, thrust):
            self.down = True
            self.touchdown_t = self._low[0] if self._low is not None else now
            return True
        still = (
            settling
            and slope is not None
            and vz is not None
            and (abs(slope) < c.still_slope_mps or abs(vz) < c.land_vz_mps)
            and gyro_still
            and mag is not None
            and abs(mag - 1.0) < c.still_acc_g
        )
        if not still:
            self.still_since = None
            return False
        assert mag is not None
        if self.still_since is None:
            self.still_since = now
            self._acc_sum, self._acc_n = 0.0, 0
        self._acc_sum += mag
        self._acc_n += 1
        wait = c.impact_land_time_s if self.impact else c.land_time_s
        if (
            now - self.still_since >= wait
            and thrust <= c.land_thrust_max
            and self._acc_sum / self._acc_n >= c.land_acc_mean_g
        ):
            self.down = True
            self.touchdown_t = self.still_since
        return self.down

    def not_sinking(self, now: float) -> bool:
        """Run the thrust down (DescentConfig.ground_rundown_mps2_per_s): still for
        impact_land_time_s, or, after a ground contact or within near_ground_m of the
        take-off height, the altitude's slope above -still_slope_mps (not sinking, by the
        barometer alone: the lead's vibration cannot hide it) with the gyro still (a soft
        touchdown at hover thrust floats on the ground otherwise). In the air that drop is
        a sink, which ends it."""
        c = self.cfg
        if self.still_since is not None and now - self.still_since >= c.impact_land_time_s:
            return True
        return self._rundown

    def _contact(
        self,
        now: float,
        near: bool,
        mag: float | None,
        vz: float | None,
        slope: float | None,
        thrust: float,
    ) -> None:
        """Ground contact seen or released (DescentConfig.contact_excess_g)."""
        c = self.cfg
        before, self._vz_before = self._vz_before, vz
        if self.contact_t is not None:
            held = now - self.contact_t >= c.contact_hold_s
            if held and slope is not None and slope < -c.descended_vz_mps:
                self.contact_t = None  # still sinking: it was in the air
                self.impact = False
            return
        if mag is None or not (self.descended or near):
            return
        sinking = before is not None and before < -c.descended_vz_mps
        if sinking and (mag > c.impact_g or mag - thrust > c.contact_excess_g):
            self.contact_t = now
            self.impact = True

    def _on_the_ground(self, now: float, s: Sample, thrust: float) -> bool:
        """The barometer's rule (DescentConfig.ground_thrust)."""
        c = self.cfg
        alt = s.altitude_m
        if (
            alt is None
            or thrust > c.ground_thrust
            or not (self.descended or alt < c.near_ground_m)
            or max(abs(g) for g in s.gyro_dps) >= c.still_gyro_dps
        ):
            self._low = None
            return False
        if self._low is None:
            self._low = (now, alt, alt)
            return False
        since, lo, hi = self._low
        lo, hi = min(lo, alt), max(hi, alt)
        if hi - lo >= c.ground_span_m:  # it moves: start again from here
            self._low = (now, alt, alt)
            return False
        self._low = (since, lo, hi)
        return now - since >= c.ground_time_s


class Landing:
    """One landing: a descent controller and a touchdown detector fed the same samples."""

    def __init__(self, cfg: DescentConfig, hover: float, now: float) -> None:
        self.cfg = cfg
        self.started_t = now
        self.controller = DescentController(cfg, hover)
        self.detector = TouchdownDetector(cfg)

    @property
    def throttle(self) -> float:
        return 0.0 if self.detector.down else self.controller.throttle

    def update(
        self,
        now: float,
        s: Sample,
        acc_g: tuple[float, float, float] | None,
        vz: float | None,
        slope: float | None = None,
    ) -> bool:
        """Feed one sample; True once the vehicle is down (disarm now)."""
        if self.detector.down:
            return True
        frac = self.controller.thrust_fraction()
        # the detector sees this sample first: a contact caps this poll's throttle already
        down = self.detector.update(now, s, acc_g, vz, frac, slope)
        contact = self.detector.contact_t is not None
        self.controller.update(now, s, vz, self.detector.not_sinking(now), contact)
        return down


class BfVertical:
    """What the backend keeps per controller: 1 g, vertical speed, hover, the landing.

    ``sample(now, s, armed)`` on every poll; ``start_landing(now)`` when the relay must
    bring the vehicle down (abort, link loss, end of a table); then ``landing.throttle``
    is the throttle to send and ``landing.detector.down`` says: disarm."""

    def __init__(self, cfg: DescentConfig | None = None) -> None:
        self.cfg = cfg or DescentConfig()
        self.scale = AccScale()
        self.speed = VerticalSpeed(self.cfg)
        self.learner = HoverLearner(self.cfg)
        self.landing: Landing | None = None
        self.last_throttle = 0.0
        self.vz: float | None = None
        self.altitude_m: float | None = None

    def sample(self, now: float, s: Sample, armed: bool) -> bool:
        """One poll. True when a landing in progress has just touched down (disarm)."""
        if not armed:
            self.scale.rest(s.acc)
            self.speed.reset()
            self.landing = None
            self.vz = None
            return False
        acc_g = self.scale.g(s.acc)
        self.altitude_m = s.altitude_m
        self.vz = self.speed.update(now, s, acc_g)
        if self.landing is None:
            self.last_throttle = s.throttle
            self.learner.update(now, s, acc_g, self.vz)
            return False
        was = self.landing.detector.down
        return self.landing.update(now, s, acc_g, self.vz, self.speed.slope) and not was

    def start_landing(self, now: float, last_power: float | None = None) -> Landing:
        """Start (or keep) the landing; ``last_power``: the pilot's last power (the
        FAILSAFE setpoint's), the hover prior when nothing was learned (else the last
        throttle polled)."""
        if self.landing is None:
            last = self.last_throttle if last_power is None else last_power
            hover = hover_prior(self.learner.hover, last, self.cfg)
            self.landing = Landing(self.cfg, hover, now)
        return self.landing

    def end_landing(self) -> None:
        self.landing = None


def hover_prior(learned: float | None, last_throttle: float, cfg: DescentConfig) -> float:
    """The hover throttle a landing starts from: the learned one, else the pilot's last
    throttle (a pilot who flies is near hover), bounded."""
    h = learned if learned is not None else last_throttle
    return min(cfg.hover_max, max(cfg.hover_min, h))
