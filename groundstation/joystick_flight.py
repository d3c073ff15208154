"""Joystick flight: the thin pygame layer around :class:`~groundstation.joystick.StickPilot`.

:class:`JoystickInput` polls pygame's event queue at :data:`INPUT_RATE_HZ` (absolute
schedule), turns JOYDEVICEADDED / JOYDEVICEREMOVED / JOYAXISMOTION / JOYBUTTONDOWN into
StickPilot calls and acts on the outcome (kill -> disarm now; a device that vanished
while armed -> the abort procedure). :class:`JoystickPilot` is the session's pilot:
at each 10 Hz tick it sends the shaped sticks and logs a ``sticks`` record.

pygame runs headless: ``SDL_VIDEODRIVER=dummy`` (no window is ever opened) and
``SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS=1`` (events without window focus), unless
the user set them.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from types import ModuleType
from typing import Any

from groundstation.flight import Command, FlightSession, controller_word
from groundstation.flightlog import FlightLog
from groundstation.joystick import (
    Action,
    Mapping,
    MappingError,
    Outcome,
    StickPilot,
    load_mapping,
    mapping_for,
)
from groundstation.options import Options, UsageError
from groundstation.progress import say
from groundstation.session import fly_session
from groundstation.tables import VerticalAbility
from shared.extras import require
from shared.ids import RelayState
from shared.messages import RelayStatus
from shared.schedule import Periodic

INPUT_RATE_HZ = 100.0
"""pygame events are polled this often (the setpoints still go out at 10 Hz)."""
AXIS_SCALE = 32767.0


def init_pygame() -> ModuleType:
    """Import and initialise pygame's event and joystick subsystems, headless."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    pg = require("pygame")
    pg.display.init()
    pg.joystick.init()
    return pg


Notify = Callable[[str], None]


class JoystickPilot:
    """The FlightSession pilot for joystick flights."""

    mode = "joystick"

    def __init__(self, sticks: StickPilot) -> None:
        self.sticks = sticks
        self.flog: FlightLog | None = None
        self.notify: Notify = lambda _msg: None

    def status_word(self, session: FlightSession) -> str:
        """What the progress line says while the session flies: the truth, not "flying"."""
        if not self.sticks.armed:
            return "waiting for a device" if self.sticks.device is None else "not armed"
        return controller_word(session) if session.controller_armed else "arming"

    def command(self, t: float) -> Command | None:
        s = self.sticks.sticks(t)
        if self.flog is not None:
            rec = asdict(s)
            if self.sticks.mapping.climb.enabled:
                rec["climb"] = self.sticks.climb  # climb mode only: power-mode records as before
            self.flog.write("sticks", **rec)
        return Command(self.sticks.setpoint(s), "joystick", None)

    def relay_state(self, session: FlightSession, status: RelayStatus, fresh: bool) -> None:
        self.sticks.airborne = session.airborne  # climb mode's disarm (2 Hz is enough)
        # FAILSAFE: keep sending the sticks; the relay hands control back after 3 setpoints.
        if fresh and status.state == RelayState.LANDED and self.sticks.armed:
            self.sticks.relay_landed()

    def housekeeping(self, session: FlightSession, t: float) -> None:
        self.sticks.airborne = session.airborne

    def controller_fault(self, session: FlightSession, disarmed: bool, message: str) -> None:
        if disarmed:
            self.sticks.relay_landed()  # the pilot arms again the normal way (power at 0)
            self.notify(f"joystick: {message}; disarmed here too: arm again to fly")
        else:
            self.notify(f"joystick: {message}; your sticks take over as setpoints arrive")

    def arm_result(self, session: FlightSession, confirmed: bool, message: str) -> None:
        if confirmed:
            self.sticks.controller_armed()
            self.notify("joystick: controller armed")
        else:
            self.sticks.controller_not_armed()  # ARM clear from the next tick on
            self.notify(f"joystick: {message}; disarmed, power held at 0 (arm again to retry)")


def act_on(oc: Outcome, sticks: StickPilot, session: FlightSession | None, notify: Notify) -> None:
    """What an input device's event means for the session, the log and the operator."""
    s, flog = session, session.flog if session else None
    a = oc.action
    if a == Action.NONE:
        return
    if a in (Action.DEVICE_ADDED, Action.DEVICE_IGNORED):
        if flog:
            flog.event("device_added", oc.detail)
        extra = f" (mapping: {sticks.mapping.name})" if a == Action.DEVICE_ADDED else ""
        notify(f"joystick: {oc.detail}{extra}")
    elif a == Action.DEVICE_REMOVED:
        if flog:
            flog.event("device_removed", oc.detail)
        notify(f"joystick: {oc.detail} removed; plug a device in to continue")
    elif a == Action.ABORT:
        if flog:
            flog.event("device_removed", oc.detail)
        if s:
            s.start_abort(oc.detail)
        notify(f"joystick: {oc.detail}: ABORT, levelling and descending")
    elif a == Action.KILL:
        if s:
            s.kill(oc.detail)
        notify("joystick: KILL: disarmed")
    elif a in (Action.ARM_REFUSED, Action.DISARM_REFUSED):
        verb = "arm" if a == Action.ARM_REFUSED else "disarm"
        if flog:
            flog.write("error", message=f"{verb} refused: {oc.detail}")
        notify(f"joystick: {verb} refused: {oc.detail}")
    elif a == Action.ARMED:
        notify("joystick: arming (power held at 0 until the controller confirms)")
    elif a == Action.DISARMED:
        notify(f"joystick: {a.value}")


class JoystickInput:
    """pygame events -> StickPilot, and outcomes -> the session and the log."""

    def __init__(
        self,
        pg: ModuleType,
        sticks: StickPilot,
        session: FlightSession | None,
        *,
        fixed_mapping: bool,
        max_tilt: float | None = None,
        notify: Notify | None = None,
    ) -> None:
        self.pg = pg
        self.sticks = sticks
        self.session = session
        self.fixed_mapping = fixed_mapping
        self.max_tilt = max_tilt
        self.notify = notify or (lambda _msg: None)
        self.joysticks: dict[int, Any] = {}
        self.polls = 0
        self.polled = asyncio.Event()
        self.outcomes: list[Outcome] = []

    def _open(self, device_index: int) -> None:
        js = self.pg.joystick.Joystick(device_index)
        js.init()
        inst = int(js.get_instance_id())
        self.joysticks[inst] = js
        name = str(js.get_name())
        axes = {i: float(js.get_axis(i)) for i in range(js.get_numaxes())}
        if not self.fixed_mapping and self.sticks.device is None and not self.sticks.armed:
            self.sticks.mapping = mapping_for(name, self.max_tilt)
        self._outcome(self.sticks.added(inst, name, axes, int(js.get_numbuttons())))

    def _outcome(self, oc: Outcome) -> None:
        self.outcomes.append(oc)
        act_on(oc, self.sticks, self.session, self.notify)

    def poll(self, _k: int = 0) -> bool:
        pg = self.pg
        events = pg.event.get()
        # SDL recentres a vanishing device's axes to 0.0 just before JOYDEVICEREMOVED:
        # drop every axis value of such a device in this batch, never fly on them.
        gone = {int(e.instance_id) for e in events if e.type == pg.JOYDEVICEREMOVED}
        for ev in events:
            t = ev.type
            if t == pg.JOYAXISMOTION and int(ev.instance_id) in gone:
                continue
            if t == pg.JOYDEVICEADDED:
                self._open(ev.device_index)
            elif t == pg.JOYDEVICEREMOVED:
                inst = int(ev.instance_id)
                js = self.joysticks.pop(inst, None)
                self._outcome(self.sticks.removed(inst))
                if js is not None:
                    with contextlib.suppress(Exception):
                        js.quit()
            elif t == pg.JOYAXISMOTION:
                self.sticks.axis(int(ev.instance_id), int(ev.axis), float(ev.value))
            elif t == pg.JOYBUTTONDOWN:
                self._outcome(self.sticks.button(int(ev.instance_id), int(ev.button)))
        self.polls += 1
        self.polled.set()
        return True

    async def wait_for(self, pred: Callable[[], bool], timeout_s: float = 10.0) -> None:
        """Wait (polls, not sleeps) until ``pred()`` holds after a poll."""
        async with asyncio.timeout(timeout_s):
            while not pred():
                self.polled.clear()
                await self.polled.wait()


async def run_with_input(session: FlightSession, inp: JoystickInput) -> int:
    """Run the session with the input poller beside it; both stop together."""
    pilot = session.pilot
    if isinstance(pilot, JoystickPilot):
        pilot.flog = session.flog
    poller = Periodic(1.0 / INPUT_RATE_HZ, inp.poll)
    task = asyncio.create_task(poller.run(), name="joystick-input")
    try:
        return await session.run()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def load_mapping_arg(path: Path | None, max_tilt: float) -> Mapping | None:
    if path is None:
        return None
    try:
        return load_mapping(path, max_tilt)
    except MappingError as exc:
        raise UsageError(str(exc)) from None


def _say(msg: str) -> None:
    say(msg)  # clear of the progress line: never "loss 0%joystick: ..."


async def fly(args: Options, key: bytes | None, mapping: Mapping | None) -> int:

    max_tilt = args.need_flight().max_tilt_deg
    pg = init_pygame()
    sticks = StickPilot(mapping or mapping_for("", max_tilt))
    holder: dict[str, JoystickInput] = {}

    async def runner(session: FlightSession) -> int:
        inp = JoystickInput(
            pg,
            sticks,
            session,
            fixed_mapping=mapping is not None,
            max_tilt=max_tilt,
            notify=_say,
        )
        holder["inp"] = inp
        if isinstance(session.pilot, JoystickPilot):
            session.pilot.notify = _say
        if pg.joystick.get_count() == 0:
            _say(
                "joystick: no device yet; plug one in, or fly from the keyboard: "
                "groundstation joystick --keyboard (Ctrl-C quits)"
            )
        b = sticks.mapping.buttons
        if sticks.mapping.climb.enabled:
            _say(
                "joystick: climb mode (power stick: climb rate, centre holds the height); "
                f"arm = button {b.arm} (stick at or below centre, sticks centred), "
                f"disarm = {b.disarm} (stick fully down), KILL = {b.kill}; Ctrl-C lands"
            )
        else:
            _say(
                f"joystick: arm = button {b.arm} (power at zero, sticks centred), "
                f"disarm = {b.disarm}, KILL = {b.kill}; Ctrl-C lands"
            )
        return await run_with_input(session, inp)

    try:
        return await fly_session(
            args,
            key,
            "joystick",
            lambda: JoystickPilot(sticks),
            None,
            runner=runner,
            vertical=climb_check(sticks.mapping) if sticks.mapping.climb.enabled else None,
        )
    finally:
        pg.quit()


def climb_check(m: Mapping) -> Callable[[VerticalAbility], list[str]]:
    """Climb mode needs a controller that holds height, and its limits to cover the stick's."""

    def check(ability: VerticalAbility) -> list[str]:
        up, down = ability.climb_max, ability.sink_max
        if up is None or down is None:
            return [f"mapping {m.name!r}: climb mode: {ability.why_not}"]
        c = m.climb
        if c.max_climb_mps > up or c.max_sink_mps > down:
            msg = (
                f"mapping {m.name!r}: climb mode: max_climb_mps {c.max_climb_mps:g} / "
                f"max_sink_mps {c.max_sink_mps:g} beyond the controller's climb_max {up:g} / "
                f"sink_max {down:g}"
            )
            return [msg]
        return []

    return check


async def list_devices(duration_s: float | None = None) -> int:
    """Show every device with its axes, buttons and hats, live, until Ctrl-C."""
    pg = init_pygame()
    tty = sys.stdout.isatty()
    sticks: dict[int, Any] = {}
    last = ""
    loop = asyncio.get_running_loop()
    end = None if duration_s is None else loop.time() + duration_s
    sys.stdout.write("joystick devices (Ctrl-C to stop); move every stick and press every button\n")

    def tick(_k: int) -> bool:
        nonlocal last
        for ev in pg.event.get():
            if ev.type == pg.JOYDEVICEADDED:
                js = pg.joystick.Joystick(ev.device_index)
                js.init()
                sticks[int(js.get_instance_id())] = js
            elif ev.type == pg.JOYDEVICEREMOVED:
                sticks.pop(int(ev.instance_id), None)
        lines = []
        for inst, js in sorted(sticks.items()):
            axes = " ".join(f"{i}:{js.get_axis(i):+.2f}" for i in range(js.get_numaxes()))
            btn = "".join(str(int(js.get_button(i))) for i in range(js.get_numbuttons()))
            hats = " ".join(str(js.get_hat(i)) for i in range(js.get_numhats()))
            lines.append(
                f"[{inst}] {js.get_name()!r}  axes {axes}  buttons {btn or '-'}  hats {hats or '-'}"
            )
        text = "\n".join(lines) if lines else "(no devices)"
        if text != last:
            if tty:
                up = f"\x1b[{len(lines) - 1}A" if len(lines) > 1 else ""
                sys.stdout.write("\x1b[J" + text + "\r" + up)
            else:
                sys.stdout.write(text + "\n")
            sys.stdout.flush()
            last = text
        return end is None or loop.time() < end

    try:
        await Periodic(1.0 / 20.0, tick).run()
    except asyncio.CancelledError:
        pass
    finally:
        if tty:
            sys.stdout.write("\x1b[J" + last + "\n")
        pg.quit()
    return 0
