"""``python -m onboard.sitl_watchdog BINARY [ARG...]``: run the SITL; never outlive quad-sim.

quad-sim starts this in a session of its own (so a terminal's Ctrl-C reaches only
quad-sim, which shuts down in order) with its standard input a pipe whose write end
only quad-sim holds. This process starts BINARY (inheriting stdout/stderr, in the
same process group) and waits for the first of:

* end of file on standard input: quad-sim is gone, however it died (even SIGKILL);
* SIGTERM / SIGINT / SIGHUP: quad-sim (or someone) asks it to stop;
* BINARY exits on its own (crash, or a CLI ``save`` that reboots it).

Then it stops BINARY (SIGTERM, SIGKILL after :data:`KILL_AFTER_S`) and exits with
BINARY's status (``128 + signal`` for a signal). No ``prctl``: this works wherever a
pipe closes when its owner dies.
"""

from __future__ import annotations

import asyncio
import signal
import sys

KILL_AFTER_S = 1.0
"""SIGTERM, then SIGKILL if BINARY is still there this long after."""


class _EofProtocol(asyncio.Protocol):
    def __init__(self, eof: asyncio.Event) -> None:
        self.eof = eof

    def data_received(self, data: bytes) -> None:
        pass  # quad-sim never writes; anything that arrives is ignored

    def eof_received(self) -> bool:
        self.eof.set()
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self.eof.set()


async def watch(argv: list[str]) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        loop.add_signal_handler(sig, stop.set)
    await loop.connect_read_pipe(lambda: _EofProtocol(stop), sys.stdin)
    proc = await asyncio.create_subprocess_exec(*argv, stdin=asyncio.subprocess.DEVNULL)
    exited = asyncio.create_task(proc.wait())
    stopped = asyncio.create_task(stop.wait())
    await asyncio.wait({exited, stopped}, return_when=asyncio.FIRST_COMPLETED)
    stopped.cancel()
    if proc.returncode is None:
        proc.terminate()
        try:
            await asyncio.wait_for(asyncio.shield(exited), KILL_AFTER_S)
        except TimeoutError:
            proc.kill()
    rc = await exited
    return 128 - rc if rc < 0 else rc


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:
        sys.stderr.write("usage: python -m onboard.sitl_watchdog BINARY [ARG...]\n")
        return 2
    try:
        return asyncio.run(watch(args))
    except OSError as exc:
        sys.stderr.write(f"sitl_watchdog: {args[0]}: {exc.strerror or exc}\n")
        return 127


if __name__ == "__main__":
    raise SystemExit(main())
