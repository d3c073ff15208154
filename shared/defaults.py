"""Protocol defaults that more than one program needs, each defined once.

The relay's settings, the ground station's link client and abort, and the watchdog's
state machine all read their defaults from here (docs/PROTOCOL.md section 7), so a
change of one of them is one edit. Units are in the names.
"""

from __future__ import annotations

LINK_TIMEOUT_S = 0.5
"""The relay's ``link_timeout``: no accepted SETPOINT for this long after an armed one
ends the ground station's control (PROTOCOL.md 7), and a session silent this long may be
taken over by another ground station (PROTOCOL.md 5)."""
FAILSAFE_POWER = 0.3
"""``failsafe_power``: the fixed descent power of a controller without a vertical-speed
estimate, and the ceiling of the relay's own failsafe descent on Betaflight."""
MAX_AGE_S = 1.0
"""``max_age``: a session datagram older than this (relative to the freshest seen) is
stale and dropped (PROTOCOL.md 5)."""
FAILSAFE_DURATION_S = 120.0
"""FAILSAFE time before the relay disarms, with either controller (PROTOCOL.md 7): the
project's controller lands itself at its descent rate and disarms on touchdown; on
Betaflight the relay lands the vehicle (``shared.bf_descent``, 0.8 m/s) and disarms on
the touchdown it detects. Either way the relay's disarm is only the backstop for a
vehicle that never comes down (100 m at 1 m/s: 100 s), never the end of a landing."""
BETAFLIGHT_LANDING_TIME_S = 10.0
"""Betaflight's own failsafe landing time (``failsafe_landing_time``, set by ``relay
fc-setup --failsafe-duration``): when no RC arrives at all (the relay dead, the cable
pulled), Betaflight's AUTO-LAND descends at its failsafe throttle this long, then
disarms. Not the relay's ``failsafe_duration``: with the relay alive, RC keeps coming and
the relay itself lands the vehicle."""
SETPOINT_RATE_HZ = 10.0
"""The ground station's SETPOINT rate, and the relay's own while it writes failsafe
setpoints (PROTOCOL.md 7, the seed's section 5.2: silence means the link is lost)."""
SETPOINT_PERIOD_S = 1.0 / SETPOINT_RATE_HZ
HOLD_TIMEOUT_S = 3.0
"""``hold_timeout`` (v3 sessions, PROTOCOL.md 8): a link hold (stage 1, entered after
``link_timeout`` without a setpoint) that lasts this long becomes FAILSAFE (stage 2). Long
enough for the 2-3 s outages of a cellular link, short enough that a vehicle out of
control of its pilot holds no longer than Betaflight's own guard plus a margin."""

# Deployment conventions: not protocol facts, but quoted by the docs, the examples, the
# relay image and the units, so defined once too (tests/test_docs_facts.py keeps the docs,
# deploy/ and the Dockerfile equal to these).
RELAY_UDP_PORT = 14650
"""The relay's UDP port for the ground station (``listen = "0.0.0.0:14650"``)."""
DIAL_UDP_PORT = 14651
"""The ground station's port in dial mode (``groundstation ... --listen 0.0.0.0:14651``)."""
RELAY_HTTP = "127.0.0.1:8650"
"""The relay's /healthz and /metrics: loopback only (read-only but unauthenticated)."""
REFLECTOR_RELAY_PORT = 14700
"""The reflector's first pair: the relay's ``peer`` port (``quadlink-reflector --pair
pi1:14700:14701``)."""
REFLECTOR_GS_PORT = 14701
"""The reflector's first pair: the ground station's ``--relay`` port."""
