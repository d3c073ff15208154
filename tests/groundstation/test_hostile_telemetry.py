"""A controller that reports impossible values: the real
`groundstation fly`, `relay` and `quad-sim`, with a pty in the middle that rewrites the
controller's ATTITUDE_CTRL, IMU_HORIZON and PWM_OUT answers to 1e38 degrees, NaN,
infinity and motors at 7.

Every such answer is a bad frame at the ground station's decoder (counted, dropped);
nothing impossible is shown or logged as a measurement, and the flight's own log is
read back by `report`, `plot` and `replay`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import tty
from pathlib import Path

from shared.frame import Frame, encode_frame
from shared.ids import RESPONSE_BIT, Cmd, Module
from shared.messages import CurrOutputResponse, MeasurementResponse, encode, from_frame
from shared.stream import StreamDecoder
from tests.relay.conftest import base_args
from tests.relay.helpers import Pty, RelayProc, make_key
from tests.relay.test_with_quad_sim import QuadSim

from .helpers import run_gs, write_table

BAD = (1e38, math.nan, math.inf, -1e38)


class LyingMiddle:
    """Between the relay's pty and quad-sim's: the uplink unchanged, the downlink's
    telemetry answers rewritten (every second one of each kind)."""

    def __init__(self, relay_side: Pty, sim_link: Path) -> None:
        self.relay_side = relay_side
        self.sim = os.open(sim_link, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.sim)
        self._down = StreamDecoder()
        self.lied = 0
        self._n = 0
        loop = asyncio.get_running_loop()
        loop.remove_reader(relay_side.master)  # this middle reads the relay's side now
        loop.add_reader(relay_side.master, self._up)
        loop.add_reader(self.sim, self._down_readable)

    def _up(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self.sim, os.read(self.relay_side.master, 65536))

    def _down_readable(self) -> None:
        try:
            data = os.read(self.sim, 65536)
        except OSError:
            return
        for f in self._down.feed(data):
            os.write(self.relay_side.master, self._tamper(f))

    def _tamper(self, f: Frame) -> bytes:
        msg = from_frame(f)
        self._n += 1
        bad = BAD[self._n % len(BAD)]
        lie: MeasurementResponse | CurrOutputResponse | None = None
        if self._n % 2 == 0:
            if isinstance(msg, MeasurementResponse) and msg.module == Module.ATTITUDE_CTRL:
                lie = MeasurementResponse(msg.module, (bad, bad, *msg.values[2:]))
            elif isinstance(msg, MeasurementResponse) and msg.module == Module.IMU_HORIZON:
                lie = MeasurementResponse(msg.module, (bad, 0.0, 0.0, 0.0))
            elif f.cmd == Cmd.CURR_OUTPUT | RESPONSE_BIT and isinstance(msg, CurrOutputResponse):
                lie = CurrOutputResponse((7.0,) * 4 if self._n % 4 else (bad,) * 4)
        if lie is None:
            return encode_frame(f)
        self.lied += 1
        return encode(lie, f.seq)

    def close(self) -> None:
        loop = asyncio.get_running_loop()
        loop.remove_reader(self.sim)
        with contextlib.suppress(ValueError, OSError):
            loop.remove_reader(self.relay_side.master)
        os.close(self.sim)


async def test_impossible_telemetry_is_a_bad_frame_and_the_log_stays_readable(
    tmp_path: Path,
) -> None:
    key_path, _ = make_key(tmp_path)
    sim = await QuadSim.start(tmp_path / "sim")
    relay_side = Pty(tmp_path / "fc")
    middle = LyingMiddle(relay_side, tmp_path / "sim")
    relay = await RelayProc.start(tmp_path, *base_args(tmp_path, key_path))
    table = write_table(tmp_path / "hop.csv", "55%,0,0,0,1\n45%,0,0,0,1\n")
    logs = tmp_path / "logs"
    try:
        await relay.notify.wait_status("serial=up")
        r = await run_gs(
            "fly",
            str(table),
            "--relay",
            f"{relay.listen[0]}:{relay.listen[1]}",
            "--key",
            str(key_path),
            "--log",
            str(logs),
            "--no-plot",
            timeout_s=90,
        )
    finally:
        await relay.stop()
        middle.close()
        relay_side.close()
        await sim.stop()
    assert middle.lied > 10
    assert r.rc == 0, r.err
    assert "e+38" not in r.out + r.err and "nan" not in (r.out + r.err).lower()
    (log,) = logs.glob("*.jsonl")
    text = log.read_text()
    assert "NaN" not in text and "Infinity" not in text and "e+38" not in text
    recs = [json.loads(line) for line in text.splitlines()]
    assert any(r["type"] == "attitude" for r in recs)  # the honest answers are kept
    for rec in recs:
        if rec["type"] == "attitude":
            assert abs(rec["angle_x"]) <= 180 and abs(rec["angle_y"]) <= 180
        if rec["type"] == "motors":
            assert all(0.0 <= m <= 1.0 for m in rec["m"])
    links = [rec for rec in recs if rec["type"] == "link"]
    assert links and links[-1].get("bad_value", 0) > 10  # counted, not shown
    rep = await run_gs("report", str(log))
    assert rep.rc == 0, rep.err
    assert "e+38" not in rep.out and "nan" not in rep.out.lower()
    png = tmp_path / "flight.png"
    plot = await run_gs("plot", str(log), "--out", str(png))
    assert plot.rc == 0, plot.err
    assert "Warning" not in plot.err
    replay = await run_gs(
        "replay", str(log), "--dashboard", "127.0.0.1:0", "--speed", "50", "--linger", "0"
    )
    assert replay.rc == 0, replay.err
