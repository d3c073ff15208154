"""A small loopback UDP peer that speaks the envelope and sessions like a relay, in front of
the real controller firmware.

It answers the v2 handshake (HELLO -> CHALLENGE, JOIN -> OK, or BUSY while ``busy``)
and then seals and opens with the session key. Every frame of the session goes to a real
:class:`onboard.firmware.FlightController` (the class ``quad-sim`` runs, served the same
way: ``FlightController.handle_frame`` at the controller's time), so arming, refusals,
LIST_CHECKER, LIST_PARAM and every answer are the firmware's own. Its control loop
(``step``) is not run: there is no plant, the vehicle stands on a bench.

Only for tests that need to see or shape exactly what the ground station sends
(cadence, refusal, SIGKILL); end-to-end tests use the real ``relay`` and ``quad-sim``.
The fault hooks are thin: drop replies (``answer``), send nothing (``mute``), BUSY,
the relay's state and serial flag, and a few controller faults injected through the
firmware's own state (``refuse_arm``: MPU6050 disabled; ``arm_delay_s``: a gyro
calibration; ``land_after_s`` and :meth:`FakePeer.self_disarm`: the controller disarms
itself as its watchdog or land detector would).
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

from onboard.firmware import FlightController
from shared.checker import Event
from shared.envelope import (
    HANDSHAKE_COUNTER,
    Direction,
    Opener,
    Session,
    datagram_counter,
    new_nonce,
    seal_handshake,
)
from shared.frame import Frame, FrameError, decode_frame, encode_frame
from shared.ids import Module, RelayState, SetpointFlag
from shared.messages import (
    Challenge,
    Hello,
    Join,
    JoinResponse,
    Message,
    RelayStatus,
    Setpoint,
    encode,
    from_frame,
)
from shared.schedule import Periodic

CLOCK_START_S = 1.5
"""The controller's clock when the peer starts: its boot (RESET at 0), the gyro
calibration (1 s) and an earlier flight (ARMED, DISARMED) lie before."""
STATUS_PERIOD_S = 0.5


@dataclass
class FakePeer(asyncio.DatagramProtocol):
    key: bytes
    serial_up: bool = True
    state: RelayState = RelayState.LINKED
    answer: bool = True
    """Send the controller's answers (False: every answer is lost on the way back)."""
    mute: bool = False
    """Send nothing at all (a dead downlink)."""
    setpoints: list[tuple[float, Setpoint]] = field(default_factory=list)
    requests: list[int] = field(default_factory=list)
    refuse_arm: bool = False
    """Never arm (ARM_REFUSED: the controller's MPU6050 is disabled)."""
    arm_delay_s: float = 0.0
    """The controller's gyro calibration restarts at the first ARM setpoint and lasts this
    long: ARM_REFUSED until it is over, then ARMED."""
    busy: bool = False
    """Answer every JOIN with BUSY (another ground station's session)."""
    land_after_s: float | None = None
    """Armed and getting FAILSAFE setpoints: the controller lands and disarms itself
    (LANDED_DISARMED) this long after the first one. None = never."""

    def __post_init__(self) -> None:
        self.k_open = Opener(self.key, Direction.UPLINK)
        self.session: Session | None = None
        self.challenges: dict[bytes, bytes] = {}
        self.handshakes: list[int] = []
        """Cmd of every handshake datagram received (HELLO, JOIN)."""
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self.got_setpoint = asyncio.Event()
        self.failsafe_count = 0
        self._t0 = asyncio.get_running_loop().time() - CLOCK_START_S
        self.fc = FlightController()
        """The real controller firmware behind this relay."""
        fc = self.fc
        fc.reset(0.0)
        # an earlier flight, already in the log when the ground station connects
        fc.on_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, int(SetpointFlag.ARM)), 1.01)
        fc.on_setpoint(Setpoint(0.0, 0.0, 0.0, 0.0, 0), 1.02)
        assert [e[2] for e in fc.checker.entries][-2:] == [Event.ARMED, Event.DISARMED]
        self._first_arm = True
        self._refusing = False
        self._failsafe_t: float | None = None

    def now(self) -> float:
        """The controller's clock (s), on the event loop's clock (virtual in lockstep)."""
        return asyncio.get_running_loop().time() - self._t0

    @property
    def armed(self) -> bool:
        return self.fc.armed

    def self_disarm(self, event: Event = Event.WATCHDOG_DISARMED) -> None:
        """The controller disarms itself now (``WATCHDOG_DISARMED``: after its watchdog
        fired; ``LANDED_DISARMED``: its land detector), through the firmware's own disarm
        (``_disarm``: motors off, the event logged), which its control loop would call."""
        t = self.now()
        if event == Event.WATCHDOG_DISARMED:
            self.fc.checker.log(t, Module.CONNECTION, Event.WATCHDOG_FIRED)
        self.fc._disarm(t, event)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def send(self, msg: Message, seq: int = 0) -> None:
        self._send_bytes(encode(msg, seq))

    def _send_bytes(self, data: bytes) -> None:
        if (
            self.transport is not None
            and self.peer is not None
            and self.session is not None
            and not self.mute
        ):
            self.transport.sendto(self.session.seal(data), self.peer)

    def _handshake(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            frame = decode_frame(self.k_open.open(data)[0])
            msg = from_frame(frame)
        except FrameError:
            return
        self.handshakes.append(frame.cmd)
        if self.mute or self.transport is None:
            return
        if isinstance(msg, Hello):
            nonce_r = new_nonce()
            self.challenges[nonce_r] = msg.nonce_g
            reply: Message = Challenge(msg.nonce_g, nonce_r)
        elif isinstance(msg, Join) and self.challenges.pop(msg.nonce_r, None) == msg.nonce_g:
            reply = JoinResponse(msg.nonce_g, msg.nonce_r, busy=self.busy)
        else:
            return
        self.transport.sendto(seal_handshake(self.key, Direction.DOWNLINK, encode(reply)), addr)
        if isinstance(reply, JoinResponse) and not reply.busy:
            assert isinstance(msg, Join)
            self.session = Session(self.key, msg.nonce_g, msg.nonce_r, Direction.UPLINK)
            self.peer = addr
            self.status()

    def status(self) -> None:
        self.send(
            RelayStatus(
                self.state,
                self.serial_up,
                int(asyncio.get_running_loop().time() * 1000) & 0xFFFFFFFF,
                failsafe_count=self.failsafe_count,
            )
        )

    def report(self, state: RelayState, failsafe_count: int | None = None) -> None:
        """Change the relay state (and failsafe count) and send a RELAY_STATUS at once."""
        self.state = state
        if failsafe_count is not None:
            self.failsafe_count = failsafe_count
        self.status()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if datagram_counter(data) == HANDSHAKE_COUNTER:
            self._handshake(data, addr)
            return
        if self.session is None:
            return
        frame_bytes = self.session.receive(data)
        if frame_bytes is None:
            return
        try:
            frame = decode_frame(frame_bytes)
            msg = from_frame(frame)
        except FrameError:
            return
        self.peer = addr
        if isinstance(msg, Setpoint):
            now = asyncio.get_running_loop().time()
            self.setpoints.append((now, msg))
            self._controller(frame, msg)
            self.got_setpoint.set()
            return
        self.requests.append(frame.cmd)
        reply = self.fc.handle_frame(frame, self.now())
        if reply is not None and self.answer:
            self._send_bytes(encode_frame(reply))

    def _controller(self, frame: Frame, sp: Setpoint) -> None:
        """One SETPOINT to the controller, with the fault hooks around it."""
        fc = self.fc
        t = self.now()
        if self.refuse_arm != self._refusing:
            self._refusing = self.refuse_arm
            fc.set_enabled(Module.MPU6050, not self.refuse_arm)
        if sp.armed and not fc.armed and self._first_arm:
            self._first_arm = False
            if self.arm_delay_s > 0:
                fc.mpu.gyro_cal_s = self.arm_delay_s
                fc.mpu.restart_calibration(t)
        fc.handle_frame(frame, t)
        if fc.armed and sp.failsafe and self.land_after_s is not None:
            if self._failsafe_t is None:
                self._failsafe_t = t
            elif t - self._failsafe_t >= self.land_after_s:
                self.self_disarm(Event.LANDED_DISARMED)


async def start_peer(key: bytes, **kw: object) -> tuple[FakePeer, asyncio.Task[None]]:
    """Bind a FakePeer on 127.0.0.1 (free port); the task sends RELAY_STATUS at 2 Hz."""
    loop = asyncio.get_running_loop()
    _, peer = await loop.create_datagram_endpoint(
        lambda: FakePeer(key, **kw),  # type: ignore[arg-type]
        local_addr=("127.0.0.1", 0),
    )

    def beat(_k: int) -> bool:
        if peer.peer is not None:
            peer.status()
        return True

    periodic = Periodic(STATUS_PERIOD_S, beat, offset_s=STATUS_PERIOD_S)
    return peer, asyncio.create_task(periodic.run(), name="fakepeer-status")
