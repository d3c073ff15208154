"""``relay fc-setup``: the one-time settings that make a Betaflight controller fly quadlink.

Over MSP only (never the interactive CLI: entering it blocks arming until a reboot),
saved with MSP_EEPROM_WRITE, which does not reboot. Each step reads the current
value, writes only what differs, and reports the change (docs/BETAFLIGHT.md):

1. MSP as the receiver (feature RX_MSP, bit 14); the other RX features are cleared.
   A changed receiver takes effect after the next power cycle (the only step that does).
2. ARM on AUX1 and ANGLE on AUX2, both 1700..2100 µs; any other mode range on AUX1
   or AUX2 is removed (a stray FLIP OVER AFTER CRASH on the arm switch is a hazard).
3. ACTUAL rates, expo 0, ``rc_rate = srate`` on every axis (roll/pitch 67, yaw 20):
   the stick-to-angle curve is then linear, ``angle = angle_limit * (us-1500)/500``.
4. Betaflight's own failsafe, the second layer for a dead relay or a pulled cable:
   throttle held during stage 1 (``rxfail`` throttle = hold), stage 1 of
   ``failsafe_delay`` (1.0 s), then stage 2 AUTO-LAND: level, throttle
   ``failsafe_throttle`` (1000 + 1000 * failsafe_power µs), disarm after
   ``failsafe_landing_time`` (the relay's failsafe_duration, s).
5. ANGLE mode: ``angle_strength`` 150 (Betaflight's default 50) and
   ``feedforward_transition`` 100: a fast levelling without an overshoot when the relay
   centres the sticks (its watchdog's level frame).
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

from relay.betaflight import MIN_API
from relay.errors import RelayError
from relay.serial_link import SerialLink
from shared.defaults import BETAFLIGHT_LANDING_TIME_S, FAILSAFE_POWER
from shared.msp import BOX_ANGLE, BOX_ARM, MspCmd, MspDecoder, MspFailure, parse_status_ex
from shared.msp_client import MspClient

FEATURE_RX_MSP = 1 << 14
RX_FEATURES = (1 << 0) | (1 << 3) | (1 << 13) | (1 << 25)
"""RX_PPM, RX_SERIAL, RX_PARALLEL_PWM, RX_SPI: only one receiver feature may be on."""
SWITCH_START_STEP = (1700 - 900) // 25
SWITCH_END_STEP = (2100 - 900) // 25
ARM_AUX = 0
ANGLE_AUX = 1
TILT_RATE = 67
YAW_RATE = 20
RATES_TYPE_ACTUAL = 3
RXFAIL_HOLD = 1
THROTTLE_RXFAIL_INDEX = 3
"""rxfail indexes channels in Betaflight's internal order R, P, Y, T."""
FAILSAFE_DELAY_DS = 10
FAILSAFE_PROCEDURE_AUTO_LAND = 0
PID_LEVEL_P = 3 * 3
"""MSP_PID: P, I, D bytes per axis (roll, pitch, yaw, level, ...): the level P."""
ANGLE_STRENGTH = 150
"""ANGLE mode's P (Betaflight's default 50): the level loop's rate per degree of error is
this / 10 (15 deg/s per deg, a 67 ms time constant, still several times slower than a
5-inch quad's rate loop). Measured with Betaflight SITL: 5 deg -> 1.5 deg in 0.13-0.16 s
(100: 0.15-0.25 s, which left the 0.7 s kill-to-level bound no margin)."""
FF_TRANSITION_OFFSET = 8
"""MSP_PID_ADVANCED: ``feedforward_transition`` (0..100, /100)."""
FF_TRANSITION = 100
"""Betaflight's feedforward scaled down by stick deflection (0 at centre, full at full
stick). Its feedforward takes a stick step times the measured RC frame rate; with an
irregular MSP RC stream (and its extrapolation of a repeated frame), a step back to
centred sticks threw the vehicle past level, to -5..-9 deg from +5 (docs/BETAFLIGHT.md
"The levelling overshoot"). quadlink commands small angles: little feedforward is lost."""
CONNECT_TIMEOUT_S = 5.0
REQUEST_TIMEOUT_S = 1.0


class SetupError(RelayError):
    """fc-setup cannot continue; ``str()`` is the one-line reason."""


@dataclass(frozen=True, slots=True)
class SetupOptions:
    failsafe_power: float = FAILSAFE_POWER
    failsafe_duration_s: float | None = BETAFLIGHT_LANDING_TIME_S
    """Betaflight's own landing time (s); None: keep (and, checking, accept) what it has."""


@contextlib.asynccontextmanager
async def msp_connection(url: str, baud: int) -> AsyncIterator[MspClient]:
    """An MSP client on the controller at ``url`` (device path or socket:// URL), open
    within :data:`CONNECT_TIMEOUT_S` (else :class:`SetupError`); closed on exit.
    ``relay fc-setup`` and ``relay doctor`` reach the controller through this alone."""
    up = asyncio.Event()
    client: MspClient
    link = SerialLink(
        url,
        baud,
        on_frames=lambda fs: client.on_frames(fs),
        on_state=lambda s: up.set() if s else up.clear(),
        on_written=lambda _t: None,
        decoder=MspDecoder(),
    )
    client = MspClient(link.send)
    task = asyncio.create_task(link.run(), name="msp-link")
    try:
        try:
            await asyncio.wait_for(up.wait(), CONNECT_TIMEOUT_S)
        except TimeoutError:
            raise SetupError(f"{url}: cannot open within {CONNECT_TIMEOUT_S:g} s") from None
        yield client
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        link.close()


async def fc_setup(url: str, baud: int, opts: SetupOptions, say: Callable[[str], None]) -> int:
    """Configure the controller at ``url``; returns the number of changed settings."""
    async with msp_connection(url, baud) as client:
        try:
            return await _configure(client, opts, say)
        except MspFailure as exc:  # no answer, or an answer too short to use
            raise SetupError(str(exc)) from None


async def _configure(client: MspClient, opts: SetupOptions, say: Callable[[str], None]) -> int:
    async def req(cmd: MspCmd, payload: bytes = b"") -> bytes:
        return await client.request(cmd, payload, REQUEST_TIMEOUT_S)

    variant = (await req(MspCmd.FC_VARIANT)).decode("ascii", "replace")
    ver = ".".join(str(b) for b in (await req(MspCmd.FC_VERSION))[:3])
    api_raw = await req(MspCmd.API_VERSION)
    api = (api_raw[1], api_raw[2])
    if variant != "BTFL":
        raise SetupError(f"controller firmware is {variant!r} {ver}, not Betaflight (BTFL)")
    if api < MIN_API:
        raise SetupError(
            f"Betaflight {ver} (MSP API {api[0]}.{api[1]}) is too old: fc-setup needs MSP API "
            f"{MIN_API[0]}.{MIN_API[1]} (Betaflight 4.4) or newer; update the firmware"
        )
    say(f"controller: Betaflight {ver}, MSP API {api[0]}.{api[1]}")
    boxes = list(await req(MspCmd.BOXIDS))
    st = parse_status_ex(await req(MspCmd.STATUS_EX))
    if BOX_ARM in boxes and st.mode_flags >> boxes.index(BOX_ARM) & 1:
        raise SetupError("the controller is armed: disarm it first")
    changes = 0

    def changed(what: str, old: object, new: object) -> None:
        nonlocal changes
        if old == new:
            say(f"  {what}: {new} (unchanged)")
        else:
            say(f"  {what}: {old} -> {new}")
            changes += 1

    # 1. receiver
    (features,) = struct.unpack("<I", (await req(MspCmd.FEATURE_CONFIG))[:4])
    want = want_features(features)
    changed("receiver", _rx_name(features), _rx_name(want))
    reboot = want != features
    if reboot:
        await req(MspCmd.SET_FEATURE_CONFIG, struct.pack("<I", want))

    # 2. mode ranges
    raw = await req(MspCmd.MODE_RANGES)
    slots = [tuple(raw[i : i + 4]) for i in range(0, len(raw) - 3, 4)]
    wanted = {BOX_ARM: ARM_AUX, BOX_ANGLE: ANGLE_AUX}
    names = {BOX_ARM: "ARM", BOX_ANGLE: "ANGLE"}
    placed: dict[int, int] = {}
    for i, (perm, aux, start, end) in enumerate(slots):
        used = start < end
        if not used:
            continue
        if perm in wanted and perm not in placed:
            placed[perm] = i
            continue
        if aux in (ARM_AUX, ANGLE_AUX) or perm in wanted:
            say(f"  mode range {i}: box {perm} on AUX{aux + 1} removed (conflicts with quadlink)")
            await req(MspCmd.SET_MODE_RANGE, bytes([i, 0, 0, 0, 0]))
            slots[i] = (0, 0, 0, 0)
            changes += 1
    free = [i for i, s in enumerate(slots) if s[2] >= s[3] and i not in placed.values()]
    for perm, aux in wanted.items():
        new = (perm, aux, SWITCH_START_STEP, SWITCH_END_STEP)
        slot = placed.get(perm)
        if slot is None:
            if not free:
                raise SetupError("no free mode range slot")
            slot = free.pop(0)
        i = slot
        old = slots[i]
        label = f"{names[perm]} mode"
        changed(label, _range_text(old) if old[2] < old[3] else "none", _range_text(new))
        if old != new:
            await req(MspCmd.SET_MODE_RANGE, bytes([i, *new]))

    # 3. rates
    t = bytearray(await req(MspCmd.RC_TUNING))
    if len(t) < 23:
        raise SetupError(f"MSP_RC_TUNING reply of {len(t)} bytes is too short")
    old_t = bytes(t)
    t = bytearray(want_rates(old_t))
    changed("rates (rc_rate/srate/expo R P Y, type)", _rates_text(old_t), _rates_text(bytes(t)))
    if bytes(t) != old_t:
        await req(MspCmd.SET_RC_TUNING, bytes(t))

    # 4. failsafe
    rxf = await req(MspCmd.RXFAIL_CONFIG)
    off = 3 * THROTTLE_RXFAIL_INDEX
    if len(rxf) >= off + 3:
        mode, value = rxf[off], struct.unpack_from("<H", rxf, off + 1)[0]
        changed("rxfail throttle", _rxfail_text(mode), _rxfail_text(RXFAIL_HOLD))
        if mode != RXFAIL_HOLD:
            await req(
                MspCmd.SET_RXFAIL_CONFIG,
                struct.pack("<BBH", THROTTLE_RXFAIL_INDEX, RXFAIL_HOLD, value),
            )
    fs = bytearray(await req(MspCmd.FAILSAFE_CONFIG))
    if len(fs) < 8:
        raise SetupError(f"MSP_FAILSAFE_CONFIG reply of {len(fs)} bytes is too short")
    old_fs = bytes(fs)
    fs = bytearray(want_failsafe(old_fs, opts))
    changed("failsafe (delay, procedure, throttle, landing time)", _fs_text(old_fs), _fs_text(fs))
    if bytes(fs) != old_fs:
        await req(MspCmd.SET_FAILSAFE_CONFIG, bytes(fs))

    # 5. ANGLE mode's response to the relay's level frame
    pid = bytearray(await req(MspCmd.PID))
    adv = bytearray(await req(MspCmd.PID_ADVANCED))
    if len(pid) < PID_LEVEL_P + 1 or len(adv) < FF_TRANSITION_OFFSET + 1:
        raise SetupError(f"MSP_PID / MSP_PID_ADVANCED replies of {len(pid)} / {len(adv)} bytes")
    changed("angle_strength (ANGLE mode P)", pid[PID_LEVEL_P], ANGLE_STRENGTH)
    if pid[PID_LEVEL_P] != ANGLE_STRENGTH:
        pid[PID_LEVEL_P] = ANGLE_STRENGTH
        await req(MspCmd.SET_PID, bytes(pid))
    changed("feedforward_transition", adv[FF_TRANSITION_OFFSET], FF_TRANSITION)
    if adv[FF_TRANSITION_OFFSET] != FF_TRANSITION:
        adv[FF_TRANSITION_OFFSET] = FF_TRANSITION
        await req(MspCmd.SET_PID_ADVANCED, bytes(adv))

    if changes:
        await client.request(MspCmd.EEPROM_WRITE, b"", 2.0)
        say(f"saved {changes} change(s) (MSP_EEPROM_WRITE, no reboot)")
    else:
        say("nothing to change")
    if reboot:
        say("the receiver changed: power-cycle the controller once for it to take effect")
    return changes


def want_features(features: int) -> int:
    """The feature bits with MSP as the one receiver."""
    return (features & ~RX_FEATURES) | FEATURE_RX_MSP


def want_rates(t: bytes) -> bytes:
    """MSP_RC_TUNING with quadlink's linear ACTUAL rates (the rest kept)."""
    out = bytearray(t)
    for off, v in ((0, TILT_RATE), (12, TILT_RATE), (11, YAW_RATE)):  # rc_rate R, P, Y
        out[off] = v
    for off, v in ((2, TILT_RATE), (3, TILT_RATE), (4, YAW_RATE)):  # srate R, P, Y
        out[off] = v
    for off in (1, 13, 10):  # expo R, P, Y
        out[off] = 0
    out[22] = RATES_TYPE_ACTUAL
    return bytes(out)


def want_failsafe(fs: bytes, opts: SetupOptions) -> bytes:
    """MSP_FAILSAFE_CONFIG with quadlink's stage 1 delay, AUTO-LAND, landing throttle
    and landing time (the rest kept)."""
    out = bytearray(fs)
    out[0] = FAILSAFE_DELAY_DS
    if opts.failsafe_duration_s is not None:
        out[1] = max(1, min(250, round(opts.failsafe_duration_s)))
    struct.pack_into("<H", out, 2, round(1000 + 1000 * opts.failsafe_power))
    out[7] = FAILSAFE_PROCEDURE_AUTO_LAND
    return bytes(out)


def mode_range_problems(raw: bytes) -> list[str]:
    """What is wrong with MSP_MODE_RANGES for quadlink (empty: ARM on AUX1 and ANGLE on
    AUX2, 1700..2100 us, nothing else on those channels)."""
    slots = [tuple(raw[i : i + 4]) for i in range(0, len(raw) - 3, 4)]
    used = [s for s in slots if s[2] < s[3]]
    problems = []
    for box, aux, name in ((BOX_ARM, ARM_AUX, "ARM"), (BOX_ANGLE, ANGLE_AUX, "ANGLE")):
        want = (box, aux, SWITCH_START_STEP, SWITCH_END_STEP)
        if want not in used:
            have = [_range_text(s) for s in used if s[0] == box]
            problems.append(f"{name} mode {', '.join(have) or 'none'}, not {_range_text(want)}")
    wanted = {(BOX_ARM, ARM_AUX), (BOX_ANGLE, ANGLE_AUX)}
    for s in used:
        if s[1] in (ARM_AUX, ANGLE_AUX) and (s[0], s[1]) not in wanted:
            problems.append(f"box {s[0]} also on AUX{s[1] + 1} ({_range_text(s)})")
    return problems


async def verify(client: MspClient, opts: SetupOptions) -> list[tuple[str, str | None]]:
    """fc-setup's settings as the controller has them now, each ``(what, problem)``
    (problem None: in place). Reads only; raises :class:`shared.msp.MspFailure`."""

    async def req(cmd: MspCmd) -> bytes:
        return await client.request(cmd, b"", REQUEST_TIMEOUT_S)

    out: list[tuple[str, str | None]] = []
    (features,) = struct.unpack("<I", (await req(MspCmd.FEATURE_CONFIG))[:4])
    rx = _rx_name(features)
    out.append((f"receiver {rx}", None if want_features(features) == features else "not MSP"))
    problems = mode_range_problems(await req(MspCmd.MODE_RANGES))
    out.append(("ARM on AUX1, ANGLE on AUX2", "; ".join(problems) or None))
    t = await req(MspCmd.RC_TUNING)
    ok = len(t) >= 23 and want_rates(t) == t
    out.append((f"rates {_rates_text(t) if len(t) >= 23 else '?'}", None if ok else "not linear"))
    rxf = await req(MspCmd.RXFAIL_CONFIG)
    off = 3 * THROTTLE_RXFAIL_INDEX
    mode = rxf[off] if len(rxf) > off else -1
    out.append(
        (f"rxfail throttle {_rxfail_text(mode)}", None if mode == RXFAIL_HOLD else "not hold")
    )
    fs = await req(MspCmd.FAILSAFE_CONFIG)
    if len(fs) < 8:
        out.append(("failsafe", f"MSP_FAILSAFE_CONFIG reply of {len(fs)} bytes"))
    else:
        want = want_failsafe(fs, opts)
        bad = []
        if fs[7] != FAILSAFE_PROCEDURE_AUTO_LAND:
            bad.append("procedure not AUTO-LAND")
        if fs[0] != want[0]:
            bad.append(f"delay not {want[0] / 10:g} s")
        if fs[1:4] != want[1:4]:
            bad.append(f"throttle/landing time not {_fs_text(want).split(', ', 2)[2]}")
        out.append((f"failsafe {_fs_text(fs)}", "; ".join(bad) or None))
    pid = await req(MspCmd.PID)
    adv = await req(MspCmd.PID_ADVANCED)
    level = pid[PID_LEVEL_P] if len(pid) > PID_LEVEL_P else -1
    fft = adv[FF_TRANSITION_OFFSET] if len(adv) > FF_TRANSITION_OFFSET else -1
    out.append(
        (
            f"angle_strength {level}, feedforward_transition {fft}",
            None
            if (level, fft) == (ANGLE_STRENGTH, FF_TRANSITION)
            else f"not {ANGLE_STRENGTH}, {FF_TRANSITION}",
        )
    )
    return out


def _rx_name(features: int) -> str:
    for bit, name in ((14, "MSP"), (3, "SERIAL"), (0, "PPM"), (13, "PARALLEL_PWM"), (25, "SPI")):
        if features >> bit & 1:
            return name
    return "none"


def _range_text(s: tuple[int, ...]) -> str:
    return f"AUX{s[1] + 1} {900 + 25 * s[2]}..{900 + 25 * s[3]} us"


def _rates_text(t: bytes) -> str:
    return f"{t[0]}/{t[2]}/{t[1]} {t[12]}/{t[3]}/{t[13]} {t[11]}/{t[4]}/{t[10]} type {t[22]}"


def _rxfail_text(mode: int) -> str:
    return {0: "auto", 1: "hold", 2: "set"}.get(mode, str(mode))


def _fs_text(fs: bytes | bytearray) -> str:
    proc = {0: "AUTO-LAND", 1: "DROP", 2: "GPS-RESCUE"}.get(fs[7], str(fs[7]))
    thr = struct.unpack_from("<H", fs, 2)[0]
    return f"{fs[0] / 10:g} s, {proc}, {thr} us, {fs[1]} s"
