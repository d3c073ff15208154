"""pymavlink as the ground control station, over real UDP, against the real programs.

One rig for the module: ``groundstation mavlink udpout:127.0.0.1:PORT --sim`` (quad-sim
and a real relay behind it, as subprocesses) and a pymavlink ``mavutil`` connection on
``udpin:127.0.0.1:PORT``, MAVLink 2, as QGroundControl or MAVProxy would sit there. The
tests run in order on that one vehicle (about 25 s on the shared machine); the last
one flies it from MANUAL_CONTROL, lets the sticks go silent, and checks the simulator's
truth log after the ground station stopped. One more process: ``fly --mavlink``, where
the table flies and MAVLink may only watch and disarm.

pymavlink's connections are blocking: every wait here is a ``recv_match`` with a timeout
(events, not sleeps), the test being the GCS.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from groundstation.mavlink_translate import MAV_CMD_COMPONENT_ARM_DISARM
from groundstation.simstack import free_udp_port
from onboard.firmware import module_tunables

from .helpers import GS, write_table

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: a MAVLink 2 GCS
mavutil = pytest.importorskip("pymavlink.mavutil")

ARM_DISARM = MAV_CMD_COMPONENT_ARM_DISARM
DENIED = mavutil.mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavutil.mavlink.MAV_RESULT_UNSUPPORTED
IN_PROGRESS = mavutil.mavlink.MAV_RESULT_IN_PROGRESS
ACCEPTED = mavutil.mavlink.MAV_RESULT_ACCEPTED


@dataclass
class Gcs:
    """The test's ground control station: a pymavlink connection on udpin."""

    conn: Any
    texts: list[str] = field(default_factory=list)
    """STATUSTEXTs, MAVLink 2 chunks put together (as QGroundControl does)."""
    chunks: dict[int, str] = field(default_factory=dict)
    heartbeats: list[tuple[float, Any]] = field(default_factory=list)

    def _note(self, msg: Any) -> None:
        if msg.get_type() == "STATUSTEXT":
            if msg.id == 0:
                self.texts.append(msg.text)
            else:
                text = self.chunks.pop(msg.id, "") + msg.text
                if len(msg.text) < 50:
                    self.texts.append(text)
                else:
                    self.chunks[msg.id] = text
        elif msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
            self.heartbeats.append((time.monotonic(), msg))

    def recv(
        self,
        types: list[str],
        timeout_s: float,
        pred: Callable[[Any], bool] = lambda _m: True,
        sticks: tuple[float, float] | None = None,
    ) -> Any:
        """The first message of ``types`` for which ``pred`` holds; MANUAL_CONTROL
        (thrust, roll stick) at 20 Hz meanwhile when ``sticks`` is given."""
        deadline = time.monotonic() + timeout_s
        want = [*types, "STATUSTEXT", "HEARTBEAT"]
        while (left := deadline - time.monotonic()) > 0:
            if sticks is not None:
                self.stick(*sticks)
            msg = self.conn.recv_match(
                type=want, blocking=True, timeout=min(left, 0.05 if sticks else 0.5)
            )
            if msg is None:
                continue
            self._note(msg)
            if msg.get_type() in types and pred(msg):
                return msg
        raise AssertionError(f"no {types} within {timeout_s} s; texts: {self.texts[-5:]}")

    def said(
        self, pred: Callable[[str], bool], timeout_s: float, sticks: Any = None, since: int = 0
    ) -> str:
        """A whole STATUSTEXT (chunks put together) for which ``pred`` holds, among those
        from index ``since`` on (one that came in while waiting for something else counts)."""
        found = [t for t in self.texts[since:] if pred(t)]
        if not found:
            self.recv(
                ["HEARTBEAT", "STATUSTEXT"], timeout_s, lambda _m: self._has(pred, since), sticks
            )
            found = [t for t in self.texts[since:] if pred(t)]
        return found[0]

    def _has(self, pred: Callable[[str], bool], since: int) -> bool:
        return any(pred(t) for t in self.texts[since:])

    def stick(self, z: float, y: float = 0.0) -> None:
        self.conn.mav.manual_control_send(1, 0, round(y * 1000), round(z * 1000), 0, 0)

    def command(self, command: int, p1: float) -> None:
        self.conn.mav.command_long_send(1, 1, command, 0, p1, 0, 0, 0, 0, 0, 0)

    def ack(self, sticks: tuple[float, float] = (0.0, 0.0), final: bool = True) -> Any:
        return self.recv(
            ["COMMAND_ACK"], 8.0, lambda m: not final or m.result != IN_PROGRESS, sticks
        )

    def state(self) -> tuple[int, bool]:
        """(system_status, armed) of the next heartbeat."""
        hb = self.recv(["HEARTBEAT"], 3.0, lambda m: m.get_srcSystem() == 1)
        return hb.system_status, bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass
class Rig:
    proc: subprocess.Popen[bytes]
    gcs: Gcs
    logs: Path
    err: Path
    rc: int | None = None

    def stop(self) -> int:
        if self.rc is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.rc = self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.rc = self.proc.wait(10)
            self.gcs.conn.close()
        return self.rc


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    tmp = tmp_path_factory.mktemp("mavlink")
    logs = tmp / "logs"
    port = free_udp_port()
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190
    )
    err = tmp / "stderr.txt"
    with err.open("wb") as f:
        proc = subprocess.Popen(
            [GS, "mavlink", f"udpout:127.0.0.1:{port}", "--sim", "--log", str(logs), "--no-plot"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=f,
            env=dict(os.environ, TMPDIR=str(tmp)),
        )
    r = Rig(proc, Gcs(conn), logs, err)
    try:
        r.gcs.recv(["HEARTBEAT"], 30.0, lambda m: m.get_srcSystem() == 1)
        yield r
    finally:
        r.stop()


def test_heartbeat_at_1_hz_and_attitude_at_the_telemetry_rate(rig: Rig) -> None:
    gcs = rig.gcs
    first = gcs.recv(["HEARTBEAT"], 3.0, lambda m: m.get_srcSystem() == 1)
    assert first.get_msgbuf()[0] == 0xFD, "MAVLink 2"
    assert (first.type, first.autopilot) == (
        mavutil.mavlink.MAV_TYPE_QUADROTOR,
        mavutil.mavlink.MAV_AUTOPILOT_GENERIC,
    )
    assert (first.get_srcSystem(), first.get_srcComponent()) == (1, 1)
    assert first.system_status == mavutil.mavlink.MAV_STATE_STANDBY
    t0, n_hb = time.monotonic(), len(gcs.heartbeats)
    atts: list[Any] = []
    quats: list[Any] = []
    while time.monotonic() - t0 < 3.2:
        msg = gcs.recv(["ATTITUDE", "ATTITUDE_QUATERNION"], 3.0)
        (atts if msg.get_type() == "ATTITUDE" else quats).append(msg)
    beats = [t for t, _ in gcs.heartbeats[n_hb:]]
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert len(beats) >= 3 and all(0.6 < g < 1.4 for g in gaps), gaps
    assert len(atts) / 3.2 >= 6.0, f"ATTITUDE at {len(atts) / 3.2:.1f} Hz (telemetry: 10 Hz)"
    assert len(quats) >= len(atts) - 2
    q = quats[-1]
    assert math.isclose(math.hypot(q.q1, q.q2, q.q3, q.q4), 1.0, abs_tol=1e-3)
    assert abs(atts[-1].roll) < 0.05 and abs(atts[-1].pitch) < 0.05  # on the ground, level


def test_the_whole_parameter_list(rig: Rig) -> None:
    gcs = rig.gcs
    gcs.conn.mav.param_request_list_send(1, 1)
    got: dict[int, Any] = {}
    count = None
    while count is None or len(got) < count:
        msg = gcs.recv(["PARAM_VALUE"], 10.0)
        got[msg.param_index] = msg
        count = msg.param_count
    expected = sum(len(rows) for rows in module_tunables().values())
    assert count == expected and sorted(got) == list(range(count))
    names = {m.param_id: m.param_value for m in got.values()}
    assert len(names) == count  # one name each
    assert names["ATC_ANGLE_KP"] == pytest.approx(10.0) and "CON_FS_DURATION" in names
    assert all(m.param_type == mavutil.mavlink.MAV_PARAM_TYPE_REAL32 for m in got.values())


def test_one_parameter_set_end_to_end_and_read_back(rig: Rig) -> None:
    gcs = rig.gcs
    gcs.conn.mav.param_set_send(1, 1, b"ATC_ANGLE_KP", 7.5, 9)
    v = gcs.recv(["PARAM_VALUE"], 10.0, lambda m: m.param_id == "ATC_ANGLE_KP")
    assert v.param_value == pytest.approx(7.5)
    # read back: a fresh LIST_PARAM from quad-sim, by name and by index
    gcs.conn.mav.param_request_read_send(1, 1, b"ATC_ANGLE_KP", -1)
    v2 = gcs.recv(["PARAM_VALUE"], 10.0, lambda m: m.param_id == "ATC_ANGLE_KP")
    assert v2.param_value == pytest.approx(7.5)
    gcs.conn.mav.param_request_read_send(1, 1, b"", v.param_index)
    v3 = gcs.recv(["PARAM_VALUE"], 10.0, lambda m: m.param_index == v.param_index)
    assert v3.param_id == "ATC_ANGLE_KP" and v3.param_value == pytest.approx(7.5)
    assert any("angle_kp (ATC_ANGLE_KP): 10 -> 7.5" in t for t in gcs.texts), gcs.texts
    # the range check of `groundstation param set`: refused, the value actually there sent
    gcs.conn.mav.param_set_send(1, 1, b"ATC_ANGLE_KP", 1000.0, 9)
    v4 = gcs.recv(["PARAM_VALUE"], 10.0, lambda m: m.param_id == "ATC_ANGLE_KP")
    assert v4.param_value == pytest.approx(7.5)
    assert any("ATC_ANGLE_KP not set" in t for t in gcs.texts), gcs.texts
    gcs.conn.mav.param_set_send(1, 1, b"ATC_ANGLE_KP", 10.0, 9)
    v5 = gcs.recv(["PARAM_VALUE"], 10.0, lambda m: m.param_id == "ATC_ANGLE_KP")
    assert v5.param_value == pytest.approx(10.0)


def test_arm_refused_above_zero_power(rig: Rig) -> None:
    gcs = rig.gcs
    gcs.recv(["HEARTBEAT"], 2.0, sticks=(0.5, 0.0))  # thrust at half for a while
    mark = len(gcs.texts)
    gcs.command(ARM_DISARM, 1)
    ack = gcs.ack(sticks=(0.5, 0.0))
    assert ack.command == ARM_DISARM and ack.result == DENIED
    gcs.said(lambda t: "power is not at zero" in t, 3.0, (0.5, 0.0), mark)
    assert gcs.state() == (mavutil.mavlink.MAV_STATE_STANDBY, False)


def test_arm_and_disarm_accepted_at_zero_power(rig: Rig) -> None:
    gcs = rig.gcs
    gcs.recv(["HEARTBEAT"], 2.0, sticks=(0.0, 0.0))
    gcs.command(ARM_DISARM, 1)
    assert gcs.ack(final=False).result == IN_PROGRESS  # the controller confirms: ARMED
    assert gcs.ack().result == ACCEPTED
    hb = gcs.recv(["HEARTBEAT"], 3.0, lambda m: m.base_mode & 128, (0.0, 0.0))
    assert hb.system_status == mavutil.mavlink.MAV_STATE_ACTIVE
    gcs.command(ARM_DISARM, 0)
    assert gcs.ack().result == ACCEPTED
    gcs.recv(["HEARTBEAT"], 3.0, lambda m: not m.base_mode & 128, (0.0, 0.0))
    gcs.command(mavutil.mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
    ack = gcs.recv(["COMMAND_ACK"], 3.0)
    assert ack.result == UNSUPPORTED


def test_manual_control_tilts_the_vehicle_and_its_silence_holds_then_lands_it(rig: Rig) -> None:
    gcs = rig.gcs
    gcs.recv(["HEARTBEAT"], 2.0, sticks=(0.0, 0.0))
    mark = len(gcs.texts)
    gcs.command(ARM_DISARM, 1)
    assert gcs.ack().result == ACCEPTED
    # climb (hover is about 50 % power: thrust 70 % is 55 %) to 0.3 m of the controller's
    # own height (VFR_HUD), then roll right on the stick at a little below hover, so that
    # the hold and the landing that follow start low (the descent is 1 m/s)
    gcs.recv(["VFR_HUD"], 15.0, lambda m: m.alt > 0.3, (0.70, 0.0))
    rolls: list[float] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.2:
        rolls.append(gcs.recv(["ATTITUDE"], 2.0, sticks=(0.63, 0.7)).roll)
    assert max(rolls) > math.radians(6.0), [round(math.degrees(r), 1) for r in rolls]
    # silence: hold (CRITICAL), then land (EMERGENCY), then the controller disarms itself
    gcs.said(lambda t: t.startswith("mavlink_hold"), 3.0, since=mark)
    assert gcs.state()[0] == mavutil.mavlink.MAV_STATE_CRITICAL
    gcs.said(lambda t: t.startswith("mavlink_land"), 3.0, since=mark)
    assert gcs.state() == (mavutil.mavlink.MAV_STATE_EMERGENCY, True)
    gcs.said(lambda t: "LANDED_DISARMED" in t, 30.0, since=mark)
    gcs.recv(["HEARTBEAT"], 3.0, lambda m: not m.base_mode & 128)
    assert rig.stop() == 0, rig.err.read_text()
    # the simulator's truth log: it tilted as ATTITUDE said, levelled, and is down, disarmed
    (truth,) = rig.logs.glob("*-mavlink-truth.jsonl")
    recs = [json.loads(x) for x in truth.read_text().splitlines() if x.strip()]
    armed = [r for r in recs if r["armed"]]
    true_x = max(r["true_angles"][0] for r in armed)
    est_x = max(r["est_angles"][0] for r in armed)
    assert abs(math.degrees(max(rolls)) - est_x) < 2.0, (math.degrees(max(rolls)), est_x)
    assert abs(math.degrees(max(rolls)) - true_x) < 3.0, (math.degrees(max(rolls)), true_x)
    assert max(r["position"][2] for r in recs) > 0.5
    last = recs[-1]
    assert not last["armed"] and last["position"][2] < 0.3
    assert abs(last["true_angles"][0]) < 3.0
    assert not any(r["armed"] for r in recs[recs.index(armed[-1]) + 1 :])


def test_fly_with_mavlink_the_table_flies_and_the_gcs_may_only_disarm(tmp_path: Path) -> None:
    table = write_table(tmp_path / "t.csv", "30,0,0,0,20\n")
    port = free_udp_port()
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190
    )
    err = tmp_path / "stderr.txt"
    with err.open("wb") as f:
        proc = subprocess.Popen(
            [
                *(GS, "fly", str(table), "--sim", "--mavlink", f"udpout:127.0.0.1:{port}"),
                *("--log", str(tmp_path), "--no-plot"),
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=f,
            env=dict(os.environ, TMPDIR=str(tmp_path)),
        )
    gcs = Gcs(conn)
    try:
        gcs.said(lambda t: t.startswith("armed"), 30.0)
        gcs.stick(0.0)
        gcs.command(ARM_DISARM, 1)
        assert gcs.ack().result == DENIED  # the table has control
        gcs.said(lambda t: "the table flies" in t, 3.0)
        gcs.command(ARM_DISARM, 0)
        assert gcs.ack().result == ACCEPTED  # at once, always
        assert proc.wait(30) == 1  # the table ended: aborted by the GCS's DISARM
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        conn.close()
    text = err.read_text()
    assert "mavlink: udpout:127.0.0.1" in text and "the table flies" in text
    assert "flight aborted (MAVLink DISARM from system 255)" in text


def test_joystick_with_mavlink_the_keyboard_flies_and_the_gcs_may_only_disarm(
    tmp_path: Path,
) -> None:
    port = free_udp_port()
    conn = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190
    )
    err = tmp_path / "stderr.txt"
    logs = tmp_path / "logs"
    with err.open("wb") as f:
        proc = subprocess.Popen(
            [
                *(GS, "joystick", "--keyboard", "--sim", "--mavlink", f"udpout:127.0.0.1:{port}"),
                *("--log", str(logs), "--no-plot"),
            ],
            stdin=subprocess.PIPE,  # keys through a pipe (the keyboard pilot reads one)
            stdout=subprocess.DEVNULL,
            stderr=f,
            env=dict(os.environ, TMPDIR=str(tmp_path)),
        )
    assert proc.stdin is not None
    gcs = Gcs(conn)
    try:
        gcs.recv(["HEARTBEAT"], 30.0, lambda m: m.get_srcSystem() == 1)
        gcs.command(ARM_DISARM, 1)
        assert gcs.ack(sticks=(0.0, 0.0)).result == DENIED  # the keyboard has control
        gcs.said(lambda t: t.startswith("mavlink_ignored"), 3.0, (0.0, 0.0))
        proc.stdin.write(b"t")  # arm from the keyboard
        proc.stdin.flush()
        gcs.said(lambda t: t.startswith("armed"), 10.0)
        proc.stdin.write(b"wwwwwwww")  # 20 % power: DISARM still at once
        proc.stdin.flush()
        gcs.recv(["VFR_HUD"], 5.0, lambda m: m.throttle >= 15)
        gcs.command(ARM_DISARM, 0)
        assert gcs.ack().result == ACCEPTED
        gcs.recv(["HEARTBEAT"], 3.0, lambda m: not m.base_mode & 128)
        proc.stdin.close()  # end of input, disarmed: the session ends
        assert proc.wait(30) == 0, err.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        conn.close()
    assert "the ground station's pilot flies" in err.read_text()
    (log,) = logs.glob("*-joystick.jsonl")
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    (kill,) = [r for r in recs if r.get("name") == "kill"]
    assert kill["detail"] == "MAVLink DISARM from system 255"
    after = [r for r in recs if r["type"] == "setpoint" and r["t"] > kill["t"]]
    assert after and all(r["flags"] == 0 for r in after), "nothing armed after the disarm"


def test_a_busy_port_or_a_bad_url_is_one_line_before_anything_starts(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        r = subprocess.run(
            [GS, "mavlink", f"udpin:127.0.0.1:{port}", "--sim", "--log", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=30,
            env=dict(os.environ, TMPDIR=str(tmp_path)),
            check=False,
        )
    assert r.returncode == 2, r.stderr
    (line,) = r.stderr.splitlines()
    assert line.startswith(f"groundstation: --mavlink udpin:127.0.0.1:{port}: cannot open")
    assert not list(tmp_path.glob("quadlink-sim-*")) and not list(tmp_path.glob("*.jsonl"))
    r = subprocess.run(
        [GS, "fly", "tables/square.csv", "--sim", "--mavlink", "tcp:127.0.0.1:5760"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert r.returncode == 2 and "give udpout:HOST:PORT" in r.stderr


class AsyncGcs(asyncio.DatagramProtocol):
    """A GCS on the event loop (pymavlink as its codec) for tests beside an in-process peer."""

    def __init__(self) -> None:
        from groundstation.mavlink_translate import MavCodec

        self.codec = MavCodec(255, 190)
        self.m = self.codec.m
        self.inbox: asyncio.Queue[Any] = asyncio.Queue()
        self.addr: tuple[Any, ...] | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.texts: list[str] = []
        self._chunks: dict[int, str] = {}

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.addr = addr
        for msg in self.codec.decode(data):
            if msg.get_type() == "STATUSTEXT":
                text = self._chunks.pop(msg.id, "") + msg.text
                if msg.id and len(msg.text) == 50:
                    self._chunks[msg.id] = text
                else:
                    self.texts.append(text)
            self.inbox.put_nowait(msg)

    def send(self, msg: Any) -> None:
        if self.transport is not None and self.addr is not None:
            self.transport.sendto(self.codec.encode(msg), self.addr)

    async def recv(self, kind: str, pred: Callable[[Any], bool], timeout_s: float) -> Any:
        async with asyncio.timeout(timeout_s):
            while True:
                msg = await self.inbox.get()
                if msg.get_type() == kind and pred(msg):
                    return msg


async def test_the_controllers_refusal_and_a_relay_failsafe_deny_arm(tmp_path: Path) -> None:
    from shared.envelope import read_key_file, write_key_file
    from shared.ids import RelayState, SetpointFlag
    from shared.schedule import Periodic

    from .fakepeer import start_peer

    keyfile = tmp_path / "k.key"
    write_key_file(keyfile)
    peer, beat = await start_peer(read_key_file(keyfile))
    peer.refuse_arm = True  # the firmware's ARM_REFUSED (a module disabled), never ARMED
    loop = asyncio.get_running_loop()
    port = free_udp_port()
    transport, gcs = await loop.create_datagram_endpoint(AsyncGcs, local_addr=("127.0.0.1", port))
    m = gcs.m
    proc = await asyncio.create_subprocess_exec(
        *(GS, "mavlink", f"udpout:127.0.0.1:{port}", "--relay", f"127.0.0.1:{peer.port}"),
        *("--key", str(keyfile), "--log", str(tmp_path), "--no-plot"),
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.PIPE,
    )

    def sticks(_k: int) -> bool:
        gcs.send(m.MAVLink_manual_control_message(1, 0, 0, 0, 0, 0))
        return True

    stick_task = asyncio.create_task(Periodic(0.05, sticks).run(), name="gcs-sticks")
    try:
        sticks_seen = lambda _m: any(t.startswith("device_added") for t in gcs.texts)  # noqa: E731
        await gcs.recv("HEARTBEAT", sticks_seen, 30)  # (texts are kept whatever recv skips)
        gcs.send(m.MAVLink_command_long_message(1, 1, ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert (await gcs.recv("COMMAND_ACK", lambda _m: True, 5)).result == IN_PROGRESS
        ack = await gcs.recv("COMMAND_ACK", lambda _m: True, 10)  # the 3 s arm check
        assert ack.result == DENIED
        assert any("controller refused to arm (ARM_REFUSED)" in t for t in gcs.texts), gcs.texts
        # a relay in FAILSAFE: denied at once, the heartbeat says EMERGENCY
        peer.refuse_arm = False
        peer.report(RelayState.FAILSAFE)
        await gcs.recv("HEARTBEAT", lambda h: h.system_status == m.MAV_STATE_EMERGENCY, 5)
        gcs.send(m.MAVLink_command_long_message(1, 1, ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert (await gcs.recv("COMMAND_ACK", lambda _m: True, 5)).result == DENIED
        said = lambda _m: any("relay is in FAILSAFE" in t for t in gcs.texts)  # noqa: E731
        await gcs.recv("STATUSTEXT", said, 5)  # why, right after the ACK
    finally:
        stick_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await stick_task
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(proc.communicate(), 20)
            except TimeoutError:
                proc.kill()
                await proc.wait()
        transport.close()
        beat.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await beat
        if peer.transport is not None:
            peer.transport.close()
    arm = int(SetpointFlag.ARM)
    assert not [sp for _, sp in peer.setpoints if sp.flags & arm and sp.power > 0]
