"""Joystick: pure stick logic, mapping files, and the real pygame path on SDL's virtual joystick.

The virtual joystick is attached with ctypes on the SDL2 library bundled in the pygame
wheel (the very library pygame runs on), headless (SDL_VIDEODRIVER=dummy). Its events go
through pygame's event queue into the ground station's input layer, and the setpoints
come out on real UDP to a loopback peer that records them.
"""

from __future__ import annotations

import asyncio
import ctypes
import glob
import itertools
import json
import os
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.client import LinkClient
from groundstation.flight import FlightSession, abort_power
from groundstation.flightlog import FlightLog
from groundstation.joystick import (
    Action,
    MappingError,
    StickPilot,
    load_mapping,
    mapping_from_dict,
    power_of,
    shape,
    shipped_mappings,
    slew,
)
from groundstation.joystick_flight import JoystickInput, JoystickPilot, init_pygame, run_with_input
from shared.envelope import generate_key
from shared.ids import RelayState, SetpointFlag
from shared.models import HostPort

from .fakepeer import FakePeer, start_peer
from .helpers import run_gs

ARM = int(SetpointFlag.ARM)

# SDL's virtual game controller numbers its axes LEFTX, LEFTY, RIGHTX, RIGHTY, TRIGGERLEFT,
# TRIGGERRIGHT (triggers rest at -1); buttons A, B, X, Y, ...
TEST_MAPPING = """
name = "SDL virtual pad (test)"
match = ["virtual"]
[axes.angle_x]
id = 2
deadzone = 0.1
expo = 0.5
[axes.angle_y]
id = 3
invert = true
deadzone = 0.1
[axes.yaw]
id = 0
deadzone = 0.1
[axes.power]
id = 5
range = "full"
deadzone = 0.03
[buttons]
arm = 0
disarm = 1
kill = 3
[limits]
max_tilt_deg = 20
max_yaw_rate_dps = 90
power_max = 0.8
power_rise_per_s = 1.0
power_fall_per_s = 2.0
"""


# ---------------------------------------------------------------------- pure logic


def test_shape_deadzone_and_expo() -> None:
    assert shape(0.05, 0.1, 0.0) == 0.0
    assert shape(-0.1, 0.1, 0.5) == 0.0
    assert shape(1.0, 0.1, 0.5) == pytest.approx(1.0)
    assert shape(-1.0, 0.1, 0.0) == pytest.approx(-1.0)
    assert shape(0.55, 0.1, 0.0) == pytest.approx(0.5)
    assert shape(0.55, 0.1, 1.0) == pytest.approx(0.125)
    assert shape(2.0, 0.1, 0.0) == 1.0 and shape(float("nan"), 0.1, 0.0) == 0.0


def test_power_and_slew() -> None:
    m = mapping_from_dict(__import__("tomllib").loads(TEST_MAPPING), "t", None)
    pm = m.axes.power
    assert power_of(-1.0, pm) == 0.0 and power_of(1.0, pm) == pytest.approx(1.0)
    assert power_of(0.0, pm) == pytest.approx((0.5 - 0.03) / 0.97)
    half = pm.model_copy(update={"range": "half"})
    assert power_of(0.0, half) == 0.0 and power_of(-1.0, half) == 0.0
    assert slew(0.0, 1.0, 0.1, 0.5, 1.0) == pytest.approx(0.05)
    assert slew(0.5, 0.0, 0.1, 0.5, 1.0) == pytest.approx(0.4)


def test_arming_rules_and_heading() -> None:
    m = mapping_from_dict(__import__("tomllib").loads(TEST_MAPPING), "t", None)
    p = StickPilot(m)
    assert p.try_arm().action == Action.ARM_REFUSED  # no device
    p.added(7, "pad", {0: 0.0, 2: 0.0, 3: 0.0})
    assert "power axis" in p.button(7, 0).detail
    p.axis(7, 5, 0.0)  # trigger half way: 50 %
    assert p.button(7, 0).detail == "power is not at zero"
    p.axis(7, 5, -1.0)
    p.axis(7, 3, 0.6)
    assert p.button(7, 0).detail == "sticks are not centred"
    p.axis(7, 3, 0.05)  # inside the deadzone counts as centred
    assert p.button(7, 0).action == Action.ARMED and p.armed
    p.axis(7, 0, 1.0)  # full yaw right: 90 deg/s integrated into the heading
    p.sticks(0.0)
    for k in range(1, 11):
        s = p.sticks(k * 0.1)
    assert s.angle_z == pytest.approx(90.0) and s.yaw_rate == pytest.approx(90.0)
    p.axis(7, 0, 0.0)
    p.axis(7, 5, 1.0)
    assert p.button(7, 1).action == Action.DISARM_REFUSED  # power up: disarm refused
    assert p.button(7, 3).action == Action.KILL and not p.armed
    assert p.sticks(1.2).power == 0.0
    assert p.button(99, 0).action == Action.NONE  # another device's buttons do nothing
    p.axis(7, 5, -1.0)
    p.button(7, 0)
    assert p.armed
    oc = p.removed(7)
    assert oc.action == Action.ABORT and p.lost
    assert p.added(8, "new pad", {}).action == Action.DEVICE_IGNORED  # never resumes
    assert p.try_arm().action == Action.ARM_REFUSED


def test_shipped_mappings_load() -> None:
    ship = shipped_mappings()
    assert {"xbox", "playstation"} <= set(ship)
    for path in ship.values():
        m = load_mapping(path, max_tilt=15)
        assert m.limits.max_tilt_deg <= 15


def test_mapping_errors(tmp_path: Path) -> None:
    bad = tmp_path / "m.toml"
    bad.write_text(TEST_MAPPING.replace("deadzone = 0.1\nexpo = 0.5", "deadzone = 0.9"))
    with pytest.raises(MappingError, match=r"m.toml: axes.angle_x.deadzone: "):
        load_mapping(bad)
    bad.write_text(TEST_MAPPING.replace("kill = 3", "kill = 0"))
    with pytest.raises(MappingError, match="must be different"):
        load_mapping(bad)
    bad.write_text("name = [")
    with pytest.raises(MappingError, match=r"m\.toml: "):
        load_mapping(bad)
    bad.write_text(TEST_MAPPING.replace("[axes.yaw]\nid = 0\n", "[axes.yaw]\nid = 0\nspeed = 1\n"))
    with pytest.raises(MappingError, match=r"axes\.yaw\.speed"):
        load_mapping(bad)


async def test_cli_mapping_error_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "m.toml"
    bad.write_text("name = 3\n")
    r = await run_gs("joystick", "--sim", "--mapping", str(bad))
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1 and "m.toml" in r.err


async def test_list_devices_without_devices() -> None:
    r = await run_gs("joystick", "--list-devices", "--list-duration", "0.3")
    assert r.rc == 0 and "(no devices)" in r.out


# ---------------------------------------------------------------------- SDL virtual joystick


class VirtualPad:
    """SDL_JoystickAttachVirtual & co. through ctypes on pygame's own SDL2."""

    def __init__(self, pg: object) -> None:
        base = os.path.dirname(os.path.abspath(pg.__file__))  # type: ignore[attr-defined]
        cands = glob.glob(os.path.join(base, "..", "pygame.libs", "libSDL2-2*.so*")) + glob.glob(
            os.path.join(base, "libSDL2*.so*")
        )
        if not cands:
            pytest.skip("this pygame wheel bundles no SDL2 library")
        sdl = ctypes.CDLL(cands[0])
        sdl.SDL_JoystickAttachVirtual.argtypes = [ctypes.c_int] * 4
        sdl.SDL_JoystickOpen.restype = ctypes.c_void_p
        sdl.SDL_JoystickSetVirtualAxis.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int16]
        sdl.SDL_JoystickSetVirtualButton.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_uint8]
        sdl.SDL_JoystickClose.argtypes = [ctypes.c_void_p]
        sdl.SDL_GetError.restype = ctypes.c_char_p
        self.sdl = sdl
        self.index: int | None = None
        self.handle: int | None = None

    def attach(self) -> None:
        idx = self.sdl.SDL_JoystickAttachVirtual(1, 6, 12, 0)  # type 1 = game controller
        assert idx >= 0, self.sdl.SDL_GetError()
        self.index = idx
        self.handle = self.sdl.SDL_JoystickOpen(idx)
        assert self.handle

    def axis(self, axis: int, value: float) -> None:
        v = max(-32768, min(32767, round(value * 32767)))
        assert self.sdl.SDL_JoystickSetVirtualAxis(self.handle, axis, v) == 0

    def button(self, button: int, down: bool) -> None:
        assert self.sdl.SDL_JoystickSetVirtualButton(self.handle, button, int(down)) == 0

    def detach(self) -> None:
        assert self.index is not None
        assert self.sdl.SDL_JoystickDetachVirtual(self.index) == 0
        self.sdl.SDL_JoystickClose(self.handle)
        self.index = self.handle = None


@pytest.fixture
def pg() -> Iterator[object]:
    os.environ["SDL_VIDEODRIVER"] = "dummy"
    mod = init_pygame()
    yield mod
    mod.quit()


@pytest.fixture
async def flying(
    pg: object, tmp_path: Path
) -> AsyncIterator[tuple[FakePeer, StickPilot, JoystickInput, FlightSession, VirtualPad]]:
    key = generate_key()
    peer, beat = await start_peer(key)
    client = LinkClient(HostPort(host="127.0.0.1", port=peer.port), key)
    await client.open()
    status = await client.check_link(2.0)
    mpath = tmp_path / "pad.toml"
    mpath.write_text(TEST_MAPPING)
    sticks = StickPilot(load_mapping(mpath))
    flog = FlightLog(tmp_path / "logs", "joystick")
    session = FlightSession(
        client,
        JoystickPilot(sticks),
        flog,
        failsafe_power=0.3,
        failsafe_duration=1.0,
        baseline=status,
    )
    inp = JoystickInput(pg, sticks, session, fixed_mapping=True)  # type: ignore[arg-type]
    pad = VirtualPad(pg)
    yield peer, sticks, inp, session, pad
    if pad.index is not None:
        pad.detach()
    flog.close()
    client.close()
    beat.cancel()
    assert peer.transport is not None
    peer.transport.close()


async def _next_setpoints(peer: FakePeer, n: int) -> None:
    want = len(peer.setpoints) + n
    async with asyncio.timeout(10):
        while len(peer.setpoints) < want:
            peer.got_setpoint.clear()
            await peer.got_setpoint.wait()


async def test_virtual_joystick_flight(
    flying: tuple[FakePeer, StickPilot, JoystickInput, FlightSession, VirtualPad],
) -> None:
    peer, sticks, inp, session, pad = flying
    task = asyncio.create_task(run_with_input(session, inp))

    async def press(button: int) -> None:
        pad.button(button, True)
        n = inp.polls
        await inp.wait_for(lambda: inp.polls > n + 1)
        pad.button(button, False)
        n = inp.polls
        await inp.wait_for(lambda: inp.polls > n + 1)

    async def settle() -> None:
        n = inp.polls
        await inp.wait_for(lambda: inp.polls > n + 1)

    pad.attach()
    await inp.wait_for(lambda: sticks.device is not None)  # JOYDEVICEADDED arrived
    assert sticks.raw.get(5) == pytest.approx(-1.0, abs=1e-3)  # trigger at rest

    # arming refused: stick off centre (axis event), then power not at zero
    pad.axis(2, 0.6)
    await inp.wait_for(lambda: sticks.raw.get(2, 0.0) > 0.5)
    await press(0)
    assert not sticks.armed and inp.outcomes[-1].detail == "sticks are not centred"
    pad.axis(2, 0.0)
    pad.axis(5, 0.0)  # trigger half way = 50 % power
    await settle()
    await press(0)
    assert not sticks.armed and inp.outcomes[-1].detail == "power is not at zero"
    await _next_setpoints(peer, 2)
    assert all(sp.flags == 0 and sp.power == 0 for _, sp in peer.setpoints)  # never armed yet

    pad.axis(5, -1.0)
    pad.axis(2, 0.05)  # inside the deadzone: still centred
    await settle()
    await press(0)
    assert sticks.armed
    await _next_setpoints(peer, 2)
    sp = peer.setpoints[-1][1]
    assert sp.flags == ARM and sp.power == 0 and sp.angle_x == 0.0

    # expo and deadzone on angle_x: 0.55 raw -> (0.5 rescaled) -> 0.5*0.5 + 0.5*0.125
    pad.axis(2, 0.55)
    await settle()
    await _next_setpoints(peer, 2)
    want = (0.5 * 0.5 + 0.5 * 0.125) * 20
    assert peer.setpoints[-1][1].angle_x == pytest.approx(want, abs=0.05)
    pad.axis(3, -1.0)  # stick forward, inverted: +max tilt
    await settle()
    await _next_setpoints(peer, 2)
    assert peer.setpoints[-1][1].angle_y == pytest.approx(20.0, abs=0.01)
    pad.axis(2, 0.0)
    pad.axis(3, 0.0)

    # power slew: full trigger, rises at most 1.0/s (0.1 per 10 Hz tick)
    n0 = len(peer.setpoints)
    pad.axis(5, 1.0)
    await settle()
    await _next_setpoints(peer, 6)
    powers = [sp.power for _, sp in peer.setpoints[n0:]]
    steps = [b - a for a, b in itertools.pairwise(powers)]
    assert max(powers) > 0.2 and max(steps) <= 0.1 + 0.03

    # the relay reports FAILSAFE, then hands control back: the pilot keeps the sticks
    peer.state, peer.failsafe_count = RelayState.FAILSAFE, 1
    peer.status()
    await _next_setpoints(peer, 2)
    peer.state = RelayState.LINKED
    peer.status()
    await _next_setpoints(peer, 2)
    assert sticks.armed and session.phase.value == "flying"
    assert peer.setpoints[-1][1].flags == ARM and peer.setpoints[-1][1].power > 0.2

    # kill: disarms at once (one setpoint out of schedule), then stays disarmed
    n0 = len(peer.setpoints)
    await press(3)
    assert not sticks.armed
    await _next_setpoints(peer, 2)
    assert all(sp.flags == 0 and sp.power == 0 for _, sp in peer.setpoints[n0:])

    # hot-plug: a second pad is noticed (logged) but not used; unplugging it changes nothing
    pad2 = VirtualPad(inp.pg)
    pad2.attach()
    await inp.wait_for(lambda: inp.outcomes[-1].action == Action.DEVICE_IGNORED)
    assert "already flying with" in inp.outcomes[-1].detail
    pad2.detach()
    n = len(inp.outcomes)
    await settle()
    await settle()
    assert sticks.device is not None and session.phase.value == "flying"
    assert all(o.action == Action.NONE for o in inp.outcomes[n:])

    # arm again (power to zero first), climb, then unplug: abort, not the recentred values
    pad.axis(5, -1.0)
    await settle()
    await press(0)
    assert sticks.armed
    pad.axis(5, -0.2)  # 40 % of travel
    await settle()
    async with asyncio.timeout(10):
        while sticks.power < 0.3:
            await _next_setpoints(peer, 1)
    before = peer.setpoints[-1][1]
    n0 = len(peer.setpoints)
    pad.detach()
    code = await asyncio.wait_for(task, 15)
    assert code == 1
    after = [sp for _, sp in peer.setpoints[n0:]]
    abort = [sp for sp in after if sp.flags == ARM | int(SetpointFlag.FAILSAFE)]
    assert 5 <= len(abort) <= 13  # ~1 s (the failsafe duration backstop) at 10 Hz
    assert all(sp.angle_x == 0 and sp.angle_y == 0 for sp in abort)
    # trigger recentred: never above the last power, except the abort's raise to just
    # above the hover power the controller reports (abort_power: a ceiling under hover
    # would be a fall)
    ceiling = abort_power(before.power, peer.fc.att.vertical.hover)
    assert all(sp.power <= before.power + 1e-6 for sp in after if not sp.failsafe)
    assert all(sp.power <= ceiling + 1e-6 for sp in abort)
    assert after[-1].flags == 0 and after[-1].power == 0
    session.end_record()
    session.flog.close()
    recs = [json.loads(x) for x in session.flog.path.read_text().splitlines()]
    names = [r["name"] for r in recs if r["type"] == "event"]
    for n in (
        "device_added",
        "armed",
        "failsafe",
        "control_back",
        "kill",
        "device_removed",
        "abort",
        "disarmed",
    ):
        assert n in names
    assert any(r["type"] == "sticks" for r in recs)
    assert any("arm refused" in r.get("message", "") for r in recs if r["type"] == "error")


async def test_virtual_joystick_against_real_relay_and_quad_sim(pg: object, tmp_path: Path) -> None:
    """The same pygame path, flying the real simulator through a real relay."""
    from groundstation.simstack import SimStack
    from shared.envelope import read_key_file

    truth_copy = tmp_path / "truth.jsonl"
    async with SimStack() as stack:
        assert stack.relay is not None and stack.key_path is not None
        stack.keep_truth_log(truth_copy)
        client = LinkClient(stack.relay, read_key_file(stack.key_path))
        await client.open()
        try:
            status = await client.check_link(5.0)
            mpath = tmp_path / "pad.toml"
            mpath.write_text(TEST_MAPPING)
            sticks = StickPilot(load_mapping(mpath))
            flog = FlightLog(tmp_path / "logs", "joystick")
            session = FlightSession(client, JoystickPilot(sticks), flog, baseline=status)
            inp = JoystickInput(pg, sticks, session, fixed_mapping=True)  # type: ignore[arg-type]
            pad = VirtualPad(pg)
            task = asyncio.create_task(run_with_input(session, inp))
            pad.attach()
            try:
                await inp.wait_for(lambda: sticks.device is not None)
                pad.button(0, True)
                await inp.wait_for(lambda: sticks.armed)
                pad.button(0, False)
                pad.axis(5, 0.0)  # half trigger: ~40 % power after the slew
                await inp.wait_for(lambda: sticks.power > 0.3)
                n = inp.polls
                await inp.wait_for(lambda: inp.polls > n + 50)  # fly ~0.5 s
                pad.button(3, True)  # kill
                await inp.wait_for(lambda: not sticks.armed)
                pad.button(3, False)
                n = inp.polls
                await inp.wait_for(lambda: inp.polls > n + 30)
                session.interrupt("test over")  # disarmed: a plain end
                assert await asyncio.wait_for(task, 10) == 0
            finally:
                pad.detach()
            flog.close()
        finally:
            client.close()
    truth = [json.loads(x) for x in truth_copy.read_text().splitlines() if x.strip()]
    armed = [r["armed"] for r in truth]
    assert True in armed, "the simulated controller armed from the pad"
    first = armed.index(True)
    assert False in armed[first:], "and the kill disarmed it"
    assert max(r["setpoint"][0] for r in truth) > 0.3


def test_power_held_at_zero_right_after_arming() -> None:
    """The controller arms only below 5 %: the first ARM setpoints must be at zero power."""
    m = mapping_from_dict(__import__("tomllib").loads(TEST_MAPPING), "t", None)
    p = StickPilot(m)
    p.added(1, "pad", {0: 0.0, 2: 0.0, 3: 0.0, 5: -1.0})
    assert p.button(1, 0).action == Action.ARMED
    p.axis(1, 5, 1.0)  # full power straight away
    sps = [p.setpoint(p.sticks(k * 0.1)) for k in range(10)]
    assert all(sp.power == 0.0 and sp.flags == ARM for sp in sps[:5])
    assert 0.0 < sps[6].power <= 0.2 + 1e-9


async def test_list_devices_shows_the_virtual_pad_live(
    pg: object, capsys: pytest.CaptureFixture[str]
) -> None:
    from groundstation.joystick_flight import list_devices

    pad = VirtualPad(pg)
    task = asyncio.create_task(list_devices(1.0))
    pad.attach()
    pad.axis(2, 0.5)
    pad.button(4, True)
    assert await asyncio.wait_for(task, 10) == 0
    pad.index = pad.handle = None  # pygame.quit() shut SDL's joysticks down with it
    out = capsys.readouterr().out
    assert "Virtual" in out and "2:+0.50" in out and "buttons 000010000000" in out


@settings(max_examples=200, deadline=None)
@given(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(0.0, 0.5),
    st.floats(0.0, 1.0),
)
def test_shape_is_bounded_and_odd(x: float, dz: float, expo: float) -> None:
    y = shape(x, dz, expo)
    assert -1.0 <= y <= 1.0
    if x == x and abs(x) != float("inf"):
        assert shape(-x, dz, expo) == -y


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["name", "match", "axes", "buttons", "limits", "x"]),
        st.one_of(
            st.integers(),
            st.text(max_size=5),
            st.dictionaries(st.text(max_size=8), st.integers(-2, 200), max_size=4),
        ),
    )
)
def test_mapping_validation_never_raises_anything_else(data: dict[str, object]) -> None:
    try:
        mapping_from_dict(data, "fuzz.toml", 30.0)
    except MappingError as exc:
        assert str(exc).startswith("fuzz.toml: ") and "\n" not in str(exc)


MAPPING_REFUSALS = [
    (
        "[axes.angle_y]\nid = 3\n",
        "[axes.angle_y]\nid = 5\n",
        r"axes\.power\.id: axis 5 is already axes\.angle_y\.id",
    ),
    (
        "[axes.yaw]\nid = 0\n",
        "[axes.yaw]\nid = 2\n",
        r"axes\.yaw\.id: axis 2 is already axes\.angle_x\.id",
    ),
    (
        "power_fall_per_s = 2.0",
        "power_fall_per_s = 0.01",
        r"limits\.power_fall_per_s: 0\.01 /s outside",
    ),
    (
        "power_fall_per_s = 2.0",
        "power_fall_per_s = 0.8",
        r"limits\.power_fall_per_s: 0\.8 /s is slower",
    ),
    (
        "power_rise_per_s = 1.0",
        "power_rise_per_s = 1000",
        r"limits\.power_rise_per_s: 1000 /s outside",
    ),
    ("disarm = 1", "disarm = 3", "buttons: arm, disarm and kill must be different"),
    ("disarm = 1\n", "", r"buttons\.disarm: Field required"),
]


@pytest.mark.parametrize(("old", "new", "match"), MAPPING_REFUSALS)
async def test_unsafe_mappings_are_refused_one_line_exit_2(
    tmp_path: Path, old: str, new: str, match: str
) -> None:
    assert old in TEST_MAPPING
    bad = tmp_path / "m.toml"
    bad.write_text(TEST_MAPPING.replace(old, new), encoding="utf-8")
    with pytest.raises(MappingError, match=r"m\.toml: " + match):
        load_mapping(bad)
    r = await run_gs("joystick", "--sim", "--mapping", str(bad))  # the real program
    assert r.rc == 2, r.err
    assert len(r.err.strip().splitlines()) == 1 and "Traceback" not in r.err, r.err
    assert str(bad) in r.err


def test_a_device_without_the_kill_button_is_not_flown(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    path.write_text(TEST_MAPPING, encoding="utf-8")
    pilot = StickPilot(load_mapping(path))
    axes = dict.fromkeys(range(6), 0.0)
    oc = pilot.added(7, "tiny pad", axes, buttons=3)  # buttons 0..2: no kill (3)
    assert oc.action == Action.DEVICE_IGNORED and "button 3 for kill" in oc.detail
    assert pilot.device is None and pilot.try_arm().action == Action.ARM_REFUSED
    oc = pilot.added(8, "pad without a trigger", dict.fromkeys(range(5), 0.0), buttons=12)
    assert oc.action == Action.DEVICE_IGNORED and "axis 5 for power" in oc.detail
    assert pilot.added(9, "full pad", axes, buttons=12).action == Action.DEVICE_ADDED
