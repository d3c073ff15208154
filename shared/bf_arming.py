"""Betaflight's arming-disable flags, and the LIST_CHECKER codes that carry them.

Betaflight refuses to arm for reasons it reports as a bit mask in MSP_STATUS_EX
(``armingDisableFlags_e``, ``fc/runtime_config.h``). The relay's Betaflight backend
(``relay/betaflight.py``) passes them on inside the protocol's LIST_CHECKER log, so the
ground station can name them to the operator without a new message
(docs/PROTOCOL.md "LIST_CHECKER", docs/BETAFLIGHT.md "Why Betaflight refused to arm"):
right after an ARM_REFUSED entry (and after a DISARMED that Betaflight did by itself,
e.g. its runaway-takeoff or crash protection), one entry per flag that was set, module
ATTITUDE_CTRL, same ``time_ms``, code::

    0x0100 + i    flag i of ARMING_DISABLE_NAMES (Betaflight 4.6's order, bit i)
    0x0140 + bit  a flag this table does not name (a newer firmware), by its bit
    0x0160        NO_BARO: the relay's own refusal, no barometer, so no controlled
                  descent on an abort or a link loss (``shared.bf_descent``)

The project's own codes (``shared.checker.Event``) stay below 0x0100. Pure data and
functions, no I/O.
"""

from __future__ import annotations

ARMING_DISABLE_NAMES = (
    "NOGYRO",
    "FAILSAFE",
    "RXLOSS",
    "NOT_DISARMED",
    "BOXFAILSAFE",
    "RUNAWAY",
    "CRASH",
    "THROTTLE",
    "ANGLE",
    "BOOTGRACE",
    "NOPREARM",
    "LOAD",
    "CALIB",
    "CLI",
    "CMS",
    "BST",
    "MSP",
    "PARALYZE",
    "GPS",
    "RESCUE_SW",
    "DSHOT_TELEM",
    "REBOOT_REQD",
    "DSHOT_BBANG",
    "NO_ACC_CAL",
    "MOTOR_PROTO",
    "FLIP_SWITCH",
    "ALT_HOLD_SW",
    "POS_HOLD_SW",
    "ARM_SWITCH",
)
"""Betaflight 4.6's arming-disable flag names by bit (``fc/runtime_config.c``).
The last one, ARM_SWITCH, is always reported as the highest bit of the count the
controller sends (earlier versions have fewer flags)."""

FLAG_CODE_BASE = 0x0100
UNKNOWN_FLAG_CODE_BASE = 0x0140
FLAG_CODE_END = 0x0160

HINTS = {
    "NOGYRO": "no gyro detected",
    "FAILSAFE": "Betaflight is in failsafe (no RC)",
    "RXLOSS": "no RC from the relay (RX loss)",
    "NOT_DISARMED": "after a failsafe the arm switch must go low first (a new arm)",
    "BOXFAILSAFE": "the FAILSAFE mode switch is on",
    "RUNAWAY": "runaway-takeoff protection tripped: power-cycle the controller",
    "CRASH": "crash detected: disarm and arm again",
    "THROTTLE": "throttle not at zero",
    "ANGLE": "tilted more than small_angle (25 deg): level the vehicle",
    "BOOTGRACE": "less than 5 s since power-up: wait",
    "NOPREARM": "the PREARM switch is off",
    "LOAD": "controller CPU overloaded",
    "CALIB": "sensors calibrating: keep the vehicle still",
    "CLI": "the CLI was opened: reboot the controller",
    "CMS": "the on-screen menu is open",
    "MSP": "arming blocked over MSP",
    "PARALYZE": "PARALYZE mode",
    "GPS": "GPS rescue needs a fix",
    "REBOOT_REQD": "settings changed that need a reboot",
    "NO_ACC_CAL": "accelerometer not calibrated (Configurator, Setup tab)",
    "MOTOR_PROTO": "no motor protocol configured",
    "ARM_SWITCH": "the arm switch was high when arming became possible: low, then high",
}
"""One line of advice per flag an operator is likely to meet (docs/BETAFLIGHT.md)."""


def flag_names(flags: int, count: int = len(ARMING_DISABLE_NAMES)) -> list[str]:
    """The names of the set bits; the top bit of ``count`` is ARM_SWITCH in every version."""
    return [flag_name(c) or "" for c in flag_codes(flags, count)]


def flag_codes(flags: int, count: int = len(ARMING_DISABLE_NAMES)) -> list[int]:
    """LIST_CHECKER codes of the set bits of an ``armingDisableFlags`` mask (bit 0 first)."""
    out = []
    for bit in range(32):
        if flags >> bit & 1:
            if count and bit == count - 1:
                out.append(FLAG_CODE_BASE + len(ARMING_DISABLE_NAMES) - 1)
            elif bit < len(ARMING_DISABLE_NAMES) - 1:
                out.append(FLAG_CODE_BASE + bit)
            else:
                out.append(UNKNOWN_FLAG_CODE_BASE + bit)
    return out


NO_BARO_CODE = FLAG_CODE_END
"""The relay's own arming block (not a Betaflight flag): no barometer (module doc)."""
RELAY_BLOCKS = {NO_BARO_CODE: "NO_BARO"}
HINTS["NO_BARO"] = (
    "no barometer: the relay could not land the vehicle at a controlled rate on an abort"
    " or a link loss, so it does not arm it"
)


def is_flag_code(code: int) -> bool:
    return FLAG_CODE_BASE <= code < FLAG_CODE_END


def flag_name(code: int) -> str | None:
    """Betaflight's name of a flag code (``FLAG<bit>`` for an unnamed one), else None."""
    if FLAG_CODE_BASE <= code < FLAG_CODE_BASE + len(ARMING_DISABLE_NAMES):
        return ARMING_DISABLE_NAMES[code - FLAG_CODE_BASE]
    if UNKNOWN_FLAG_CODE_BASE <= code < FLAG_CODE_END:
        return f"FLAG{code - UNKNOWN_FLAG_CODE_BASE}"
    return RELAY_BLOCKS.get(code)


def event_name(code: int) -> str | None:
    """``BF_<name>``: how ``groundstation errors`` shows a flag code; None for other codes."""
    name = flag_name(code)
    return None if name is None else f"BF_{name}"
