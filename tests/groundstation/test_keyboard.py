"""The keyboard pilot (``joystick --keyboard``): recorded key events, then a real terminal.

The in-process tests feed recorded key bytes through the decoder into the same
StickPilot the gamepad path uses; the end-to-end ones run the real ``groundstation
joystick --keyboard --sim`` (quad-sim and a real relay) with its stdin on a real pty.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from groundstation.joystick import Action, StickPilot
from groundstation.joystick_flight import JoystickPilot
from groundstation.keyboard import (
    HOLD_S,
    KEYBOARD_MAPPING,
    POWER_STEPS,
    KeyboardDevice,
    KeyDecoder,
)

from .helpers import GS, keyboard_gs, until_stderr

STEP_POWER = KEYBOARD_MAPPING.limits.power_max / POWER_STEPS


def _keys(dev: KeyboardDevice, data: bytes, now: float = 0.0) -> list[Action]:
    dec = KeyDecoder()
    return [dev.key(k, now).action for k in dec.feed(data)]


def test_decoder_handles_arrows_split_sequences_and_junk() -> None:
    dec = KeyDecoder()
    assert list(dec.feed(b"w\x1b[")) == ["power_up"]  # the arrow's rest is still coming
    assert list(dec.feed(b"A\x1b[Bz?")) == ["power_up", "power_down"]
    assert list(dec.feed(b" t\x1bOA")) == ["kill", "arm", "power_up"]
    assert list(dec.feed("é€".encode())) == []


def test_arm_only_at_zero_power_and_kill_always_works() -> None:
    sticks = StickPilot(KEYBOARD_MAPPING)
    dev = KeyboardDevice(sticks)
    assert dev.plug().action == Action.DEVICE_ADDED
    assert _keys(dev, b"w") == [Action.NONE]
    assert _keys(dev, b"t") == [Action.ARM_REFUSED]  # power is not at zero
    assert _keys(dev, b"xt") == [Action.NONE, Action.ARMED]
    assert sticks.armed
    _keys(dev, b"w" * 20)
    assert abs(sticks.target_power() - 20 * STEP_POWER) < 1e-9
    assert _keys(dev, b"g") == [Action.DISARM_REFUSED]  # disarm needs the power down
    assert sticks.armed
    assert _keys(dev, b" ") == [Action.KILL]  # kill: whatever the power
    assert not sticks.armed and sticks.power == 0.0 and sticks.target_power() == 0.0
    # kill with arrows and junk around it still kills
    _keys(dev, b"t")
    assert sticks.armed
    assert Action.KILL in _keys(dev, b"\x1b[A\x1b[Azz \x1b[A")
    assert not sticks.armed


def test_power_is_clamped_and_tilt_returns_to_centre() -> None:
    sticks = StickPilot(KEYBOARD_MAPPING)
    dev = KeyboardDevice(sticks)
    dev.plug()
    _keys(dev, b"w" * (POWER_STEPS + 10))
    assert abs(sticks.target_power() - KEYBOARD_MAPPING.limits.power_max) < 1e-9
    _keys(dev, b"s" * (POWER_STEPS + 10))
    assert sticks.target_power() == 0.0
    _keys(dev, b"i", now=10.0)
    s = sticks.sticks(10.0)
    assert s.angle_y > 0 and s.angle_x == 0
    dev.tick(10.0 + HOLD_S / 2)
    assert sticks.sticks(10.0 + HOLD_S / 2).angle_y > 0  # still held (the key repeats)
    dev.tick(10.0 + HOLD_S)
    assert sticks.sticks(10.0 + HOLD_S).angle_y == 0.0  # back to centre
    assert sticks.centred()


def test_terminal_gone_while_armed_is_an_abort() -> None:
    sticks = StickPilot(KEYBOARD_MAPPING)
    dev = KeyboardDevice(sticks)
    dev.plug()
    _keys(dev, b"t")
    assert dev.unplug().action == Action.ABORT


# ---------------------------------------------------------------------- real terminal


async def test_keyboard_flight_arms_flies_and_kills(tmp_path: Path) -> None:
    async with keyboard_gs(tmp_path) as (proc, master):
        before = await until_stderr(proc, "not armed")  # truthfully: not "flying"
        assert "SPACE = KILL" in before and "joystick: keyboard (mapping: keyboard)" in before
        os.write(master, b"t")
        await until_stderr(proc, "controller armed")
        await until_stderr(proc, "  on the ground  ")  # armed at zero power: not "flying"
        os.write(master, b"w" * 24 + b"i")  # 60 % power: above the simulated hover
        await asyncio.sleep(3.0)  # the stimulus: 3 s of flight on the keyboard
        os.write(master, b" ")
        flown = await until_stderr(proc, "KILL: disarmed")
        assert "  airborne  " in flown, flown  # the controller's land detector said so
        await until_stderr(proc, "not armed")
        proc.send_signal(signal.SIGINT)
        out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 0, err.decode()
    assert out.decode().startswith("flight report: completed (exit 0): took off")
    (log,) = (tmp_path / "logs").glob("*-joystick.jsonl")
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    (kill,) = [r for r in recs if r.get("name") == "kill"]
    after = [r for r in recs if r["type"] == "setpoint" and r["t"] > kill["t"]]
    assert after and all(r["flags"] == 0 for r in after), "nothing armed after the kill"
    powered = [r for r in recs if r["type"] == "setpoint" and r["power"] > 0.5]
    assert powered and all(r["source"] == "joystick" for r in powered)


async def test_a_keyboard_session_that_never_armed_reports_one_line(tmp_path: Path) -> None:
    async with keyboard_gs(tmp_path) as (proc, _):
        await until_stderr(proc, "not armed")
        proc.send_signal(signal.SIGINT)
        out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 0, err.decode()
    (line,) = out.decode().splitlines()
    assert line.startswith("flight report: ") and line.endswith("never armed (completed)")


def test_the_progress_word_is_the_truth_for_any_joystick_device() -> None:
    sticks = StickPilot(KEYBOARD_MAPPING)
    pilot = JoystickPilot(sticks)
    session: Any = SimpleNamespace(controller_armed=False, airborne=None)
    assert pilot.status_word(session) == "waiting for a device"  # was "flying"
    dev = KeyboardDevice(sticks)
    dev.plug()
    assert pilot.status_word(session) == "not armed"
    _keys(dev, b"t")
    assert pilot.status_word(session) == "arming"
    session.controller_armed = True
    assert pilot.status_word(session) == "armed"  # no land detector reported (Betaflight)
    session.airborne = False
    assert pilot.status_word(session) == "on the ground"
    session.airborne = True
    assert pilot.status_word(session) == "airborne"
    _keys(dev, b" ")
    assert pilot.status_word(session) == "not armed"


async def test_end_of_input_while_disarmed_ends_the_session(tmp_path: Path) -> None:
    proc = await asyncio.create_subprocess_exec(
        GS,
        "joystick",
        "--keyboard",
        "--sim",
        "--log",
        str(tmp_path / "logs"),
        stdin=asyncio.subprocess.PIPE,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env=dict(os.environ, TMPDIR=str(tmp_path)),
    )
    out, err = await asyncio.wait_for(proc.communicate(b""), 60)  # no keys at all: not a hang
    assert proc.returncode == 0, err.decode()
    assert "keyboard: end of input; ending the session" in err.decode()
    (line,) = out.decode().splitlines()
    assert line.endswith("never armed (completed)")


async def test_keyboard_refuses_a_stdin_it_cannot_read(tmp_path: Path) -> None:
    proc = await asyncio.create_subprocess_exec(
        GS,
        "joystick",
        "--keyboard",
        "--sim",
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 2 and out == b""
    assert err.decode() == (
        "groundstation: --keyboard reads keys from a terminal (or a pipe): stdin is neither\n"
    )
