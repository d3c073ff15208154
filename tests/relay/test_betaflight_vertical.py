"""The Betaflight backend never turns a climb/height setpoint (SETPOINT_V) into a
throttle: it drops it, counts it and logs BAD_REQUEST (docs/BETAFLIGHT.md "Vertical
modes"), against a controller on a real TCP socket that answers as Betaflight 4.6."""

from __future__ import annotations

import asyncio

from relay.arm_switch import ArmPhase
from shared.ids import CheckerEvent, SetpointFlag, VerticalMode
from shared.messages import Setpoint, encode
from tests.relay.scripted_fc import ScriptedFc, backend, until

ARM = int(SetpointFlag.ARM)


async def test_a_vertical_setpoint_is_dropped_never_flown() -> None:
    fc = ScriptedFc()
    url = await fc.start()
    bf = backend(url)
    task = asyncio.create_task(bf.run())

    try:
        await until(lambda: bf.rates_problem is None and bf.link.up)
        # disarmed: a SETPOINT_V with ARM does not arm
        assert not bf.send(encode(Setpoint(1.0, 0, 0, 0, ARM, VerticalMode.HEIGHT, 3.0)))
        assert bf.phase == ArmPhase.DISARMED and bf.dropped["vertical_setpoint"] == 1
        assert bf.send(encode(Setpoint(0.0, 0, 0, 0, ARM)))
        await until(lambda: bf.phase == ArmPhase.ARMED)
        assert bf.send(encode(Setpoint(0.4, 0, 0, 0, ARM)))
        sp = bf.arm.sp
        # armed: dropped too, the last power setpoint stays the one flown
        assert not bf.send(encode(Setpoint(1.0, 5.0, 0, 0, ARM, VerticalMode.CLIMB, 1.0)))
        assert bf.arm.sp is sp and bf.dropped["vertical_setpoint"] == 2
        # in LIST_CHECKER (rate-limited entries: one here), counted every time
        assert [e[2] for e in bf.checker.entries].count(CheckerEvent.BAD_REQUEST) == 1
        assert bf.checker.counts[CheckerEvent.BAD_REQUEST] == 2
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        bf.close()
        await fc.close()
