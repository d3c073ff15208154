"""A scripted Betaflight on a real TCP socket: the relay opens it as ``socket://``, as it
opens the SITL. One module for the unit tests (tests/relay/test_betaflight_units.py,
tests/relay/test_betaflight_hostile.py) and the benchmark (bench/betaflight_rc.py).

By default it answers like Betaflight 4.6 after ``relay fc-setup`` (identification,
linear ACTUAL rates, ARM on AUX1 and ANGLE on AUX2, MSP_MULTIPLE_MSP polls), acknowledges
each MSP_SET_RAW_RC and reports itself armed while AUX1 is high; a command it does not
know is answered ``$M!``. A test turns it hostile through its attributes: ``answers``
(replace a payload), ``status_armed`` (report what it likes), ``hold_acks``, ``reading``
(clear it: a stalled reader), ``respond`` (a function that replaces the whole reply).
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING

from shared.msp import MspCmd, MspDecoder, MspDirection, MspFrame, encode

if TYPE_CHECKING:
    from relay.betaflight import BetaflightBackend

KNOWN = frozenset(int(c) for c in MspCmd)


def rc_tuning(rates_type: int = 3) -> bytes:
    """MSP_RC_TUNING as fc-setup leaves it: linear rates (rc_rate = srate), no expo."""
    t = bytearray(24)
    for off, v in ((0, 67), (12, 67), (11, 20), (2, 67), (3, 67), (4, 20), (22, rates_type)):
        t[off] = v
    return bytes(t)


def pid_advanced(angle_limit: int = 45) -> bytes:
    p = bytearray(30)
    p[17] = angle_limit
    return bytes(p)


SITL_SENSORS = 0b100011
"""MSP_STATUS_EX sensors of the SITL (measured): ACC, BARO, GYRO."""


def status_ex(armed: bool, flags: int = 0, sensors: int = SITL_SENSORS) -> bytes:
    """MSP_STATUS_EX of Betaflight 4.6 (25 bytes): ARM is box 0 (bit 0), 29 flags."""
    st = bytearray(25)
    struct.pack_into("<H", st, 4, sensors)
    struct.pack_into("<I", st, 6, int(armed))
    st[16] = 29
    struct.pack_into("<I", st, 17, flags)
    return bytes(st)


def betaflight_46() -> dict[int, bytes]:
    return {
        MspCmd.API_VERSION: bytes([0, 1, 47]),
        MspCmd.FC_VARIANT: b"BTFL",
        MspCmd.FC_VERSION: bytes([4, 6, 0]),
        MspCmd.BOXIDS: bytes([0, 1, 2, 6, 27]),
        MspCmd.RC_TUNING: rc_tuning(),
        MspCmd.PID_ADVANCED: pid_advanced(),
        MspCmd.MODE_RANGES: bytes([0, 0, 32, 48, 1, 1, 32, 48]) + bytes(72),
        MspCmd.ATTITUDE: bytes(6),
        MspCmd.MOTOR: struct.pack("<4H", 1000, 1000, 1000, 1000),
        MspCmd.ANALOG: bytes(9),
        MspCmd.RAW_IMU: bytes(18),
        MspCmd.ALTITUDE: bytes(6),
    }


class ScriptedFc:
    """See the module doc. ``await start()`` returns the ``socket://`` URL."""

    def __init__(self, answers: dict[int, bytes] | None = None) -> None:
        self.answers: dict[int, bytes] = betaflight_46() if answers is None else dict(answers)
        self.armed = False
        """What AUX1 says (> 1700 µs = armed), as Betaflight arms."""
        self.status_armed: bool | None = None
        """Report this instead of :attr:`armed` (None: the truth)."""
        self.arming_flags = 0
        self.sensors = SITL_SENSORS
        """MSP_STATUS_EX's sensors (clear bit 1: a board without a barometer)."""
        self.cmds: Counter[int] = Counter()
        self.rc: list[tuple[float, tuple[int, ...]]] = []
        """(perf_counter, channels) of every MSP_SET_RAW_RC read."""
        self.on_rc: Callable[[tuple[int, ...]], None] | None = None
        self.hold_acks = False
        self.held: list[asyncio.StreamWriter] = []
        self.reading = asyncio.Event()
        self.reading.set()
        self.respond: Callable[[MspFrame], bytes | None] | None = None
        """Replaces the reply (bytes to write; None: the normal reply)."""
        self.writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.Server | None = None

    async def start(self) -> str:
        self.server = await asyncio.start_server(self.serve, "127.0.0.1", 0)
        return f"socket://127.0.0.1:{self.server.sockets[0].getsockname()[1]}"

    async def close(self) -> None:
        for w in self.writers:
            w.close()
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()

    def status(self) -> bytes:
        armed = self.armed if self.status_armed is None else self.status_armed
        return status_ex(armed, self.arming_flags, self.sensors)

    def payload(self, cmd: int, payload: bytes) -> bytes | None:
        """The normal reply's payload (None: ``$M!``)."""
        if cmd == MspCmd.SET_RAW_RC:
            return b""
        if cmd == MspCmd.STATUS_EX:
            return self.status()
        if cmd == MspCmd.MULTIPLE_MSP:  # one | size | payload | per command asked for
            parts = [self.payload(c, b"") for c in payload if c in KNOWN]
            return b"".join(bytes([len(a)]) + a for a in parts if a is not None)
        return self.answers.get(cmd)

    def reply(self, f: MspFrame) -> bytes:
        if self.respond is not None and (out := self.respond(f)) is not None:
            return out
        p = self.payload(f.cmd, f.payload)
        if p is None:
            return encode(f.cmd, b"", MspDirection.ERROR)
        return encode(f.cmd, p, MspDirection.FROM_FC)

    def _rc(self, payload: bytes) -> None:
        ch = struct.unpack(f"<{len(payload) // 2}H", payload)
        self.rc.append((time.perf_counter(), ch))
        self.armed = len(ch) > 4 and ch[4] > 1700
        if self.on_rc is not None:
            self.on_rc(ch)

    async def serve(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        self.writers.append(w)
        dec = MspDecoder()
        with contextlib.suppress(OSError):
            while True:
                await self.reading.wait()
                data = await r.read(4096)
                if not data:
                    break
                for f in dec.feed(data):
                    self.cmds[f.cmd] += 1
                    if f.cmd == MspCmd.SET_RAW_RC:
                        self._rc(f.payload)
                        if self.hold_acks:
                            self.held.append(w)
                            continue
                    w.write(self.reply(f))
        w.close()

    def release_acks(self) -> None:
        self.hold_acks = False
        for w in self.held:
            w.write(encode(MspCmd.SET_RAW_RC, b"", MspDirection.FROM_FC))
        self.held.clear()


def backend(url: str, failsafe_duration: float = 10.0) -> BetaflightBackend:
    """The relay's Betaflight backend on ``url`` (a :class:`ScriptedFc`'s), with the
    relay's failsafe power and callbacks that do nothing (the unit tests watch its state)."""
    from relay.betaflight import BetaflightBackend

    return BetaflightBackend(
        url,
        115200,
        failsafe_power=0.3,
        failsafe_duration=failsafe_duration,
        on_frames=lambda _f: None,
        on_state=lambda _up: None,
        on_written=lambda _t: None,
    )


async def until(pred: Callable[[], bool], within: float = 5.0, step_s: float = 0.0) -> None:
    """``pred`` re-checked every ``step_s`` (0: on every turn of the loop, so a check sees
    the backend's state right after the callback that changed it, before any RC tick)."""
    async with asyncio.timeout(within):
        while not pred():  # noqa: ASYNC110
            await asyncio.sleep(step_s)
