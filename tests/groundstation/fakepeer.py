"""A small loopback UDP peer that speaks the envelope and sessions like a relay + controller.

It answers the v2 handshake (HELLO -> CHALLENGE, JOIN -> OK, or BUSY while ``busy``)
and then seals and opens with the session key.

Only for tests that need to see or shape exactly what the ground station sends
(cadence, refusal, SIGKILL); end-to-end tests use the real ``relay`` and ``quad-sim``.

It models the controller's arming as far as LIST_CHECKER shows it: an ARM setpoint
with power < 0.05 arms (ARMED), unless ``refuse_arm`` or within ``arm_delay_s`` of the
first ARM setpoint (ARM_REFUSED once per refused streak); ARM clear disarms (DISARMED).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

from onboard.checker import Event
from shared.envelope import (
    HANDSHAKE_COUNTER,
    Direction,
    Opener,
    Session,
    datagram_counter,
    new_nonce,
    seal_handshake,
)
from shared.frame import FrameError, decode_frame
from shared.ids import Cmd, Module, ParamType, RelayState, SetpointFlag
from shared.messages import (
    Challenge,
    CheckerEntry,
    CurrOutputResponse,
    Hello,
    Join,
    JoinResponse,
    ListCheckerResponse,
    ListParamResponse,
    MeasurementResponse,
    Message,
    ParamInfo,
    RelayStatus,
    Setpoint,
    encode,
    from_frame,
)


@dataclass
class FakePeer(asyncio.DatagramProtocol):
    key: bytes
    serial_up: bool = True
    state: RelayState = RelayState.LINKED
    answer: bool = True
    mute: bool = False
    """Send nothing at all (a dead downlink)."""
    connection: dict[str, float] = field(
        default_factory=lambda: {"failsafe_power": 0.3, "failsafe_duration": 10.0}
    )
    """The controller's CONNECTION parameters (LIST_PARAM answers; the defaults match)."""
    setpoints: list[tuple[float, Setpoint]] = field(default_factory=list)
    requests: list[int] = field(default_factory=list)
    refuse_arm: bool = False
    """Never arm (ARM_REFUSED), like a controller with a module disabled."""
    arm_delay_s: float = 0.0
    """Refuse ARM for this long after the first ARM setpoint (a gyro calibration)."""
    checker: list[CheckerEntry] = field(
        default_factory=lambda: [
            CheckerEntry(0, int(Module.CONNECTION), int(Event.RESET)),
            CheckerEntry(10, int(Module.ATTITUDE_CTRL), int(Event.ARMED)),  # an earlier flight
            CheckerEntry(20, int(Module.ATTITUDE_CTRL), int(Event.DISARMED)),
        ]
    )
    armed: bool = False
    busy: bool = False
    """Answer every JOIN with BUSY (another ground station's session)."""
    land_after_s: float | None = None
    """Armed and getting FAILSAFE setpoints: lands and disarms itself (LANDED_DISARMED) this
    long after the first one, like a controller that lands itself. None = never."""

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
        self._first_arm: float | None = None
        self._refusing = False
        self._failsafe_t: float | None = None
        self._t0 = time.monotonic() - 1.0  # the log's times are after the entries above

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    def send(self, msg: Message, seq: int = 0) -> None:
        if (
            self.transport is not None
            and self.peer is not None
            and self.session is not None
            and not self.mute
        ):
            self.transport.sendto(self.session.seal(encode(msg, seq)), self.peer)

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
                int(time.monotonic() * 1000) & 0xFFFFFFFF,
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
            self._arming(now, msg)
            self.got_setpoint.set()
            return
        self.requests.append(frame.cmd)
        if not self.answer:
            return
        if frame.cmd == Cmd.REQUEST_MEASUREMENT:
            mod = frame.args[0]
            vals = (1.0, 0.0, 0.0, 0.0) if mod == Module.IMU_HORIZON else (0.0,) * 6
            self.send(MeasurementResponse(mod, vals), frame.seq)
        elif frame.cmd == Cmd.LIST_CHECKER:
            self.send(ListCheckerResponse(tuple(self.checker[-64:])), frame.seq)
        elif frame.cmd == Cmd.CURR_OUTPUT:
            self.send(CurrOutputResponse((0.1, 0.2, 0.3, 0.4)), frame.seq)
        elif frame.cmd == Cmd.LIST_PARAM:
            first = frame.args[1] if len(frame.args) > 1 else 0
            params = [
                ParamInfo(i, ParamType.F32, v, name)
                for i, (name, v) in enumerate(self.connection.items())
                if frame.args[0] == Module.CONNECTION and i >= first
            ]
            self.send(ListParamResponse(tuple(params)), frame.seq)

    def _log(self, event: Event) -> None:
        ms = int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF
        mod = Module.CONNECTION if event == Event.RESET else Module.ATTITUDE_CTRL
        self.checker.append(CheckerEntry(ms, int(mod), int(event)))

    def _arming(self, now: float, sp: Setpoint) -> None:
        arm = bool(sp.flags & SetpointFlag.ARM)
        if not arm:
            self._refusing = False
            if self.armed:
                self.armed = False
                self._log(Event.DISARMED)
            return
        if self.armed:
            if sp.flags & SetpointFlag.FAILSAFE and self.land_after_s is not None:
                if self._failsafe_t is None:
                    self._failsafe_t = now
                elif now - self._failsafe_t >= self.land_after_s:
                    self.armed = False
                    self._log(Event.LANDED_DISARMED)
            return
        if self._first_arm is None:
            self._first_arm = now
        if self.refuse_arm or sp.power >= 0.05 or now - self._first_arm < self.arm_delay_s:
            if not self._refusing:
                self._refusing = True
                self._log(Event.ARM_REFUSED)
            return
        self._refusing = False
        self.armed = True
        self._log(Event.ARMED)


async def start_peer(key: bytes, **kw: object) -> tuple[FakePeer, asyncio.Task[None]]:
    """Bind a FakePeer on 127.0.0.1 (free port); the task sends RELAY_STATUS at 2 Hz."""
    loop = asyncio.get_running_loop()
    _, peer = await loop.create_datagram_endpoint(
        lambda: FakePeer(key, **kw),  # type: ignore[arg-type]
        local_addr=("127.0.0.1", 0),
    )

    async def beat() -> None:
        start = loop.time()
        k = 0
        while True:
            k += 1
            await asyncio.sleep(max(0.0, start + k * 0.5 - loop.time()))
            if peer.peer is not None:
                peer.status()

    return peer, asyncio.create_task(beat())
