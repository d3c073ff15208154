"""The real ``relay --fc betaflight`` against a lying, dying or garbled flight controller
(items 1, 2, 3, 6, 7, 10): the scripted controller of tests/relay/scripted_fc.py
on a real TCP socket (``socket://``), a real ground session over UDP, /healthz over HTTP.

Each test arms through the relay (the controller follows AUX1, as Betaflight does),
flies a setpoint, then turns the controller hostile and checks what the relay writes
(the RC frames the controller read) and what it tells the pilot."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import statistics
import struct
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from shared.envelope import read_key_file
from shared.ids import CheckerEvent, Module, SetpointFlag, Status
from shared.messages import (
    ErrorResponse,
    ListChecker,
    ListCheckerResponse,
    MeasurementResponse,
    RequestMeasurement,
    Setpoint,
    from_frame,
)
from shared.msp import MspCmd, MspDirection, MspFrame, encode, encode_rc
from tests.relay.bf_stack import SetpointStream
from tests.relay.helpers import BIN, Ground, RelayProc, http_get, make_key
from tests.relay.scripted_fc import ScriptedFc, rc_tuning

pytestmark = pytest.mark.timeout(120)

GROUNDSTATION = str(BIN / "groundstation")

ARM = int(SetpointFlag.ARM)
FAILSAFE_POWER = 0.3
FLY = Setpoint(0.5, 5.0, 0.0, 0.0, ARM)
"""What the test flies: half power, 5 deg of roll (stick 1555 us with fc-setup's rates)."""


@dataclass
class Rig:
    fc: ScriptedFc
    relay: RelayProc
    ground: Ground
    key_path: Path
    stream: SetpointStream | None = None

    @property
    def sp(self) -> Setpoint:
        assert self.stream is not None
        return self.stream.sp

    @sp.setter
    def sp(self, sp: Setpoint) -> None:
        assert self.stream is not None
        self.stream.sp = sp

    async def health(self) -> tuple[int, dict[str, Any]]:
        code, body = await http_get(self.relay.http, "/healthz")
        out: dict[str, Any] = json.loads(body)
        return code, out

    async def until_health(
        self, pred: Callable[[dict[str, Any]], bool], within: float, what: str
    ) -> dict[str, Any]:
        h: dict[str, Any] = {}
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(within):
                while True:
                    with contextlib.suppress(OSError, ValueError):
                        _, h = await self.health()
                        if pred(h):
                            return h
                    await asyncio.sleep(0.05)
        raise AssertionError(f"{what}: {h}\n{self.relay.log()}")

    async def until(self, pred: Callable[[], bool], within: float, what: str) -> None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(within):
                while not pred():  # noqa: ASYNC110
                    await asyncio.sleep(0.01)
                return
        raise AssertionError(f"{what}\n{self.relay.log()}")

    def rc_since(self, t: float) -> list[tuple[float, tuple[int, ...]]]:
        return [r for r in self.fc.rc if r[0] >= t]

    async def fly(self) -> None:
        """Join, arm at zero power (the relay's switch sequence), then fly :data:`FLY`."""
        assert await self.ground.join(), "the relay refused the session"
        self.stream = SetpointStream(self.ground)  # ARM at zero power
        await self.until_health(lambda h: h["arm_phase"] == "armed", 8, "never armed")
        self.sp = FLY
        await self.until(lambda: bool(self.fc.rc) and self.fc.rc[-1][1][2] == 1500, 3, "never flew")

    async def checker_codes(self) -> list[int]:
        n = len(self.ground.frames())
        self.ground.send(ListChecker(), seq=77)

        def answer() -> ListCheckerResponse | None:
            for _, f in self.ground.frames()[n:]:
                m = from_frame(f)
                if isinstance(m, ListCheckerResponse):
                    return m
            return None

        await self.ground.wait(lambda: answer() is not None, 3)
        got = answer()
        assert got is not None
        return [e.code for e in got.entries]

    async def ask(self, msg: Any, kind: type) -> Any:
        n = len(self.ground.frames())
        self.ground.send(msg, seq=78)

        def answer() -> Any:
            for _, f in self.ground.frames()[n:]:
                m = from_frame(f)
                if isinstance(m, (kind, ErrorResponse)):
                    return m
            return None

        await self.ground.wait(lambda: answer() is not None, 3)
        return answer()


@pytest.fixture
async def rig(tmp_path: Path) -> AsyncIterator[Rig]:
    fc = ScriptedFc()
    url = await fc.start()
    key_path, _ = make_key(tmp_path)
    relay = await RelayProc.start(
        tmp_path,
        "--fc",
        "betaflight",
        "--serial",
        url,
        "--listen",
        "127.0.0.1:0",
        "--key",
        str(key_path),
        "--state-dir",
        str(tmp_path / "state"),
        "--http",
        "127.0.0.1:0",
        "--failsafe-power",
        str(FAILSAFE_POWER),
    )
    ground = await Ground.open(read_key_file(key_path), relay.listen)
    r = Rig(fc, relay, ground, key_path)
    try:
        await r.until_health(lambda h: h.get("rates_problem") is None, 5, "not identified")
        yield r
    finally:
        if r.stream is not None:
            await r.stream.close()  # disarms, then stops (and closes the ground session)
        ground.close()
        await relay.stop()
        await fc.close()


async def test_one_disarmed_status_in_flight_changes_nothing(rig: Rig) -> None:
    """20.1: one MSP_STATUS_EX with the ARM bit clear (a bit error the 8-bit XOR let
    through) never disarms; a confirmed one is shown, never turned into a disarm."""
    await rig.fly()
    lies = 0

    def lie_once(f: MspFrame) -> bytes | None:
        nonlocal lies
        if f.cmd == MspCmd.MULTIPLE_MSP and lies == 0:
            lies += 1
            rig.fc.status_armed = False
            out = rig.fc.reply(f)
            rig.fc.status_armed = None
            return out
        return None

    rig.fc.respond = lie_once
    await rig.until(lambda: lies == 1, 2, "no poll")
    t = time.perf_counter()
    await asyncio.sleep(0.6)
    frames = rig.rc_since(t)
    assert frames and all(ch[4] == 2000 and ch[2] == 1500 for _, ch in frames), frames[-3:]
    _, h = await rig.health()
    assert h["arm_phase"] == "armed" and h["fc_armed"] is True, h
    # the controller keeps saying DISARMED: shown and logged, the switch stays high
    rig.fc.status_armed = False
    await rig.until_health(lambda h: h["fc_armed"] is False, 3, "disarm report never shown")
    assert CheckerEvent.DISARMED in await rig.checker_codes()
    t = time.perf_counter()
    await asyncio.sleep(0.3)
    assert all(ch[4] == 2000 for _, ch in rig.rc_since(t))
    assert "Betaflight reports DISARMED in flight" in rig.relay.log()
    # the ground station's disarm is what disarms
    rig.sp = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
    await rig.until(lambda: rig.fc.rc[-1][1][4] == 1000, 1, "the disarm never went out")


async def test_reconnect_with_unusable_rates_while_armed_levels_at_failsafe_power(
    rig: Rig,
) -> None:
    """20.2: the controller comes back (USB glitch, reboot) armed with rates_type 0: the
    relay flies level at min(power, failsafe_power), loudly, instead of idle throttle."""
    await rig.fly()
    rig.fc.answers[MspCmd.RC_TUNING] = rc_tuning(rates_type=0)
    opens = (await rig.health())[1]
    rig.fc.writers[-1].close()  # the link drops; the relay reopens and re-identifies
    h = await rig.until_health(
        lambda h: h.get("unsafe_settings") is not None, 8, "unusable settings not noticed"
    )
    assert "rates_type 0" in h["unsafe_settings"], (h, opens)
    t = time.perf_counter()
    await asyncio.sleep(0.3)
    frames = rig.rc_since(t)
    level = (1500, 1500, 1000 + round(1000 * FAILSAFE_POWER), 1500, 2000)
    assert frames and all(ch[:5] == level for _, ch in frames), frames[-3:]
    assert CheckerEvent.FC_SETTINGS_UNSAFE in await rig.checker_codes()
    assert "controller settings unusable while armed" in rig.relay.log()
    # the ground station disarms (its abort): the switch goes low; no re-arm with them
    rig.sp = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
    await rig.until(lambda: rig.fc.rc[-1][1][4] == 1000, 1, "the disarm never went out")
    rig.sp = Setpoint(0.0, 0.0, 0.0, 0.0, ARM)
    h = await rig.until_health(lambda h: h["arm_phase"] == "refused", 3, "armed anyway")
    assert "rates_type 0" in h["last_arm_refusal"]


async def test_a_controller_that_stops_answering_is_a_fault_the_pilot_sees(rig: Rig) -> None:
    """20.6: silence is a fault on /healthz (503) and in LIST_CHECKER; telemetry gets an
    age and stale values are not answered."""
    await rig.fly()
    code, h = await rig.health()
    assert code == 200 and h["fc_answering"] is True and h["telemetry_age_s"]["attitude"] < 0.5
    rig.fc.respond = lambda f: b""  # reads everything, answers nothing
    h = await rig.until_health(
        lambda h: h.get("status") == "fc_not_answering", 3, "silence not a fault"
    )
    code, h = await rig.health()
    assert code == 503 and h["fc_answering"] is False and h["fc_armed"] is None, (code, h)
    assert h["telemetry_age_s"]["attitude"] > 0.5 and h["telemetry_age_s"]["motors"] > 0.5
    assert "the flight controller is not answering" in rig.relay.log()
    rig.fc.respond = None  # back: answers, and the fault clears
    await rig.until_health(lambda h: h.get("status") == "ok", 3, "fault never cleared")
    assert CheckerEvent.FC_NOT_ANSWERING in await rig.checker_codes()


async def test_garbled_replies_keep_rc_at_50_hz_and_disarm_shows_promptly(rig: Rig) -> None:
    """20.6: replies with bad checksums (or errors, or wrong ids) do not slow the RC stream
    (no gap as long as Betaflight's 150 ms RX-loss limit); /healthz says so; under 1 MB/s
    of garbage with the real replies inside, ``fc_armed`` follows a disarm promptly."""
    await rig.fly()

    def garble(f: MspFrame) -> bytes:
        good = encode(f.cmd, rig.fc.payload(f.cmd, f.payload) or b"", MspDirection.FROM_FC)
        return good[:-1] + bytes([good[-1] ^ 0x55])  # a bad checksum

    rig.fc.respond = garble
    await rig.until_health(lambda h: h["fc_answering"] is False, 3, "garbage not a fault")
    t = time.perf_counter()
    await asyncio.sleep(1.0)
    times = [t for t, _ in rig.rc_since(t)]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert len(times) >= 35 and statistics.median(gaps) < 0.025 and max(gaps) < 0.15, (
        len(times),
        max(gaps),
    )
    # a flood of garbage around the real replies: the disarm is on /healthz promptly
    rig.fc.respond = None
    stop = asyncio.Event()

    async def flood() -> None:
        junk = (b"$M>\x20\x6c" + bytes(range(32)) + b"\x00" + b"$M!\xff\x01\x10") * 100
        while not stop.is_set():
            for w in rig.fc.writers:
                w.write(junk)  # about 4.7 kB each 5 ms: ~1 MB/s
            await asyncio.sleep(0.005)

    task = asyncio.create_task(flood())
    try:
        await rig.until_health(lambda h: h["fc_armed"] is True, 3, "armed not shown")
        rig.sp = Setpoint(0.0, 0.0, 0.0, 0.0, 0)
        t0 = time.monotonic()
        await rig.until_health(lambda h: h["fc_armed"] is False, 2, "disarm not shown")
        assert time.monotonic() - t0 < 1.5
    finally:
        stop.set()
        await task


async def test_attitude_at_the_int16_extremes_is_a_bad_reply_not_a_measurement(
    rig: Rig,
) -> None:
    """20.7: MSP_ATTITUDE of 3276.7 deg is counted as a bad reply, never answered."""
    await rig.fly()
    got = await rig.ask(RequestMeasurement(int(Module.ATTITUDE_CTRL)), MeasurementResponse)
    assert isinstance(got, MeasurementResponse), got
    rig.fc.answers[MspCmd.ATTITUDE] = struct.pack("<hhh", 32767, -32768, 0)
    await rig.until_health(lambda h: h["bad_replies"] >= 3, 3, "not counted")
    await asyncio.sleep(0.6)  # the last good attitude gets stale
    got = await rig.ask(RequestMeasurement(int(Module.ATTITUDE_CTRL)), MeasurementResponse)
    assert isinstance(got, ErrorResponse) and got.status == Status.MODULE_DISABLED, got


async def test_frames_queued_before_a_stall_are_never_flown_after_it(rig: Rig) -> None:
    """20.3: the controller stops reading (a stuck USB CDC, here TCP); the ground station
    disarms during the stall; after it the controller reads at most the one frame that
    was in flight, then the disarm."""
    await rig.fly()
    rig.fc.reading.clear()
    stalled_at = time.perf_counter()
    await asyncio.sleep(0.5)
    rig.sp = Setpoint(0.0, 0.0, 0.0, 0.0, 0)  # disarm during the stall
    await asyncio.sleep(1.5)
    rig.fc.reading.set()
    await rig.until(lambda: rig.fc.rc[-1][1][4] == 1000, 2, "no disarm after the stall")
    after = [ch for t, ch in rig.fc.rc if t >= stalled_at + 0.1]
    first_disarm = next(i for i, ch in enumerate(after) if ch[4] == 1000)
    assert first_disarm <= 1, after[: first_disarm + 1]


async def test_echoes_and_error_replies_are_not_rc_acknowledgements(rig: Rig) -> None:
    """20.10: ``$M<`` (our frame echoed) and ``$M!`` answers to MSP_SET_RAW_RC are not
    acknowledgements."""
    await rig.fly()

    def echo_or_refuse(f: MspFrame) -> bytes | None:
        if f.cmd != MspCmd.SET_RAW_RC:
            return None
        if len(rig.fc.rc) % 2:
            return encode_rc(struct.unpack(f"<{len(f.payload) // 2}H", f.payload))
        return encode(f.cmd, b"", MspDirection.ERROR)

    _, h0 = await rig.health()
    rig.fc.respond = echo_or_refuse
    await asyncio.sleep(1.0)
    _, h1 = await rig.health()
    assert h1["rc_frames"] - h0["rc_frames"] >= 30, (h0, h1)
    assert h1["rc_acks"] - h0["rc_acks"] <= 1, (h0, h1)  # at most one already on its way


async def test_a_flight_through_a_silent_spell_does_not_just_say_completed(
    rig: Rig, tmp_path: Path
) -> None:
    """20.6: ``groundstation fly`` through a second of controller silence completes, and
    its report says the controller did not answer."""
    table = tmp_path / "hover.csv"
    table.write_text("power,angle_x,angle_y,angle_z,duration\n30,0,0,0,3\n0,0,0,0,0.5\n")
    gs = await asyncio.create_subprocess_exec(
        GROUNDSTATION,
        "fly",
        str(table),
        "--relay",
        f"{rig.relay.listen[0]}:{rig.relay.listen[1]}",
        "--key",
        str(rig.key_path),
        "--log",
        str(tmp_path / "flights"),
        "--no-plot",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
    )
    assert gs.stdout is not None
    await rig.until(lambda: bool(rig.fc.rc) and rig.fc.rc[-1][1][2] == 1300, 15, "never flew")
    rig.fc.respond = lambda f: b""
    await rig.until_health(lambda h: h["fc_answering"] is False, 3, "silence not noticed")
    await asyncio.sleep(0.5)
    rig.fc.respond = None
    out, _ = await asyncio.wait_for(gs.communicate(), 30)
    text = out.decode(errors="replace")
    assert gs.returncode == 0, text + rig.relay.log()
    assert "controller fault(s): controller fault FC_NOT_ANSWERING" in text, text
