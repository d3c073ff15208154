"""Lockstep: the controller's vertical loop (SETPOINT_V climb / height, the HOLD flag).

Generous bounds; the tuned numbers are measured by bench/vertical_step.py
(docs/PERFORMANCE.md "Vertical control")."""

from __future__ import annotations

import itertools

from onboard.sim import Simulation
from shared.checker import Event
from shared.frame import Frame
from shared.ids import Cmd, SetpointFlag, VerticalMode
from shared.messages import Setpoint, to_frame
from shared.quaternion import tilt_deg

ARM = int(SetpointFlag.ARM)
HOLD = int(SetpointFlag.HOLD)


def height(h: float, ax: float = 0.0) -> Setpoint:
    return Setpoint(1.0, ax, 0.0, 0.0, ARM, VerticalMode.HEIGHT, h)


def climb(v: float) -> Setpoint:
    return Setpoint(1.0, 0.0, 0.0, 0.0, ARM, VerticalMode.CLIMB, v)


def armed(seed: int = 1) -> Simulation:
    sim = Simulation(seed=seed)
    sim.step_until(1.0)
    sim.send_setpoint(0.0, flags=ARM)
    assert sim.fc.armed
    return sim


def test_a_vertical_setpoint_never_arms() -> None:
    sim = Simulation(seed=1)
    sim.step_until(1.2)
    for sp in (climb(0.0), height(0.0), Setpoint(0.0, flags=ARM | HOLD)):
        sim.deliver(sp)
        assert not sim.fc.armed
    codes = [e[2] for e in sim.fc.checker.entries]
    assert Event.ARM_REFUSED in codes and Event.ARMED not in codes
    for _ in sim.run(1.0, lambda t: height(3.0), every=50):
        assert sim.fc.motors == (0.0, 0.0, 0.0, 0.0)
    assert sim.world.on_ground


def test_bad_setpoint_v_frames_are_counted_and_dropped() -> None:
    sim = armed()
    good = to_frame(height(2.0))
    bad = Frame(good.cmd, 0, 0, good.args[:17] + b"\x02" + bytes.fromhex("0000c0ff"))  # NaN
    assert sim.handle_frame(bad) is None
    assert sim.fc.counters["bad_setpoints"] == 1 and sim.fc.vmode == 0
    assert good.cmd == Cmd.SETPOINT_V and sim.handle_frame(good) is None
    assert sim.fc.vmode == VerticalMode.HEIGHT and sim.fc.vtarget == 2.0


def test_height_setpoint_spins_up_lifts_off_and_holds_its_height() -> None:
    sim = armed()
    v = sim.fc.att.vertical
    powers = []
    for _ in sim.run(0.4, lambda t: height(2.0), every=1):
        powers.append(sim.fc.power)
    assert sim.world.on_ground, "no leap off the ground: it spins up first"
    assert max(powers) <= 0.5 * 0.4 + 0.01  # spinup_rate 0.5/s
    assert all(b >= a for a, b in itertools.pairwise(powers))
    top = 0.0
    for _ in sim.run(8.0, lambda t: height(2.0), every=10):
        top = max(top, v.height)
    assert 1.8 < v.height < 2.2 and top < 2.0 * 1.15, (v.height, top)
    assert 1.5 < sim.world.pos[2] < 2.6  # the truth: the estimate's drift is small yet
    for _ in sim.run(10.0, lambda t: height(2.0), every=50):
        assert abs(v.height - 2.0) < 0.2


def test_climb_rate_is_tracked_and_a_descent_stops_on_the_ground() -> None:
    sim = armed()
    v = sim.fc.att.vertical
    for _ in sim.run(6.0, lambda t: height(3.0), every=1000):
        pass
    for _rec in sim.run(3.0, lambda t: climb(1.0), every=50):
        pass
    assert abs(v.vz - 1.0) < 0.15 and abs(sim.world.vel[2] - 1.0) < 0.3
    for _ in sim.run(14.0, lambda t: climb(-0.5), every=50):
        pass
    w = sim.world
    assert w.on_ground and w.touchdown_peak < 1.0
    assert sim.fc.armed, "a climb row does not disarm: the pilot (or a land row) does"
    assert sim.fc.power < 0.06  # idle on the ground, not pushing to descend further


def test_climb_down_on_the_ground_keeps_the_motors_idle() -> None:
    sim = armed()
    for _ in sim.run(2.0, lambda t: climb(-0.5), every=50):
        assert sim.fc.power == 0.0
    assert sim.world.on_ground


def test_hold_levels_and_stops_a_climb_in_the_air() -> None:
    sim = armed()
    v = sim.fc.att.vertical
    for _ in sim.run(2.5, lambda t: Setpoint(0.53, 5.0, 0.0, 0.0, ARM), every=1000):
        pass
    assert v.airborne and v.vz > 0.3
    hold = Setpoint(0.53, 0.0, 0.0, 0.0, ARM | HOLD)  # the relay's link hold: last power
    for _ in sim.run(3.0, lambda t: hold, every=1000):
        pass
    assert abs(v.vz) < 0.2 and abs(sim.world.vel[2]) < 0.3
    assert tilt_deg(sim.world.q) < 2.0
    assert 0.45 < sim.fc.power < 0.52, "the vertical loop, not the setpoint's 53 %"


def test_hold_on_the_ground_keeps_the_last_power() -> None:
    sim = armed()
    for _ in sim.run(1.0, lambda t: Setpoint(0.3, 0.0, 0.0, 0.0, ARM), every=1000):
        pass
    hold = Setpoint(0.3, 0.0, 0.0, 0.0, ARM | HOLD)  # the relay's: the last power
    for _ in sim.run(1.0, lambda t: hold, every=1000):
        pass
    assert sim.world.on_ground and sim.fc.power == 0.3


def test_attitude_tracking_unchanged_while_the_height_loop_runs() -> None:
    sim = armed()
    for _ in sim.run(6.0, lambda t: height(2.0), every=1000):
        pass
    for _ in sim.run(1.5, lambda t: height(2.0, 5.0), every=1000):
        pass
    ax = sim.fc.att.angles[0]
    assert 4.0 < ax < 6.0, ax
    assert abs(sim.fc.att.vertical.height - 2.0) < 0.3


def test_hold_on_the_ground_after_a_vertical_setpoint_never_spins_up() -> None:
    """The relay's HOLD carries the last setpoint's power: after a SETPOINT_V that is the
    loop's ceiling (1.0), not a collective: on the ground the controller keeps idling."""
    sim = armed()
    for _ in sim.run(1.0, lambda t: climb(-0.5), every=1000):
        pass
    hold = Setpoint(1.0, 0.0, 0.0, 0.0, ARM | HOLD)
    for _ in sim.run(2.0, lambda t: hold, every=50):
        assert sim.fc.power == 0.0
    assert sim.world.on_ground
    sim = armed()
    for _ in sim.run(0.5, lambda t: height(2.0), every=1000):  # spinning up, still down
        pass
    spin = sim.fc.power
    assert 0.1 < spin < 0.3 and sim.world.on_ground
    for _ in sim.run(2.0, lambda t: hold, every=50):
        assert sim.fc.power <= spin
    assert sim.world.on_ground
