"""``relay doctor``: the preflight run on the Pi before a flight (docs/DEPLOY.md).

One line per check, in the order a fault is found on the bench::

    ok    key: /etc/quadlink/relay.key (32 bytes, mode 0600)
    ok    serial: /dev/quadlink-fc -> /dev/ttyACM0 (the udev name), read/write
    ok    controller: Betaflight 4.6.0, MSP API 1.47, board SITL
    FAIL  fc-setup: receiver SERIAL: not MSP (run relay fc-setup --serial ...)
    ...

``FAIL`` is a blocker (exit 1), ``warn`` is worth reading (exit 0), ``skip`` a check that
an earlier blocker made pointless. It uses the relay's own settings (``--config``, the
environment, the options), and needs what the running relay holds: the serial device and
the listen port (stop the relay first: ``systemctl stop quadlink-relay``).

Checks:

* **key**: the key file reads (64 hex characters, mode 0600, :func:`read_key_file`);
* **serial**: the device exists, is a character device the user may read and write,
  and is the udev rule's stable name (a symlink; a kernel name like ttyACM0 may change
  after a replug); a ``socket://`` URL is a bench/SITL link, not checked;
* **controller**: quadlink: LIST_SUPPORTED over the Connection protocol answers (the
  controller's modules); Betaflight: MSP API version, firmware, board (MSP only);
* **fc-setup** (Betaflight): each setting ``relay fc-setup`` makes is in place
  (:func:`relay.fc_setup.verify`), the failsafe ones against the relay's settings;
* **arming** (Betaflight): Betaflight's arming-disable flags now, after a second of the
  relay's own safe RC frame (sticks centred, throttle low, arm switch low), streamed
  until no flag is left or for :data:`TRANSIENT_WAIT_S` (so RXLOSS then means RC over
  MSP does not arrive). BOOTGRACE and CALIB left at the end only warn (they clear by
  themselves);
* **listen**: the listen address can be bound (in use: a relay is still running);
* **peer** (dial mode): a RELAY_STATUS sealed with the key goes to the peer (the ground
  station or the reflector) from the listen port, as the relay sends it; a HELLO back
  within :data:`PEER_WAIT_S` means the ground station answers.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import errno
import os
import socket
import stat
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from relay.betaflight import MIN_API
from relay.config import RelayConfig
from relay.fc_setup import SetupError, SetupOptions, msp_connection, verify
from relay.rc_map import channels
from relay.serial_link import SerialLink
from shared.envelope import (
    Direction,
    KeyFileError,
    open_datagram,
    read_key_file,
    seal_handshake,
)
from shared.frame import Frame, FrameError, encode_frame
from shared.ids import RelayState
from shared.messages import (
    Hello,
    ListSupported,
    ListSupportedResponse,
    RelayStatus,
    decode,
    encode,
    from_frame,
    to_frame,
)
from shared.msp import MspCmd, MspFailure, arming_disable_names, parse_status_ex
from shared.msp_client import MspClient, MspClientError
from shared.stream import StreamDecoder

UDEV_NAME = "/dev/quadlink-fc"
"""The stable name deploy/99-quadlink-fc.rules gives the controller."""
ANSWER_TIMEOUT_S = 2.0
RC_SETTLE_S = 1.0
"""Safe RC frames streamed before Betaflight's arming flags are read."""
RC_PERIOD_S = 0.02
TRANSIENT_WAIT_S = 8.0
"""How long the doctor streams the safe RC frame, waiting for the flags to clear (boot
grace: 5 s; RXLOSS clears some time after RC over MSP starts)."""
TRANSIENT_FLAGS = frozenset({"BOOTGRACE", "CALIB"})
PEER_WAIT_S = 5.0
PEER_RESEND_S = 0.5


class Level(enum.StrEnum):
    OK = "ok"
    WARN = "warn"
    FAIL = "FAIL"
    SKIP = "skip"


@dataclass(frozen=True, slots=True)
class Check:
    name: str
    level: Level
    detail: str

    def line(self) -> str:
        return f"{self.level.value:<5} {self.name}: {self.detail}"


class Doctor:
    def __init__(self, cfg: RelayConfig, say: Callable[[str], None]) -> None:
        self.cfg = cfg
        self.say = say
        self.checks: list[Check] = []
        self.key: bytes | None = None

    def add(self, name: str, level: Level, detail: str) -> None:
        c = Check(name, level, detail)
        self.checks.append(c)
        self.say(c.line())

    @property
    def blocked(self) -> bool:
        return any(c.level == Level.FAIL for c in self.checks)

    async def run(self) -> int:
        cfg = self.cfg
        peer = f", peer {cfg.peer} (dial mode)" if cfg.peer else ""
        self.add(
            "settings", Level.OK, f"fc {cfg.fc}, serial {cfg.serial}, listen {cfg.listen}{peer}"
        )
        self.check_key()
        serial_ok = self.check_serial()
        if not serial_ok:
            self.add("controller", Level.SKIP, "no serial device")
        elif cfg.fc == "betaflight":
            await self.check_betaflight()
        else:
            await self.check_quadlink()
        await self.check_network()
        bad = sum(c.level == Level.FAIL for c in self.checks)
        self.say(f"doctor: {bad} blocker(s)" if bad else "doctor: ready for a bench test")
        return 1 if bad else 0

    # ------------------------------------------------------------------ key
    def check_key(self) -> None:
        if self.cfg.insecure or self.cfg.key is None:
            self.add("key", Level.WARN, "--insecure: no authentication (bench use only)")
            return
        try:
            self.key = read_key_file(self.cfg.key)
        except KeyFileError as exc:
            self.add("key", Level.FAIL, str(exc))
            return
        mode = stat.S_IMODE(self.cfg.key.stat().st_mode)
        self.add("key", Level.OK, f"{self.cfg.key} ({len(self.key)} bytes, mode {mode:04o})")

    # ------------------------------------------------------------------ serial
    def check_serial(self) -> bool:
        path = self.cfg.serial
        if "://" in path:
            self.add("serial", Level.OK, f"{path} (a URL: bench or SITL, no device to check)")
            return True
        p = Path(path)
        if not p.exists():
            hint = (
                "plugged in? udev rule installed (deploy/99-quadlink-fc.rules)?"
                if p.is_symlink() or path == UDEV_NAME
                else "plugged in?"
            )
            self.add("serial", Level.FAIL, f"{path} does not exist ({hint})")
            return False
        real = os.path.realpath(path)
        st = os.stat(real)
        if not stat.S_ISCHR(st.st_mode):
            self.add("serial", Level.FAIL, f"{path} -> {real} is not a character device")
            return False
        if not os.access(real, os.R_OK | os.W_OK):
            self.add(
                "serial",
                Level.FAIL,
                f"{real}: no read/write permission for uid {os.getuid()} (mode "
                f"{stat.S_IMODE(st.st_mode):04o}, gid {st.st_gid}: the relay's user in "
                "group dialout? the udev rule's GROUP/MODE?)",
            )
            return False
        if p.is_symlink():
            named = "the udev name" if path == UDEV_NAME else "a symlink"
            self.add("serial", Level.OK, f"{path} -> {real} ({named}), read/write")
        else:
            self.add(
                "serial",
                Level.WARN,
                f"{path} is a kernel name: it may change after a replug (install "
                f"deploy/99-quadlink-fc.rules and use {UDEV_NAME})",
            )
        return True

    # ------------------------------------------------------------------ quadlink
    async def check_quadlink(self) -> None:
        answer: asyncio.Future[ListSupportedResponse] = asyncio.get_running_loop().create_future()
        up = asyncio.Event()

        def on_frames(frames: list[Frame]) -> None:
            for f in frames:
                with contextlib.suppress(FrameError, ValueError):
                    msg = from_frame(f)
                    if isinstance(msg, ListSupportedResponse) and not answer.done():
                        answer.set_result(msg)

        link = SerialLink(
            self.cfg.serial,
            self.cfg.baud,
            on_frames=on_frames,
            on_state=lambda s: up.set() if s else up.clear(),
            on_written=lambda _t: None,
            decoder=StreamDecoder(),
        )
        task = asyncio.create_task(link.run(), name="doctor-serial")
        try:
            try:
                await asyncio.wait_for(up.wait(), ANSWER_TIMEOUT_S)
            except TimeoutError:
                self.add("controller", Level.FAIL, f"{self.cfg.serial}: cannot open")
                return
            msg: ListSupportedResponse | None = None
            for _ in range(3):  # a frame may be lost to a controller still booting
                link.send(encode_frame(to_frame(ListSupported(), 1)))
                with contextlib.suppress(TimeoutError):
                    msg = await asyncio.wait_for(asyncio.shield(answer), ANSWER_TIMEOUT_S / 2)
                    break
            if msg is None:
                self.add(
                    "controller",
                    Level.FAIL,
                    f"no quadlink controller answers LIST_SUPPORTED at {self.cfg.baud} baud "
                    '(a Betaflight board? then fc = "betaflight")',
                )
                return
            names = ", ".join(m.name for m in msg.modules)
            self.add("controller", Level.OK, f"quadlink controller, modules {names}")
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            link.close()

    # ------------------------------------------------------------------ Betaflight
    async def check_betaflight(self) -> None:
        try:
            async with msp_connection(self.cfg.serial, self.cfg.baud) as client:
                try:
                    if await self._identify(client):
                        await self._settings(client)
                        await self._arming(client)
                except MspFailure as exc:  # no answer, or an answer too short to use
                    self.add("controller", Level.FAIL, f"MSP: {exc}")
        except SetupError as exc:
            self.add("controller", Level.FAIL, str(exc))

    async def _identify(self, client: MspClient) -> bool:
        async def req(cmd: MspCmd) -> bytes:
            return await client.request(cmd, b"", ANSWER_TIMEOUT_S)

        api_raw = await req(MspCmd.API_VERSION)
        api = (api_raw[1], api_raw[2]) if len(api_raw) >= 3 else (0, 0)
        variant = (await req(MspCmd.FC_VARIANT)).decode("ascii", "replace")
        ver = ".".join(str(b) for b in (await req(MspCmd.FC_VERSION))[:3])
        board = (await req(MspCmd.BOARD_INFO))[:4].decode("ascii", "replace")
        what = f"{variant} {ver}, MSP API {api[0]}.{api[1]}, board {board}"
        if variant != "BTFL":
            self.add("controller", Level.FAIL, f"{what}: not Betaflight (BTFL)")
            return False
        if api < MIN_API:
            self.add(
                "controller",
                Level.FAIL,
                f"{what}: too old, the relay needs MSP API {MIN_API[0]}.{MIN_API[1]} "
                "(Betaflight 4.4) or newer",
            )
            return False
        self.add(
            "controller", Level.OK, f"Betaflight {ver}, MSP API {api[0]}.{api[1]}, board {board}"
        )
        return True

    async def _settings(self, client: MspClient) -> None:
        # Betaflight's own landing time (a dead relay) is fc-setup's to choose: any is fine
        opts = SetupOptions(self.cfg.failsafe_power, None)
        power = opts.failsafe_power
        fix = f"run relay fc-setup --serial {self.cfg.serial} --failsafe-power {power:g}"
        for what, problem in await verify(client, opts):
            if problem is None:
                self.add("fc-setup", Level.OK, what)
            else:
                self.add("fc-setup", Level.FAIL, f"{what}: {problem} ({fix})")

    async def _arming(self, client: MspClient) -> None:
        ch = channels(
            power=0.0, angle_x=0, angle_y=0, yaw_rate_dps=None, arm_switch=False, rates=None
        )
        safe = struct.pack(f"<{len(ch)}H", *ch)  # the payload (encode_rc makes the frame)
        loop = asyncio.get_running_loop()
        start = loop.time()
        names: list[str] = []
        rc_acks = 0
        while True:
            # the relay's own safe frame, acknowledged one at a time (Betaflight handles
            # one MSP command per serial task run)
            with contextlib.suppress(MspClientError):
                await client.request(MspCmd.SET_RAW_RC, safe, ANSWER_TIMEOUT_S)
                rc_acks += 1
            await asyncio.sleep(RC_PERIOD_S)
            elapsed = loop.time() - start
            if elapsed < RC_SETTLE_S:
                continue
            st = parse_status_ex(await client.request(MspCmd.STATUS_EX, b"", ANSWER_TIMEOUT_S))
            names = arming_disable_names(st.arming_disable_flags, st.arming_flag_count)
            if not names or elapsed >= TRANSIENT_WAIT_S:
                break
        blockers = [n for n in names if n not in TRANSIENT_FLAGS]
        if not rc_acks:
            self.add("arming", Level.FAIL, "Betaflight acknowledged no MSP_SET_RAW_RC")
        elif blockers:
            self.add("arming", Level.FAIL, "Betaflight would refuse to arm: " + ", ".join(names))
        elif names:
            self.add("arming", Level.WARN, "clears by itself, wait: " + ", ".join(names))
        else:
            self.add("arming", Level.OK, "no arming-disable flags with the relay's safe RC")

    # ------------------------------------------------------------------ network
    async def check_network(self) -> None:
        host, port = self.cfg.listen.pair
        try:
            infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            sock = socket.socket(infos[0][0], socket.SOCK_DGRAM)
        except OSError as exc:
            self.add("listen", Level.FAIL, f"{self.cfg.listen}: {exc}")
            return
        with sock:
            try:
                sock.bind(infos[0][4])
            except OSError as exc:
                why = (
                    "in use: is the relay still running? (systemctl stop quadlink-relay)"
                    if exc.errno == errno.EADDRINUSE
                    else str(exc)
                )
                self.add("listen", Level.FAIL, f"UDP {self.cfg.listen}: {why}")
                return
            self.add("listen", Level.OK, f"UDP {self.cfg.listen} can be bound")
            if self.cfg.peer is None:
                return
            if self.key is None:
                self.add("peer", Level.SKIP, f"{self.cfg.peer}: no key to seal with")
                return
            await self._peer(sock)

    async def _peer(self, sock: socket.socket) -> None:
        assert self.cfg.peer is not None and self.key is not None
        loop = asyncio.get_running_loop()
        try:
            infos = await loop.getaddrinfo(*self.cfg.peer.pair, type=socket.SOCK_DGRAM)
        except OSError as exc:
            self.add("peer", Level.FAIL, f"{self.cfg.peer}: {exc}")
            return
        addr = infos[0][4]
        sock.setblocking(False)
        status = RelayStatus(RelayState.WAITING, False, 0, 0, 0, 0, 0, 0)
        deadline = loop.time() + PEER_WAIT_S
        seq = 0
        while loop.time() < deadline:
            seq += 1
            data = seal_handshake(self.key, Direction.DOWNLINK, encode(status, seq))
            with contextlib.suppress(OSError):
                await loop.sock_sendto(sock, data, addr)
            with contextlib.suppress(TimeoutError, OSError):
                async with asyncio.timeout(min(PEER_RESEND_S, max(0.0, deadline - loop.time()))):
                    while True:
                        got = await loop.sock_recv(sock, 2048)
                        with contextlib.suppress(FrameError, ValueError):
                            if isinstance(
                                decode(open_datagram(self.key, Direction.UPLINK, got)[0]), Hello
                            ):
                                self.add(
                                    "peer", Level.OK, f"{self.cfg.peer} answers (a HELLO back)"
                                )
                                return
        self.add(
            "peer",
            Level.FAIL,
            f"no HELLO from {self.cfg.peer} within {PEER_WAIT_S:g} s (ground station "
            "running with --listen, or the reflector up and the ground station dialled in? "
            "same key?)",
        )


async def doctor(cfg: RelayConfig, say: Callable[[str], None]) -> int:
    """Run every check, ``say`` one line each; 0 when nothing blocks, else 1."""
    return await Doctor(cfg, say).run()
