"""quad-sim --fc betaflight: frames and packets (pure), then Betaflight's own SITL flying the plant.

The SITL tests need ``make betaflight-sitl`` (tests/betaflight.py: skipped on a
developer's machine without it, failed under CI). Each takes the machine-wide SITL
lock through quad-sim itself (``/tmp/quadlink-sitl.lock``): they wait for one another
and for other engineers' SITL runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import signal
import socket
import struct
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import IO

import pytest

from onboard import betaflight_sitl as bs
from onboard.cli import main as quad_sim_main
from onboard.config import SimConfig, load_config
from onboard.world import World
from shared.models import TruthRecord
from shared.msp import MspCmd
from shared.msp_client import MspTimeout
from shared.quaternion import attitude_angles, from_axis_angle, mul, wrap_deg
from tests.betaflight import (
    MSP_RC_TUNING,
    MSP_SET_MODE_RANGE,
    MSP_SET_RC_TUNING,
    MspClient,
    mode_range,
    sitl_binary,
)

DEG = math.pi / 180.0
G = 9.80665
Quat4 = tuple[float, float, float, float]


def _quiet(cfg: SimConfig) -> SimConfig:
    """The preset without sensor noise, bias or vibration (exact frame checks)."""
    sensor = cfg.sensor.model_copy(
        update={
            "gyro_noise_dps_rthz": 0.0,
            "accel_noise_ug_rthz": 0.0,
            "gyro_bias_dps": 0.0,
            "accel_bias_mg": 0.0,
            "vib_accel_g": 0.0,
            "vib_gyro_dps": 0.0,
            "adc_bits": 0,
        }
    )
    return cfg.model_copy(update={"sensor": sensor})


def _world(cfg: SimConfig) -> World:
    w = World(cfg.plant, cfg.sensor, 1.0 / cfg.rates.plant_hz, random.Random(1))
    w.q = bs.plant_q_for_heading(cfg.plant.start_heading_deg)
    return w


def _unpack(packet: bytes) -> tuple[float, ...]:
    assert len(packet) == 144
    return struct.unpack("<d3d3d4d3d3dd", packet)


def _close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-9) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


# ---------------------------------------------------------------------- pure: frames


def test_fdm_packet_of_a_level_vehicle_at_rest() -> None:
    cfg = _quiet(load_config(bs.PRESET_5INCH))
    w = _world(cfg)
    w.advance((0.0, 0.0, 0.0, 0.0), 50)
    p = _unpack(bs.fdm_packet(1.25, w))
    assert p[0] == 1.25
    assert _close(p[1:4], (0.0, 0.0, 0.0))
    assert _close(p[4:7], (0.0, 0.0, -G))  # specific force, FRD: up is -Z
    assert _close(p[7:11], (1.0, 0.0, 0.0, 0.0))  # vehicle nose north, level
    assert _close(p[11:17], (0.0,) * 6)
    assert p[17] == pytest.approx(101325.0)


@pytest.mark.parametrize(
    ("axis", "angle_deg", "expected"),
    [
        # project frames (Z up, angle_x/angle_y right-handed) -> Betaflight's NED/FRD
        ((1, 0, 0), 10.0, (math.cos(5 * DEG), math.sin(5 * DEG), 0.0, 0.0)),  # right roll
        ((0, 1, 0), 6.0, (math.cos(3 * DEG), 0.0, -math.sin(3 * DEG), 0.0)),  # nose down
        ((0, 0, 1), 30.0, (math.cos(15 * DEG), 0.0, 0.0, -math.sin(15 * DEG))),  # turn left
    ],
)
def test_quaternion_to_ned(axis: tuple[int, int, int], angle_deg: float, expected: Quat4) -> None:
    vehicle = from_axis_angle((float(axis[0]), float(axis[1]), float(axis[2])), angle_deg * DEG)
    plant_q = mul(vehicle, (bs.MOUNT_Q[0], 0.0, 0.0, -bs.MOUNT_Q[3]))
    assert _close(bs.ned_q(bs.vehicle_q(plant_q)), expected, 1e-12)


def test_vectors_to_frd() -> None:
    r2 = math.sqrt(0.5)
    # a rate about the vehicle's nose (between plant motors 1 and 2) is a roll rate
    assert _close(bs.flip(bs.to_vehicle((r2, r2, 0.0))), (1.0, 0.0, 0.0))
    # counter-clockwise seen from above (Z up) is a negative yaw rate in FRD
    assert _close(bs.flip(bs.to_vehicle((0.0, 0.0, 0.5))), (0.0, 0.0, -0.5))
    # the accelerometer at rest reads +1 g up: FRD specific force (0, 0, -1)
    assert _close(bs.flip(bs.to_vehicle((0.0, 0.0, 1.0))), (0.0, 0.0, -1.0))
    # world north-west-up -> NED
    assert bs.flip((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)


def test_start_heading_is_the_vehicle_heading() -> None:
    for h in (-135.0, 0.0, 30.0, 90.0):
        assert attitude_angles(bs.vehicle_q(bs.plant_q_for_heading(h)))[2] == pytest.approx(h)


def test_pressure_is_isa() -> None:
    from onboard.baro import pressure_pa

    assert pressure_pa(0.0) == 101325.0
    assert pressure_pa(100.0) == pytest.approx(100129.4, abs=0.5)


def test_motor_packet_order() -> None:
    # slots as pwmCompleteMotorUpdate fills them: [M2 FR, M3 RL, M4 FL, M1 RR]
    packet = struct.pack("<4f", 0.125, 0.25, 0.375, 0.5)
    # plant motor 1 = front right, 2 = front left, 3 = rear right, 4 = rear left
    assert bs.plant_motors(packet) == (0.125, 0.375, 0.5, 0.25)
    assert bs.plant_motors(struct.pack("<4f", -1.0, 2.0, 0.5, 0.5)) == (0.0, 0.5, 0.5, 1.0)
    assert bs.plant_motors(struct.pack("<4f", math.nan, 0.0, 0.0, 0.0)) is None
    assert bs.plant_motors(b"\x00" * 15) is None


def test_motor_positions_in_the_vehicle_frame() -> None:
    front_right, front_left, rear_right, rear_left = (
        bs.to_vehicle(v) for v in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (-1, 0, 0))
    )
    assert front_right[0] > 0 > front_right[1]
    assert front_left[0] > 0 and front_left[1] > 0
    assert rear_right[0] < 0 and rear_right[1] < 0
    assert rear_left[0] < 0 < rear_left[1]


# Betaflight's QUADX mixer (flight/mixer_init.c mixerQuadX), per Betaflight motor 1..4:
# throttle, roll, pitch, yaw. A positive roll/pitch/yaw PID sum asks for a right roll,
# a nose-down pitch and a counter-clockwise (seen from above) yaw: the mixer negates yaw
# unless yaw_motors_reversed (flight/mixer.c).
QUADX = (
    (1.0, -1.0, 1.0, -1.0),
    (1.0, -1.0, -1.0, 1.0),
    (1.0, 1.0, 1.0, 1.0),
    (1.0, 1.0, -1.0, -1.0),
)


@pytest.mark.parametrize(("axis", "sign"), [(1, 1.0), (2, 1.0), (3, -1.0)])
def test_betaflight_mixer_moves_the_plant_the_right_way(axis: int, sign: float) -> None:
    """Each QUADX mixer column, through the motor packet, turns the plant as Betaflight means.

    ``sign`` is the mixer's own sign for the axis: a positive PID sum on each axis must
    give a positive rate about Betaflight's FLU body axes and a positive project angle.
    """
    cfg = _quiet(load_config(bs.PRESET_5INCH))
    w = _world(cfg)
    w.on_ground = False
    w.pos = (0.0, 0.0, 10.0)
    hover = cfg.plant.hover_command
    bf = [hover + 0.05 * sign * QUADX[i][axis] for i in range(4)]  # Betaflight motors 1..4
    packet = struct.pack("<4f", bf[1], bf[2], bf[3], bf[0])  # [M2, M3, M4, M1]
    motors = bs.plant_motors(packet)
    assert motors is not None
    w.advance(motors, 100)
    roll_rate, pitch_rate, yaw_rate = bs.to_vehicle(w.omega)  # FLU, as Betaflight's gyro
    rates = {1: roll_rate, 2: pitch_rate, 3: yaw_rate}
    assert rates[axis] > 0.2  # rad/s after 0.1 s: the commanded axis moves
    for other, r in rates.items():
        if other != axis:
            assert abs(r) < 0.05 * abs(rates[axis])
    roll, pitch, heading = attitude_angles(bs.vehicle_q(w.q))
    # a right roll is angle_x > 0; nose down is angle_y > 0; CCW is heading > 0
    assert {1: roll, 2: pitch, 3: heading}[axis] > 0


def test_truth_record_fields() -> None:
    plant = bs.BetaflightPlant(load_config(bs.PRESET_5INCH), seed=3)
    rec = plant.truth(12.5)
    TruthRecord.model_validate(rec)
    assert rec["setpoint"] is None and rec["armed"] is False and rec["mono"] == 12.5
    assert rec["pos"] == [0.0, 0.0, 0.0] and rec["vel"] == [0.0, 0.0, 0.0]


def test_cli_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        quad_sim_main(["--fc", "betaflight"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        quad_sim_main(["--fc", "betaflight", "--sitl", "x", "--pty-link", str(tmp_path / "p")])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        quad_sim_main(["--sitl", "x", "--pty-link", str(tmp_path / "p")])
    assert exc.value.code == 2
    capsys.readouterr()
    missing = tmp_path / "no-such-sitl"
    assert quad_sim_main(["--fc", "betaflight", "--sitl", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "make betaflight-sitl" in err and err.count("\n") == 1


# ---------------------------------------------------------------------- with the SITL


def _msp_port_accepts() -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", bs.MSP_PORT)) == 0


@pytest.mark.timeout(900)
async def test_attitude_signs_read_back_over_msp() -> None:
    """The plant's attitude, as Betaflight reports it: MSP_ATTITUDE against the truth."""
    binary = sitl_binary()
    cfg = _quiet(load_config(bs.PRESET_5INCH))
    plant = bs.BetaflightPlant(cfg, seed=1)
    stop = asyncio.Event()
    ready = asyncio.Event()
    task = asyncio.create_task(
        bs.serve_betaflight(cfg, binary, plant=plant, stop=stop, on_ready=lambda _: ready.set())
    )
    try:
        done, _ = await asyncio.wait(
            {task, asyncio.create_task(ready.wait())},
            timeout=bs.LOCK_TIMEOUT_S + 60,
            return_when=asyncio.FIRST_COMPLETED,
        )
        assert ready.is_set(), task.result() if task in done else "not ready in time"
        msp = await MspClient.connect()
        cases = [
            ((1, 0, 0), 10.0, (10.0, 0.0, 0.0)),  # right roll
            ((0, 1, 0), 5.0, (0.0, 5.0, 0.0)),  # nose down: Betaflight pitch > 0
            ((0, 1, 0), -8.0, (0.0, -8.0, 0.0)),  # nose up
            ((0, 0, 1), 30.0, (0.0, 0.0, 330.0)),  # 30° counter-clockwise: compass 330
            ((0, 0, 1), -90.0, (0.0, 0.0, 90.0)),  # facing east
        ]
        unmount = (bs.MOUNT_Q[0], 0.0, 0.0, -bs.MOUNT_Q[3])
        for axis, angle, (roll, pitch, yaw) in cases:
            fa = (float(axis[0]), float(axis[1]), float(axis[2]))
            plant.world.q = mul(from_axis_angle(fa, angle * DEG), unmount)
            for _ in range(50):  # Betaflight takes the next FDM packet: poll until it has
                got = await msp.attitude()
                if abs(got[0] - roll) < 0.15 and abs(got[1] - pitch) < 0.15:
                    break
            assert got[0] == pytest.approx(roll, abs=0.15), (axis, angle, got)
            assert got[1] == pytest.approx(pitch, abs=0.15), (axis, angle, got)
            assert abs(wrap_deg(got[2] - yaw)) <= 1.0, (axis, angle, got)
        await msp.close()
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
    assert not _msp_port_accepts()


class _Pilot:
    """RC over MSP at 50 Hz on an absolute schedule, and a height hold on the true height.

    The hold is the test's scaffolding, not what is tested (Betaflight's attitude loop is):
    it reads the plant's own height and vertical speed from the truth log (flushed every
    0.2 s), as a pilot watching the vehicle would. On Betaflight's barometer (MSP_ALTITUDE
    at 25 Hz, differentiated: its vario stays 0 in this build) the hold became a limit
    cycle between its throttle limits once the plant's barometer model added noise.
    """

    RC_PERIOD_S = 0.02
    HOVER_US = 1364  # the 5-inch preset hovers at 36.4 % motor output
    # near hover 1 us of throttle is 0.054 m/s^2: w_n = 1.2 rad/s, damping ratio 0.8
    KP_US_PER_M = 25.0
    KD_US_PER_MPS = 35.0

    def __init__(self, msp: MspClient, truth: Path) -> None:
        self.msp = msp
        self.truth = truth
        # raw channel order AETR: roll, pitch, throttle, yaw, AUX1 (arm), AUX2 (angle)
        self.rc = [1500, 1500, 1000, 1500, 1000, 1800, 1500, 1500]
        self.height_sp: float | None = None
        self.height = 0.0
        self.vario = 0.0
        self.history: list[tuple[float, float, float, int]] = []
        self._offset = 0
        self._partial = b""

    def _read_truth(self) -> None:
        """The newest complete truth record's height and vertical speed (a small regular
        file, read where it was left)."""
        with self.truth.open("rb") as f:
            f.seek(self._offset)
            data = f.read()
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()
        for line in reversed(lines):
            if line.strip():
                r = json.loads(line)
                self.height, self.vario = float(r["pos"][2]), float(r["vel"][2])
                self.history.append((round(r["mono"], 2), self.height, self.vario, self.rc[2]))
                return

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        k = 0
        while True:
            k += 1
            await asyncio.sleep(max(0.0, start + k * self.RC_PERIOD_S - loop.time()))
            sp = self.height_sp
            if k % 5 == 0 and self.truth.exists():
                self._read_truth()
            if sp is not None:
                err = sp - self.height
                thr = self.HOVER_US + self.KP_US_PER_M * err - self.KD_US_PER_MPS * self.vario
                self.rc[2] = round(min(1500.0, max(1250.0, thr)))
            await self.msp.set_raw_rc(self.rc)


async def _settle(pilot: _Pilot, cond: Callable[[], bool], limit_s: float) -> None:
    """Until ``cond`` and a vertical speed under 0.3 m/s have held for 0.5 s (the
    pilot's true height, read at 10 Hz), within ``limit_s``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + limit_s
    held = 0
    while held < 5:
        assert loop.time() < end, ("not settled", pilot.history[-400::8])
        await asyncio.sleep(0.1)
        held = held + 1 if cond() and abs(pilot.vario) < 0.3 else 0


def _text(path: Path) -> str:
    """A small file's text (quad-sim's stderr, for a failure message)."""
    return path.read_text("utf-8", "replace")


@contextlib.asynccontextmanager
async def _quad_sim(truth: Path) -> AsyncIterator[asyncio.subprocess.Process]:
    log = truth.with_name("quad-sim.log")
    with log.open("wb") as stderr:
        async with _started(truth, stderr, log) as proc:
            yield proc


@contextlib.asynccontextmanager
async def _started(
    truth: Path, stderr: IO[bytes], log: Path
) -> AsyncIterator[asyncio.subprocess.Process]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "onboard.cli",
        "--fc",
        "betaflight",
        "--sitl",
        str(sitl_binary()),
        "--seed",
        "7",
        "--truth-log",
        str(truth),
        stdout=asyncio.subprocess.PIPE,
        stderr=stderr,
    )
    try:
        assert proc.stdout is not None
        line = await asyncio.wait_for(proc.stdout.readline(), bs.LOCK_TIMEOUT_S + 60)
        assert line == b"ready socket://127.0.0.1:5761\n", (line, _text(log))
        yield proc
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
            await asyncio.wait_for(proc.wait(), 30)


async def _wait_status(msp: MspClient, want: str, limit_s: float) -> list[str]:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + limit_s
    flags: list[str] = []
    while loop.time() < deadline:
        armed, flags = await msp.status()
        if (want == "armable" and not flags) or (want == "armed" and armed):
            return flags
        if want == "disarmed" and not armed:
            return flags
        await asyncio.sleep(0.1)
    raise AssertionError(f"Betaflight not {want} after {limit_s} s: {flags}")


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values))


@pytest.mark.timeout(900)
async def test_betaflight_flies_the_plant(tmp_path: Path) -> None:
    """Arm over MSP, take off, hold +5° roll and -5° pitch, turn right, land, disarm."""
    truth = tmp_path / "truth.jsonl"
    loop = asyncio.get_running_loop()
    marks: dict[str, float] = {}
    async with _quad_sim(truth) as proc:
        msp = await MspClient.connect()
        await msp.request(MSP_SET_MODE_RANGE, mode_range(0, 0, 0, 1700, 2100))  # ARM on AUX1
        await msp.request(MSP_SET_MODE_RANGE, mode_range(1, 1, 1, 1700, 2100))  # ANGLE on AUX2
        tuning = bytearray(await msp.request(MSP_RC_TUNING))
        tuning[0] = tuning[12] = 67  # roll/pitch rc_rate = srate: angle linear in the stick
        await msp.request(MSP_SET_RC_TUNING, bytes(tuning))
        pilot = _Pilot(msp, truth)
        rc_task = asyncio.create_task(pilot.run())
        try:
            await _wait_status(msp, "armable", 20.0)  # boot grace 5 s, calibration
            pilot.rc[4] = 2000
            await _wait_status(msp, "armed", 2.0)
            marks["armed"] = loop.time()
            pilot.height_sp = 1.5
            await asyncio.sleep(3.0)
            tilt_us = 1500 + round(500 * 5.0 / 60.0)  # angle_limit 60: 5.0°
            marks["roll"] = loop.time()
            pilot.rc[0] = tilt_us
            await asyncio.sleep(2.0)
            pilot.rc[0] = 1500
            marks["roll_end"] = loop.time()
            await asyncio.sleep(1.5)
            marks["pitch"] = loop.time()
            pilot.rc[1] = 3000 - tilt_us  # stick back: nose up
            await asyncio.sleep(2.0)
            pilot.rc[1] = 1500
            marks["pitch_end"] = loop.time()
            await asyncio.sleep(1.5)
            marks["yaw"] = loop.time()
            pilot.rc[3] = 1600  # yaw right
            await asyncio.sleep(1.5)
            pilot.rc[3] = 1500
            marks["yaw_end"] = loop.time()
            await asyncio.sleep(1.0)
            # down at 0.5 m/s to a 0.3 m hover, then below hover power until the barometer
            # has read the ground for 0.5 s, then cut. (Height setpoints below the ground
            # made this PD pilot brake a fast approach at its 1500 ceiling and climb away
            # to 5 m; a fixed-time descent left it 2-3 m up.)
            while (pilot.height_sp or 0.0) > 0.3:
                pilot.height_sp = max(0.3, (pilot.height_sp or 0.0) - 0.05)
                await asyncio.sleep(0.1)
            await _settle(pilot, lambda: abs(pilot.height - 0.3) < 0.2, 20.0)
            pilot.height_sp = None
            pilot.rc[2] = pilot.HOVER_US - 60  # ~0.9 of the hover thrust: a gentle sink
            await _settle(pilot, lambda: pilot.height < 0.1, 20.0)
            pilot.rc[2] = 1000
            await asyncio.sleep(0.5)
            pilot.rc[4] = 1000
            await _wait_status(msp, "disarmed", 2.0)
            marks["disarmed"] = loop.time()
        finally:
            rc_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await rc_task
            await msp.close()
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), 30) == 0
    assert not _msp_port_accepts()

    recs = [json.loads(x) for x in truth.read_text().splitlines()]
    assert len(recs) > 50 * 20
    for r in recs[::50]:
        TruthRecord.model_validate(r)

    def window(a: float, b: float) -> list[dict[str, object]]:
        return [r for r in recs if a <= float(str(r["mono"])) <= b]

    def angles(r: dict[str, object]) -> tuple[float, float, float]:
        q = r["true_q"]
        assert isinstance(q, list)
        return attitude_angles((q[0], q[1], q[2], q[3]))

    def height(r: dict[str, object]) -> float:
        pos = r["pos"]
        assert isinstance(pos, list)
        return float(pos[2])

    flight = window(marks["armed"], marks["disarmed"])
    assert max(height(r) for r in flight) > 1.0  # took off
    assert all(r["armed"] for r in window(marks["armed"] + 0.1, marks["disarmed"] - 0.6))
    settle = 0.7  # Betaflight's angle loop and RC smoothing: ~0.5 s to 90 %
    roll = window(marks["roll"] + settle, marks["roll_end"])
    assert _rms([angles(r)[0] - 5.0 for r in roll]) < 2.0
    assert _rms([angles(r)[1] for r in roll]) < 1.0  # about the right axis only
    pitch = window(marks["pitch"] + settle, marks["pitch_end"])
    assert _rms([angles(r)[1] + 5.0 for r in pitch]) < 2.0
    assert _rms([angles(r)[0] for r in pitch]) < 1.0
    print(  # the numbers docs/ONBOARD.md quotes (pytest -s)
        f"roll +5: rms err {_rms([angles(r)[0] - 5.0 for r in roll]):.2f}°,"
        f" pitch -5: rms err {_rms([angles(r)[1] + 5.0 for r in pitch]):.2f}°,"
        f" max height {max(height(r) for r in flight):.2f} m"
    )
    turn = window(marks["yaw"], marks["yaw_end"] + 0.5)
    # yaw stick right turns clockwise seen from above: the Z-up heading decreases
    assert wrap_deg(angles(turn[-1])[2] - angles(turn[0])[2]) < -15.0
    end = recs[-1]
    # landed, disarmed (the message: the height hold's last samples, baro height and throttle)
    assert height(end) == 0.0 and end["armed"] is False, pilot.history[-50::5]


@pytest.mark.timeout(900)
async def test_sitl_never_outlives_quad_sim(tmp_path: Path) -> None:
    """SIGKILL quad-sim: the watchdog sees its pipe close and takes the SITL down."""
    async with _quad_sim(tmp_path / "truth.jsonl") as proc:
        assert _msp_port_accepts()
        os.kill(proc.pid, signal.SIGKILL)
        await asyncio.wait_for(proc.wait(), 10)
        for _ in range(100):  # the SITL's listening socket goes with its process
            if not _msp_port_accepts():
                break
            await asyncio.sleep(0.05)
        assert not _msp_port_accepts(), "Betaflight SITL still running after quad-sim died"


@pytest.mark.timeout(900)
@pytest.mark.parametrize("bad", ["checks never run", "no MSP answer"])
async def test_a_boot_whose_arming_checks_never_run_is_restarted(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, bad: str
) -> None:
    """The boot check's restart path, with a real SITL: the first probe reports a bad boot
    (its arming checks never run, or its MSP never answers)."""
    binary = sitl_binary()
    real_probe = bs._probe
    calls = 0

    async def probe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        nonlocal calls
        calls += 1
        healthy = await real_probe(reader, writer)
        if calls == 1 and bad == "no MSP answer":
            raise MspTimeout(MspCmd.FC_VARIANT, "no reply")  # what the probe's client raises
        return healthy and calls > 1

    monkeypatch.setattr(bs, "_probe", probe)
    cfg = load_config(bs.PRESET_5INCH)
    stop = asyncio.Event()
    ready = asyncio.Event()
    task = asyncio.create_task(
        bs.serve_betaflight(cfg, binary, stop=stop, on_ready=lambda _: ready.set())
    )
    try:
        await asyncio.wait(
            {task, asyncio.create_task(ready.wait())},
            timeout=bs.LOCK_TIMEOUT_S + 60,
            return_when=asyncio.FIRST_COMPLETED,
        )
        assert ready.is_set()
        assert calls == 2
        assert "boot 1 of 3: no MSP answer, or its arming checks never ran" in caplog.text
        if bad == "no MSP answer":
            assert "no MSP answer on TCP 5761" in caplog.text
        msp = await MspClient.connect()  # the second SITL serves MSP
        armed, _flags = await msp.status()
        assert not armed
        await msp.close()
    finally:
        stop.set()
        await asyncio.wait_for(task, 30)
    assert not _msp_port_accepts()
