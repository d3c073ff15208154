"""Fly without a gamepad: ``groundstation joystick --keyboard``, a keyboard pilot in the terminal.

The keyboard is one more joystick device for :class:`~groundstation.joystick.StickPilot`
(a virtual device with four axes and three buttons, :data:`KEYBOARD_MAPPING`), so every
rule of the gamepad path holds unchanged: arming only at zero power with the sticks
centred, power held at 0 until the controller confirms, the power slew limits, disarm
refused above zero power, **kill always works**, losing the device while armed starts
the abort procedure.

Keys (a terminal sends no key-up, so tilt and yaw hold while the key repeats and return
to centre :data:`HOLD_S` after the last repeat; power is a throttle that stays put)::

    w / Up     power up one step (1/32 of the travel)     s / Down   power down one step
    x          power to zero (still armed)
    i / k      tilt forward / back (angle_y +/-)          j / l      tilt left / right (angle_x -/+)
    a / d      yaw left / right                           c          centre tilt and yaw now
    t          arm (power at zero, centred)               g          disarm (power at zero)
    SPACE      KILL: disarm at once, whatever the power
    Ctrl-C     abort: level and descend, then disarm (twice: disarm at once)

stdin is read with the event loop's reader (no thread); a terminal is put in cbreak
mode (no echo, no line buffering, Ctrl-C still a signal) and restored on every exit.
End of input (the terminal closed) is the device vanishing: the abort procedure while
armed. Nothing here uses curses.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import stat
import sys
import termios
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from groundstation.flight import FlightSession
from groundstation.joystick import Action, Mapping, Outcome, StickPilot, mapping_from_dict
from groundstation.options import Options
from groundstation.progress import say
from groundstation.session import fly_session
from shared.schedule import Periodic

KEYBOARD_INSTANCE = -1
"""The keyboard's device instance (SDL's are >= 0)."""
KEYBOARD_NAME = "keyboard"
POWER_STEPS = 32
"""Presses from zero to full power travel (power_max)."""
TILT_STEP = 0.5
"""A tilt or yaw key deflects its axis this far (half of the maximum)."""
HOLD_S = 0.6
"""Tilt and yaw return to centre this long after the last key repeat (the first repeat of
a held key comes after the terminal's delay, typically 0.25-0.5 s)."""
TICK_RATE_HZ = 20.0

AX_X, AX_Y, AX_YAW, AX_POWER = 0, 1, 2, 3
BTN_ARM, BTN_DISARM, BTN_KILL = 0, 1, 2

KEYBOARD_MAPPING: Mapping = mapping_from_dict(
    {
        "name": "keyboard",
        "axes": {
            "angle_x": {"id": AX_X, "deadzone": 0.0},
            "angle_y": {"id": AX_Y, "deadzone": 0.0},
            "yaw": {"id": AX_YAW, "deadzone": 0.0},
            "power": {"id": AX_POWER, "range": "full", "deadzone": 0.0},
        },
        "buttons": {"arm": BTN_ARM, "disarm": BTN_DISARM, "kill": BTN_KILL},
        "limits": {
            "max_tilt_deg": 20.0,
            "max_yaw_rate_dps": 90.0,
            "power_max": 0.8,
            "power_rise_per_s": 0.5,
            "power_fall_per_s": 1.0,
        },
    },
    "keyboard mapping",
    None,
)

KEYS: dict[bytes, str] = {
    b"\x1b[A": "power_up",
    b"\x1b[B": "power_down",
    b"\x1bOA": "power_up",
    b"\x1bOB": "power_down",
    b"w": "power_up",
    b"s": "power_down",
    b"x": "power_zero",
    b"i": "forward",
    b"k": "back",
    b"j": "left",
    b"l": "right",
    b"a": "yaw_left",
    b"d": "yaw_right",
    b"c": "centre",
    b"t": "arm",
    b"g": "disarm",
    b" ": "kill",
}
HELP = (
    "keyboard: t arm (power at zero), w/s or Up/Down power, i/k j/l tilt, a/d yaw, c centre, "
    "x power to zero, g disarm, SPACE = KILL; Ctrl-C lands"
)
_PREFIXES = {k[:n] for k in KEYS for n in range(1, len(k))}


class KeyDecoder:
    """Bytes from the terminal -> key names; an escape sequence may arrive split."""

    def __init__(self) -> None:
        self._pending = b""

    def feed(self, data: bytes) -> Iterator[str]:
        buf = self._pending + data
        self._pending = b""
        i = 0
        while i < len(buf):
            for n in (3, 1):
                chunk = buf[i : i + n]
                if chunk in KEYS:
                    yield KEYS[chunk]
                    i += n
                    break
            else:
                rest = buf[i:]
                if rest in _PREFIXES:
                    self._pending = rest  # the rest of an escape sequence is on its way
                    return
                i += 1  # a key we do not use: ignored


@dataclass
class _Axis:
    value: float = 0.0
    until: float = 0.0


class KeyboardDevice:
    """Key names -> StickPilot events, as one virtual device; time in seconds (any clock)."""

    def __init__(self, sticks: StickPilot) -> None:
        self.sticks = sticks
        self.level = 0  # power steps, 0 .. POWER_STEPS
        self.axes = {AX_X: _Axis(), AX_Y: _Axis(), AX_YAW: _Axis()}
        self.present = False

    def _power_raw(self) -> float:
        return 2.0 * self.level / POWER_STEPS - 1.0  # "full" range: -1 = zero power

    def plug(self) -> Outcome:
        self.present = True
        raw = dict.fromkeys(self.axes, 0.0) | {AX_POWER: self._power_raw()}
        return self.sticks.added(KEYBOARD_INSTANCE, KEYBOARD_NAME, raw)

    def unplug(self) -> Outcome:
        self.present = False
        return self.sticks.removed(KEYBOARD_INSTANCE)

    def _set(self, axis: int, value: float, now: float) -> None:
        ax = self.axes[axis]
        ax.value, ax.until = value, now + HOLD_S
        self.sticks.axis(KEYBOARD_INSTANCE, axis, value)

    def _power(self, level: int) -> None:
        self.level = max(0, min(POWER_STEPS, level))
        self.sticks.axis(KEYBOARD_INSTANCE, AX_POWER, self._power_raw())

    def key(self, name: str, now: float) -> Outcome:
        if name == "kill":
            self._power(0)
            return self.sticks.button(KEYBOARD_INSTANCE, BTN_KILL)
        if name == "arm":
            return self.sticks.button(KEYBOARD_INSTANCE, BTN_ARM)
        if name == "disarm":
            return self.sticks.button(KEYBOARD_INSTANCE, BTN_DISARM)
        if name in ("power_up", "power_down", "power_zero"):
            step = {"power_up": self.level + 1, "power_down": self.level - 1}
            self._power(step.get(name, 0))
        elif name == "centre":
            for a in self.axes:
                self._set(a, 0.0, now)
        else:
            axis, sign = {
                "forward": (AX_Y, 1.0),
                "back": (AX_Y, -1.0),
                "left": (AX_X, -1.0),
                "right": (AX_X, 1.0),
                "yaw_left": (AX_YAW, -1.0),
                "yaw_right": (AX_YAW, 1.0),
            }[name]
            self._set(axis, sign * TILT_STEP, now)
        return Outcome(Action.NONE)

    def tick(self, now: float) -> None:
        """Return tilt and yaw to centre once their key stopped repeating."""
        for a, ax in self.axes.items():
            if ax.value != 0.0 and now >= ax.until:
                ax.value = 0.0
                self.sticks.axis(KEYBOARD_INSTANCE, a, 0.0)


OnOutcome = Callable[[Outcome], None]


class KeyboardReader:
    """stdin (a terminal or a pipe) -> :class:`KeyboardDevice`, on the event loop."""

    def __init__(self, device: KeyboardDevice, on_outcome: OnOutcome, fd: int | None = None):
        self.device = device
        self.on_outcome = on_outcome
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.decoder = KeyDecoder()
        self.eof = asyncio.Event()
        self._saved: list[Any] | None = None

    def _readable(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            data = os.read(self.fd, 256)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            loop.remove_reader(self.fd)
            self.eof.set()
            self.on_outcome(self.device.unplug())  # the terminal is gone: abort when armed
            return
        now = loop.time()
        for name in self.decoder.feed(data):
            self.on_outcome(self.device.key(name, now))

    def __enter__(self) -> KeyboardReader:
        if os.isatty(self.fd):
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)  # keys at once, no echo; Ctrl-C stays SIGINT
        asyncio.get_running_loop().add_reader(self.fd, self._readable)
        return self

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(Exception):
            asyncio.get_running_loop().remove_reader(self.fd)
        if self._saved is not None:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None


def stdin_problem(fd: int | None = None) -> str | None:
    """Why keys cannot be read from stdin (None: a terminal, a pipe or a socket: fine)."""
    fd = sys.stdin.fileno() if fd is None else fd
    try:
        mode = os.fstat(fd).st_mode
    except OSError as exc:
        return f"stdin cannot be read ({exc.strerror})"
    if os.isatty(fd) or stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
        return None
    return "--keyboard reads keys from a terminal (or a pipe): stdin is neither"


def _say(msg: str) -> None:
    say(msg)  # clear of the progress line: never "loss 0%joystick: ..."


async def fly_keyboard(args: Options, key: bytes | None) -> int:
    """``joystick --keyboard``: the joystick session with the keyboard as its device."""
    from groundstation.joystick_flight import JoystickPilot, act_on

    mapping = KEYBOARD_MAPPING
    max_tilt = args.need_flight().max_tilt_deg
    if mapping.limits.max_tilt_deg > max_tilt:
        lim = mapping.limits.model_copy(update={"max_tilt_deg": max_tilt})
        mapping = mapping.model_copy(update={"limits": lim})
    sticks = StickPilot(mapping)
    device = KeyboardDevice(sticks)

    async def runner(session: FlightSession) -> int:
        pilot = session.pilot
        if isinstance(pilot, JoystickPilot):
            pilot.flog, pilot.notify = session.flog, _say

        def on_outcome(oc: Outcome) -> None:
            if oc.action == Action.DEVICE_REMOVED:  # end of input while disarmed: no more keys
                session.flog.event("device_removed", f"{oc.detail}: end of input")
                _say("keyboard: end of input; ending the session")
                session.start_abort("end of keyboard input")  # disarmed: a plain end
                return
            act_on(oc, sticks, session, _say)

        _say(HELP)
        loop = asyncio.get_running_loop()
        with KeyboardReader(device, on_outcome):
            on_outcome(device.plug())

            def tick(_k: int) -> bool:
                device.tick(loop.time())
                return True

            ticker = asyncio.create_task(Periodic(1.0 / TICK_RATE_HZ, tick).run(), name="keys")
            try:
                return await session.run()
            finally:
                ticker.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await ticker

    return await fly_session(
        args, key, "joystick", lambda: JoystickPilot(sticks), None, runner=runner
    )
