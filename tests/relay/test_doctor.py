"""``relay doctor`` as the operator runs it: the real console script against real parts.

quad-sim on a pty (the project's controller), the groundstation listening for a relay in
dial mode, and Betaflight SITL (``quad-sim --fc betaflight``) before and after
``relay fc-setup``; healthy and broken setups, one line per check, exit 1 on a blocker.
"""

from __future__ import annotations

import asyncio
import os
import socket
from pathlib import Path

import pytest

from tests.relay.bf_stack import GROUNDSTATION, READY_WITHIN_S, RELAY, run, stop_sim
from tests.relay.helpers import QUAD_SIM, make_key
from tests.relay.test_with_quad_sim import QuadSim

pytestmark = pytest.mark.skipif(not os.path.exists(QUAD_SIM), reason="quad-sim not installed")


async def doctor(*args: str, within: float = 30) -> tuple[int, str]:
    return await run(RELAY, "doctor", *args, within=within)


def line(out: str, level: str, name: str) -> str:
    """The one line of check ``name`` at ``level`` (ok / warn / FAIL / skip)."""
    hits = [ln for ln in out.splitlines() if ln.startswith(f"{level:<5} {name}:")]
    assert len(hits) == 1, (level, name, out)
    return hits[0]


async def test_healthy_quad_sim_and_the_broken_setups_one_line_each(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    sim = await QuadSim.start(tmp_path / "fc")
    base = ("--serial", str(tmp_path / "fc"), "--key", str(key_path))
    try:
        rc, out = await doctor(*base, "--listen", "127.0.0.1:0")
        assert rc == 0, out
        assert "ATTITUDE_CTRL" in line(out, "ok", "controller"), out
        assert "(a symlink), read/write" in line(out, "ok", "serial")
        assert "mode 0600" in line(out, "ok", "key")
        assert out.rstrip().endswith("doctor: ready for a bench test")
        # the wrong controller kind: MSP gets no answer from the project's controller
        rc, out = await doctor(*base, "--listen", "127.0.0.1:0", "--fc", "betaflight")
        assert rc == 1 and "MSP_API_VERSION" in line(out, "FAIL", "controller"), out
        # the listen port taken (a relay still running): a blocker that says so
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            port = taken.getsockname()[1]
            rc, out = await doctor(*base, "--listen", f"127.0.0.1:{port}")
        assert rc == 1 and "is the relay still running?" in line(out, "FAIL", "listen"), out
    finally:
        await sim.stop()
    # the controller gone (unplugged): the device is missing, the controller check skipped
    rc, out = await doctor(*base, "--listen", "127.0.0.1:0")
    assert rc == 1 and "does not exist" in line(out, "FAIL", "serial"), out
    assert "no serial device" in line(out, "skip", "controller")
    # a key file others may read
    key_path.chmod(0o644)
    rc, out = await doctor(*base, "--listen", "127.0.0.1:0")
    assert rc == 1 and "0644" in line(out, "FAIL", "key"), out
    # a character device without read/write permission (not as root: root may open anything)
    if os.getuid() != 0:
        rc, out = await doctor("--serial", "/dev/mem", "--insecure", "--listen", "127.0.0.1:0")
        assert rc == 1 and "no read/write permission" in line(out, "FAIL", "serial"), out
    # a kernel name (no udev symlink) is a warning, not a blocker
    rc, out = await doctor("--serial", "/dev/null", "--insecure", "--listen", "127.0.0.1:0")
    assert "not a character device" not in out
    assert "kernel name" in line(out, "warn", "serial"), out


async def test_dial_mode_the_ground_station_answers_or_not(tmp_path: Path) -> None:
    key_path, _ = make_key(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        gs_port = s.getsockname()[1]
    args = ("--serial", "socket://127.0.0.1:9", "--key", str(key_path), "--listen", "127.0.0.1:0")
    peer = ("--peer", f"127.0.0.1:{gs_port}")
    # nobody listening at the peer: a blocker naming it
    rc, out = await doctor(*args, *peer)
    assert rc == 1 and f"no HELLO from 127.0.0.1:{gs_port}" in line(out, "FAIL", "peer"), out
    # the real ground station waiting for a relay to dial in: it answers with a HELLO
    gs = await asyncio.create_subprocess_exec(
        GROUNDSTATION,
        "modules",
        "--listen",
        f"127.0.0.1:{gs_port}",
        "--key",
        str(key_path),
        stdout=asyncio.subprocess.DEVNULL,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        await asyncio.sleep(0)  # the doctor resends its status until the ground station is up
        rc, out = await doctor(*args, *peer)
        assert "answers (a HELLO back)" in line(out, "ok", "peer"), out
    finally:
        if gs.returncode is None:
            gs.kill()
        await gs.wait()


@pytest.mark.betaflight_sitl
@pytest.mark.timeout(600)
async def test_betaflight_sitl_before_and_after_fc_setup(tmp_path: Path) -> None:
    from tests.betaflight import sitl_binary

    key_path, _ = make_key(tmp_path)
    sim = await asyncio.create_subprocess_exec(
        QUAD_SIM,
        "--fc",
        "betaflight",
        "--sitl",
        str(sitl_binary()),
        "--seed",
        "1",
        stdout=asyncio.subprocess.PIPE,
        stderr=(tmp_path / "quad-sim.log").open("wb"),
        cwd=tmp_path,
    )
    try:
        assert sim.stdout is not None
        ready = await asyncio.wait_for(sim.stdout.readline(), READY_WITHIN_S)
        url = ready.decode().split()[1]
        assert url.startswith("socket://"), ready
        args: tuple[str, ...] = ("--fc", "betaflight", "--serial", url, "--key", str(key_path))
        args += ("--listen", "127.0.0.1:0")
        # factory settings: every fc-setup step that is missing is a blocker, with the fix
        rc, out = await doctor(*args)
        assert rc == 1, out
        assert "Betaflight 4.6.0, MSP API 1.47" in line(out, "ok", "controller")
        arm = [ln for ln in out.splitlines() if ln.startswith("FAIL  fc-setup: ARM on AUX1")]
        assert arm and "run relay fc-setup --serial" in arm[0], out
        assert "FAIL  fc-setup: rates" in out and "FAIL  fc-setup: failsafe" in out, out
        rc, setup = await run(RELAY, "fc-setup", "--serial", url, within=30)
        assert rc == 0, setup
        rc, out = await doctor(*args)
        assert rc == 0, out
        assert "no arming-disable flags" in line(out, "ok", "arming"), out
        fs = [ln for ln in out.splitlines() if ln.startswith("ok    fc-setup: failsafe")]
        assert fs and "AUTO-LAND" in fs[0], out
        # fc-setup made for another failsafe than the relay's settings: named, a blocker
        rc, out = await doctor(*args, "--failsafe-power", "0.2")
        assert rc == 1 and "1200 us" in out and "FAIL  fc-setup: failsafe" in out, out
    finally:
        await stop_sim(sim)
