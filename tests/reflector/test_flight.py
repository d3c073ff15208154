"""Both ends behind carrier NAT, on loopback: the relay (``--peer``) and the ground station
(``--relay``) both dial out to the real ``quadlink-reflector``, and a table flight with the
real quad-sim behind the relay goes through it; ``relay doctor`` in dial mode sees the
ground station answer through it too. Every part a subprocess, real UDP sockets.
"""

from __future__ import annotations

import asyncio
import json
import re
import signal
import sys
from pathlib import Path

from groundstation.simstack import SimStack, free_udp_port
from shared.envelope import write_key_file
from tests.groundstation.helpers import run_gs, start_gs, until_stderr, write_table
from tests.relay.bf_stack import RELAY, run

REFLECTOR = str(Path(sys.executable).with_name("quadlink-reflector"))


async def test_a_flight_with_both_ends_dialling_out_through_the_reflector(tmp_path: Path) -> None:
    key = write_key_file(tmp_path / "relay.key")
    assert key
    relay_port, gs_port = free_udp_port(), free_udp_port()
    refl = await asyncio.create_subprocess_exec(
        REFLECTOR,
        "--bind",
        "127.0.0.1",
        "--pair",
        f"pi1:{relay_port}:{gs_port}",
        "--stats",
        "0",
        stderr=asyncio.subprocess.PIPE,
    )
    key_args = ("--key", str(tmp_path / "relay.key"))
    try:
        await until_stderr(refl, "reflector ready")
        # relay doctor, dial mode, before the relay starts: the ground station (trying to
        # reach the relay through the reflector) answers through the reflector
        gs = await start_gs(
            "modules", "--relay", f"127.0.0.1:{gs_port}", *key_args, "--hello-timeout", "60"
        )
        try:
            _, out = await run(  # exit 1: no controller (a fast check before the peer's)
                RELAY,
                "doctor",
                "--serial",
                str(tmp_path / "no-fc"),
                "--listen",
                "127.0.0.1:0",
                "--peer",
                f"127.0.0.1:{relay_port}",
                *key_args,
                within=30,
            )
            assert f"ok    peer: 127.0.0.1:{relay_port} answers (a HELLO back)" in out, out
        finally:
            if gs.returncode is None:
                gs.kill()
            await gs.wait()
        # the flight: relay --peer REFLECTOR, groundstation --relay REFLECTOR
        async with SimStack(
            extra_relay_args=["--peer", f"127.0.0.1:{relay_port}"],
            key_file=tmp_path / "relay.key",
        ) as stack:
            table = write_table(tmp_path / "t.csv", "30,0,0,0,1\n")
            logs = tmp_path / "logs"
            r = await run_gs(
                "fly",
                str(table),
                "--relay",
                f"127.0.0.1:{gs_port}",
                *key_args,
                "--log",
                str(logs),
                "--no-plot",
            )
            assert r.rc == 0, r.err + "\n".join(stack.stderr_tail.get("relay", []))
        (log,) = logs.glob("*-t.jsonl")
        recs = [json.loads(line) for line in log.read_text().splitlines()]
        assert recs[-1]["type"] == "end" and recs[-1]["result"] == "completed", recs[-1]
        sources = [x["source"] for x in recs if x["type"] == "setpoint"]
        # the table's 10 rows (played on the relay) and the 5 disarms exactly; arming
        # for 1 s at least (until the controller confirms: a tick or two more over the
        # reflector's extra hop)
        assert sources.count("onboard") == 10 and sources.count("disarm") == 5, " ".join(sources)
        assert 10 <= sources.count("arm") <= 30, " ".join(sources)
        assert "LINKED" in {x["state"] for x in recs if x["type"] == "relay_status"}
        assert {"attitude", "motors"} <= {x["type"] for x in recs}
    finally:
        if refl.returncode is None:
            refl.send_signal(signal.SIGTERM)
        _, err_b = await asyncio.wait_for(refl.communicate(), 10)
    err = err_b.decode()
    assert refl.returncode == 0 and "Traceback" not in err, err
    assert "pair pi1: relay at 127.0.0.1:" in err and "pair pi1: ground station at" in err
    stats = [ln for ln in err.splitlines() if "pair pi1: forwarded" in ln][-1]
    m = re.search(r"forwarded relay (\d+), ground station (\d+)", stats)
    assert m and int(m[1]) > 20 and int(m[2]) > 25, stats
