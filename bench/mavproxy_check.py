"""A real MAVProxy, headless, against ``groundstation mavlink ... --sim``: does it see the vehicle?

    .venv/bin/pip install -e '.[bench]'      # MAVProxy (with OpenCV and VTK: not in `test`)
    .venv/bin/python bench/mavproxy_check.py

Starts ``groundstation mavlink udpout:127.0.0.1:PORT --sim`` (quad-sim and a real relay
behind it) and ``mavproxy.py --master udpin:127.0.0.1:PORT`` with its console on a pipe,
then types what an operator would: ``param fetch`` (MAVProxy's parameter download,
PARAM_REQUEST_LIST then PARAM_REQUEST_READ for any index it missed; ``param_ftp`` off:
there is no MAVLink FTP here), ``param show``, ``param set`` and ``status ATTITUDE``, and
prints each step with its time. Exit 0 when every step worked. Result in
docs/OPERATOR.md "With QGroundControl or MAVProxy" and docs/PERFORMANCE.md.
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
import sys
import tempfile
import time
from pathlib import Path

from groundstation.simstack import free_udp_port

BIN = Path(sys.executable).parent
STEP_TIMEOUT_S = 30.0


async def _until(stream: asyncio.StreamReader, pattern: str, seen: list[str]) -> re.Match[str]:
    rx = re.compile(pattern)
    async with asyncio.timeout(STEP_TIMEOUT_S):
        while True:
            line = (await stream.readline()).decode(errors="replace")
            if not line:
                raise RuntimeError(f"MAVProxy ended before {pattern!r}")
            seen.append(line.rstrip())
            m = rx.search(line)
            if m is not None:
                return m


async def main() -> int:
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TMPDIR=tmp)
        gs = await asyncio.create_subprocess_exec(
            str(BIN / "groundstation"),
            *("mavlink", f"udpout:127.0.0.1:{port}", "--sim", "--no-plot", "--log", tmp),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.DEVNULL,
            env=env,
        )
        mp = await asyncio.create_subprocess_exec(
            str(BIN / "mavproxy.py"),
            *("--master", f"udpin:127.0.0.1:{port}", "--cmd", "set param_ftp 0"),
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            cwd=tmp,
            env=env,
        )
        assert mp.stdin is not None and mp.stdout is not None
        seen: list[str] = []
        t0 = time.monotonic()
        ok = True

        def step(name: str, detail: str) -> None:
            print(f"{time.monotonic() - t0:6.2f} s  {name}: {detail}", flush=True)

        async def say(cmd: str) -> None:
            assert mp.stdin is not None
            mp.stdin.write((cmd + "\n").encode())
            await mp.stdin.drain()

        try:
            m = await _until(mp.stdout, r"Detected vehicle (\d+):(\d+)", seen)
            step("connected", f"vehicle {m.group(1)}:{m.group(2)}")
            t = time.monotonic()
            await say("param fetch")
            m = await _until(mp.stdout, r"Received (\d+) parameters", seen)
            step("param fetch", f"{m.group(1)} parameters in {time.monotonic() - t:.2f} s")
            await say("param show ATC_ANGLE_KP")
            m = await _until(mp.stdout, r"ATC_ANGLE_KP\s+(\S+)", seen)
            step("param show", f"ATC_ANGLE_KP = {m.group(1)}")
            await say("param set ATC_ANGLE_KP 8.5")  # MAVProxy sends it from its idle loop
            await _until(mp.stdout, r"AP: mavlink_param_set: .*\(ATC_ANGLE_KP\)", seen)
            await say("param fetch ATC_ANGLE_KP")  # then read it back from the controller
            m = await _until(mp.stdout, r"ATC_ANGLE_KP = (\S+)", seen)
            applied = float(m.group(1))
            ok = ok and abs(applied - 8.5) < 1e-4
            step("param set", f"ATC_ANGLE_KP 8.5 -> the controller reports {applied:g}")
            await say("status ATTITUDE")
            m = await _until(mp.stdout, r"ATTITUDE \{.*roll : (\S+), pitch : (\S+),", seen)
            step("status ATTITUDE", f"roll {m.group(1)} pitch {m.group(2)} rad")
        except (TimeoutError, RuntimeError) as exc:
            ok = False
            print(f"FAILED: {exc or 'timeout'}; MAVProxy's last lines:", *seen[-15:], sep="\n  ")
        finally:
            with_exit = mp.returncode is None
            if with_exit:
                await say("exit")
                try:
                    await asyncio.wait_for(mp.wait(), 10)
                except TimeoutError:
                    mp.kill()
                    await mp.wait()
            gs.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(gs.wait(), 15)
            except TimeoutError:
                gs.kill()
                await gs.wait()
    print("mavproxy_check:", "ok" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(asyncio.run(main()))
