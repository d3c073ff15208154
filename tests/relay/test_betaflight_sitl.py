"""End to end against Betaflight's own firmware (SITL) flying the project's plant.

Every part is a real process: ``groundstation fly``, ``relay --fc betaflight``,
``relay fc-setup``, ``quad-sim --fc betaflight`` with Betaflight 4.6.0 SITL (built by
``make betaflight-sitl``; skipped on a machine without it, a failure under CI). The SITL
binds fixed ports, so quad-sim holds the machine-wide lock ``/tmp/quadlink-sitl.lock``
for its lifetime: these tests serialise themselves against every other SITL run.
"""

from __future__ import annotations

import asyncio
import math
import signal
from pathlib import Path
from typing import Any

import pytest

from tests.relay.bf_stack import Stack, start_stack, stop_stack

pytestmark = [pytest.mark.timeout(400), pytest.mark.betaflight_sitl]

DATA = Path(__file__).resolve().parents[1] / "data"
TILT_RMS_MAX_DEG = 2.0
YAW_TUNING = (("angle_limit", 45),)
"""A setting written over MSP before the flight (read back by the relay: the RC mapping follows)."""
HEADING_MEAN_MAX_DEG = 5.0
LEVEL_WITHIN_S = 0.7
"""A dead ground station: the vehicle is level (< 1.5 deg) this long after it died."""
SETTLE_S = 0.8
"""Samples this soon after a setpoint change are not counted in the tracking error."""


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _tracking(log: list[dict[str, Any]]) -> dict[tuple[float, float], list[tuple[float, float]]]:
    """(angle_x, angle_y) setpoint -> [(err_x, err_y)] of the attitude samples held there."""
    sps = [r for r in log if r["type"] == "setpoint" and r.get("source") == "table"]
    att = [r for r in log if r["type"] == "attitude"]
    out: dict[tuple[float, float], list[tuple[float, float]]] = {}
    i = 0
    changed_at = -math.inf
    cur: dict[str, Any] | None = None
    for a in att:
        while i < len(sps) and sps[i]["t"] <= a["t"]:
            new = sps[i]
            if cur is None or (new["angle_x"], new["angle_y"]) != (cur["angle_x"], cur["angle_y"]):
                changed_at = new["t"]
            cur = new
            i += 1
        if cur is None or a["t"] - changed_at < SETTLE_S or i >= len(sps):
            continue
        key = (cur["angle_x"], cur["angle_y"])
        out.setdefault(key, []).append(
            (a["angle_x"] - cur["angle_x"], a["angle_y"] - cur["angle_y"])
        )
    return out


async def test_fc_setup_reconnect_and_a_table_flight(tmp_path: Path) -> None:
    s = await start_stack(tmp_path)
    try:
        # fc-setup on a factory-default SITL: every change printed, and it is now armable
        assert "ARM mode: none -> AUX1 1700..2100 us" in s.setup_output, s.setup_output
        assert "saved" in s.setup_output
        # unplug the serial link (TCP closed) and back: the relay reopens and re-identifies
        before = s.proxy.connections
        s.proxy.cut()
        await s.wait_health(lambda h: not h["serial_up"], 5, "serial never reported down")
        await s.wait_health(
            lambda h: h["serial_up"] and h["arming_disabled"] == [] and h["fc_api"] == "1.47",
            10,
            "relay did not reopen and re-identify the controller",
        )
        assert s.proxy.connections == before + 1
        # the parameter set over MSP: read, and the yaw tuning of the 600 mm airframe
        rc, out_text = await s.gs("param", "list", "ATTITUDE_CTRL")
        assert rc == 0 and "angle_limit" in out_text and "yaw_p" in out_text, out_text
        for name, value in YAW_TUNING:
            rc, out_text = await s.gs("param", "set", "ATTITUDE_CTRL", name, str(value))
            assert rc == 0, out_text
        gs = await s.fly(DATA / "betaflight-flight.csv")
        out, _ = await asyncio.wait_for(gs.communicate(), 90)
        assert gs.returncode == 0, out.decode(errors="replace") + s.relay.log()
        log = s.flight_log()
        # took off, came down and disarmed (the truth log is flushed a little later)
        await _wait_truth(s, lambda r: not r["armed"], 3.0)
        truth = s.truth()
        heights = [r["pos"][2] for r in truth]
        assert max(heights) > 0.5, max(heights)
        assert heights[-1] < 0.05, heights[-1]
        # +-5 deg tilts about the right axes, within 2 deg RMS on both axes
        tr = _tracking(log)
        for want in ((0.0, 5.0), (0.0, -5.0), (5.0, 0.0), (-5.0, 0.0)):
            errs = tr.get(want)
            assert errs and len(errs) >= 5, (want, tr.keys())
            rms_x = math.sqrt(sum(e[0] ** 2 for e in errs) / len(errs))
            rms_y = math.sqrt(sum(e[1] ** 2 for e in errs) / len(errs))
            assert rms_x < TILT_RMS_MAX_DEG and rms_y < TILT_RMS_MAX_DEG, (want, rms_x, rms_y)
        # the admin commands answer from what Betaflight offers
        rc, text = await s.gs("modules")
        assert rc == 0 and "ATTITUDE_CTRL" in text and "PWM_OUT" in text, text
        rc, text = await s.gs("errors")
        assert rc == 0 and "ARMED" in text and "DISARMED" in text, text
        rc, text = await s.gs("reset")
        assert rc != 0 and "NOT_ALLOWED" in text, text
        # turned to the commanded heading (the relay's heading hold)
        turn = [r for r in log if r["type"] == "attitude"]
        sp45 = [r["t"] for r in log if r["type"] == "setpoint" and r.get("angle_z") == 45.0]
        held = [a for a in turn if sp45 and sp45[0] + 3.0 <= a["t"] <= sp45[0] + 5.0]
        assert held, "no attitude while heading 45 was commanded"
        herrs = [_wrap(a["angle_z"] - 45.0) for a in held]
        mean = sum(herrs) / len(herrs)
        # Betaflight's own yaw loop keeps a residual swing on this airframe (docs/BETAFLIGHT.md)
        assert abs(mean) < HEADING_MEAN_MAX_DEG and max(map(abs, herrs)) < 15.0, herrs
    finally:
        await stop_stack(s)


async def _wait_truth(s: Stack, pred: Any, within: float) -> dict[str, Any]:
    async with asyncio.timeout(within):
        while True:
            t = s.truth()
            if t and pred(t[-1]):
                return t[-1]
            await asyncio.sleep(0.05)


async def test_stall_keeps_throttle_and_a_dead_ground_station_levels_then_disarms(
    tmp_path: Path,
) -> None:
    failsafe_s = 3.0
    s = await start_stack(tmp_path, "--failsafe-duration", str(failsafe_s))
    try:
        gs = await s.fly(DATA / "betaflight-hover-tilt.csv")
        # airborne, tilted 5 deg
        await _wait_truth(s, lambda r: r["pos"][2] > 0.5 and r["armed"], 30)
        offset = await s.plant_offset(1.0)
        loop = asyncio.get_running_loop()
        # 0.4 s stall of the ground station's stream: RC keeps going at 50 Hz
        t_stall = loop.time() + offset
        gs.send_signal(signal.SIGSTOP)
        await asyncio.sleep(0.4)
        gs.send_signal(signal.SIGCONT)
        await asyncio.sleep(0.6)
        window = [r for r in s.truth() if t_stall <= r["t"] <= t_stall + 0.9]
        assert window and min(min(r["motors"]) for r in window) > 0.2, "throttle cut in the stall"
        h = await s.health()
        assert h["state"] == "LINKED" and h["failsafe_count"] == 0, h
        # kill the ground station: level within 0.7 s, disarmed after failsafe_duration
        offset = await s.plant_offset(0.5)
        t_kill = loop.time() + offset
        gs.kill()
        await gs.wait()
        await asyncio.sleep(1.0)
        truth = s.truth()
        before = [r for r in truth if t_kill - 0.3 <= r["t"] <= t_kill]
        after = [r for r in truth if r["t"] >= t_kill + LEVEL_WITHIN_S]
        assert before and all(r["true_angles"][1] > 3.0 for r in before), before[-1:]
        assert after and abs(after[0]["true_angles"][1]) < 1.5, after[:1]
        assert all(r["armed"] for r in after[:5]), "disarmed too early"
        h = await s.health()
        assert h["state"] == "FAILSAFE", h
        last = await _wait_truth(s, lambda r: not r["armed"], failsafe_s + 3.0)
        assert last["t"] - t_kill >= failsafe_s, (last["t"], t_kill)
        h = await s.wait_health(lambda h: h["state"] == "LANDED", 3, "never LANDED")
        assert h["fc_armed"] is False
    finally:
        await stop_stack(s)
