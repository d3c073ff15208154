"""Relay benchmarks (docs/PERFORMANCE.md, "Relay"). One command per scenario:

    .venv/bin/python bench/relay_bench.py latency [--samples 500] [--baseline CHECKOUT]
    .venv/bin/python bench/relay_bench.py flood   [--seconds 10 --junk-rate 20000]
                                                  [--senders 1 --ports 1]
    .venv/bin/python bench/relay_bench.py knee    [--seconds 5 --rates 20000,...]
    .venv/bin/python bench/relay_bench.py idle    [--seconds 30]

latency: added latency UDP in -> bytes out of a pty, for the real `relay` (datagrams
         of a v2 session: HMAC with the session key, replay and freshness checks,
         frame and message validation, watchdog) and
         for `socat -u UDP4-RECV:... OPEN:pty,raw` doing plain forwarding, in the
         same run: a random order every round, each sample in its own time slot;
         p50/p99 and the ratios. Also measured, to show where the time goes: `relay
         --insecure` (no envelope), an asyncio forwarder (add_reader -> os.write),
         a plain CPython epoll forwarder, and pty-direct (the bench writes into
         the pty itself: the floor of the measurement). --baseline CHECKOUT adds
         the relay of another checkout (sealed and --insecure, its packages first on
         PYTHONPATH), interleaved with the rest: before/after in one run.
flood:   junk datagrams at --junk-rate per second (random bytes, oversize, forged
         tags, replayed HELLOs) plus a session's valid armed SETPOINTs at 10 Hz: every
         valid one must arrive, no failsafe may fire; p99 of the valid.
         --senders N processes share the rate, each sending from --ports source
         ports in turn (a flood from many ports).
knee:    flood at each of --rates (total, --senders 2 --ports 64), valid setpoints at
         10 Hz: how many arrive, failsafes, the relay's CPU; one line per rate.
idle:    a 10 Hz SETPOINT stream: the relay's CPU% and RSS (for a Pi's budget).

Every process is real: the `relay` console script next to sys.executable, socat
from PATH (apt-get install socat), ptys from os.openpty, UDP on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import shutil
import socket
import statistics
import sys
import tempfile
import time
import tty
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from groundstation.simstack import free_udp_port
from shared.envelope import (
    Direction,
    Opener,
    Session,
    seal,
    seal_handshake,
    write_key_file,
)
from shared.handshake import Busy, ClientHandshake, Joined, Reply
from shared.ids import PROTOCOL_V2
from shared.messages import (
    Hello,
    RelayStatus,
    Setpoint,
    decode,
    encode,
)
from shared.stream import StreamDecoder
from tests.relay.helpers import RelayProc

STARTUP_TIMEOUT_S = 10.0
SAMPLE_TIMEOUT_S = 2.0
WARMUP_SAMPLES = 20
"""Samples per target dropped at the start of a latency run."""
BASELINE = "relay@baseline"
LATENCY_TARGETS = (
    "relay",
    "relay-insecure",
    "asyncio-forwarder",
    "python-forwarder",
    "socat",
    "pty-direct",
)
"""``relay`` gets sealed datagrams, the others bare frames; ``pty-direct`` is no forwarder:
the bench writes into the pty itself (the floor of the measurement: pty and reader)."""


# --------------------------------------------------------------------------- parts


class PtyReader:
    """A pty whose master we read; calls ``on_bytes(t, data)`` from the event loop."""

    def __init__(self, on_bytes: Callable[[float, bytes], None]) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.on_bytes = on_bytes
        asyncio.get_running_loop().add_reader(self.master, self._readable)

    def _readable(self) -> None:
        data = os.read(self.master, 65536)
        self.on_bytes(time.perf_counter(), data)

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.master)
        os.close(self.master)
        os.close(self.slave)


async def start_relay(
    tmp: Path,
    serial: str,
    key_path: Path | None,
    *extra: str,
    log_name: str = "relay.log",
    code: Path | None = None,
) -> tuple[asyncio.subprocess.Process, int]:
    """The real `relay`, started as the relay tests start it (``tests/relay/helpers.py``
    ``RelayProc``: NOTIFY_SOCKET, READY, its log ``tmp/log_name``), once its serial side
    is up. ``code``: another checkout whose packages it runs (PYTHONPATH, ahead of this
    one's editable install: a baseline in the same run)."""
    args = ["--serial", serial, "--listen", "127.0.0.1:0"]
    args += ["--key", str(key_path)] if key_path else ["--insecure"]
    args += ["--log-level", "WARNING", *extra]
    env = None if code is None else {"PYTHONPATH": str(code)}
    relay = await RelayProc.start(tmp, *args, env=env, log_name=log_name)
    try:
        await relay.notify.wait_status("serial=up", within=STARTUP_TIMEOUT_S)
    finally:
        await relay.notify.close()  # nothing more to hear: the bench measures the data path
    return relay.proc, relay.listen[1]


async def start_socat(pty_path: str) -> tuple[asyncio.subprocess.Process, int]:
    exe = shutil.which("socat")
    if exe is None:
        raise SystemExit("relay_bench: socat not found (apt-get install socat)")
    port = free_udp_port()
    proc = await asyncio.create_subprocess_exec(
        exe, "-u", f"UDP4-RECV:{port},bind=127.0.0.1", f"OPEN:{pty_path},raw,echo=0"
    )
    return proc, port


ASYNCIO_FORWARDER = """
import asyncio, os, socket, sys
async def main():
    fd = os.open(sys.argv[2], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", int(sys.argv[1])))
    sock.setblocking(False)
    def readable():
        try:
            os.write(fd, sock.recv(600))
        except BlockingIOError:
            pass
    asyncio.get_running_loop().add_reader(sock.fileno(), readable)
    await asyncio.Event().wait()
asyncio.run(main())
"""
"""The floor for a CPython asyncio program: add_reader, UDP -> os.write, nothing else
(the relay reads its socket the same way; asyncio's datagram transport would add a
256 KiB buffer per read)."""

EPOLL_FORWARDER = """
import os, select, socket, sys
fd = os.open(sys.argv[2], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", int(sys.argv[1])))
ep = select.epoll()
ep.register(sock.fileno(), select.EPOLLIN)
while True:
    ep.poll()
    os.write(fd, sock.recv(600))
"""
"""Plain CPython without asyncio: epoll, UDP -> os.write (what the interpreter itself costs)."""


async def start_python_forwarder(
    code: str, pty_path: str
) -> tuple[asyncio.subprocess.Process, int]:
    port = free_udp_port()
    proc = await asyncio.create_subprocess_exec(sys.executable, "-c", code, str(port), pty_path)
    return proc, port


async def stop(proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is None:
        proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), 3)
        except TimeoutError:
            proc.kill()
            await proc.wait()


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


class Arrivals:
    """Collects frames arriving on one pty, by seq, with their arrival time."""

    def __init__(self) -> None:
        self.decoder = StreamDecoder()
        self.by_seq: dict[int, float] = {}
        self.event = asyncio.Event()
        self.count = 0

    def __call__(self, t: float, data: bytes) -> None:
        for f in self.decoder.feed(data):
            self.by_seq.setdefault(f.seq, t)
            self.count += 1
        self.event.set()

    async def wait_seq(self, seq: int) -> float:
        async with asyncio.timeout(SAMPLE_TIMEOUT_S):
            while seq not in self.by_seq:
                self.event.clear()
                await self.event.wait()
        return self.by_seq.pop(seq)


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


async def join(sock: socket.socket, key: bytes, port: int) -> Session:
    """The v2 handshake with the relay at ``port`` (HELLO, CHALLENGE, JOIN): the session.

    The rules are the ground station's own (:class:`shared.handshake.ClientHandshake`);
    v2, as the latency numbers in docs/PERFORMANCE.md were measured (a v3 session forwards
    the same bytes the same way).
    """
    dest = ("127.0.0.1", port)
    opener = Opener(key, Direction.DOWNLINK)
    hs = ClientHandshake(key, version=PROTOCOL_V2)
    loop = asyncio.get_running_loop()
    async with asyncio.timeout(STARTUP_TIMEOUT_S):
        sock.sendto(hs.hello(loop.time()), dest)
        while True:
            data = await loop.sock_recv(sock, 2048)
            try:
                step = hs.answer(decode(opener.open(data)[0]), loop.time())
            except ValueError:
                continue
            if isinstance(step, Reply):
                sock.sendto(step.datagram, dest)
            elif isinstance(step, Joined):
                return step.session
            elif isinstance(step, Busy):
                raise RuntimeError("the relay answered BUSY")


# --------------------------------------------------------------------------- latency


async def bench_latency(args: argparse.Namespace) -> dict[str, object]:
    load0 = [round(x, 2) for x in os.getloadavg()]
    tmp = Path(tempfile.mkdtemp(prefix="relay-bench-"))
    key_path = tmp / "k"
    key = write_key_file(key_path)
    targets: dict[str, tuple[PtyReader, Arrivals, int, bool]] = {}
    procs = []
    names = list(LATENCY_TARGETS)
    if args.baseline is not None:
        names += [BASELINE, BASELINE + "-insecure"]
    sessions: dict[str, Session] = {}
    try:
        for name in names:
            arr = Arrivals()
            pty = PtyReader(arr)
            sealed = name in ("relay", BASELINE)
            if name == "socat":
                proc, port = await start_socat(pty.path)
            elif name == "asyncio-forwarder":
                proc, port = await start_python_forwarder(ASYNCIO_FORWARDER, pty.path)
            elif name == "python-forwarder":
                proc, port = await start_python_forwarder(EPOLL_FORWARDER, pty.path)
            elif name == "pty-direct":
                proc, port = None, 0
            else:
                link = tmp / f"{name}.pty"
                link.symlink_to(pty.path)
                code = args.baseline if name.startswith(BASELINE) else None
                proc, port = await start_relay(
                    tmp, str(link), key_path if sealed else None, log_name=f"{name}.log", code=code
                )
            if proc is not None:
                procs.append(proc)
            targets[name] = (pty, arr, port, sealed)
        sock = udp_socket()
        # socat and the forwarders open their pty when they start: probe until a frame
        # comes through.
        probe = encode(Setpoint(0.0), 65000)
        for plain in ("socat", "asyncio-forwarder", "python-forwarder"):
            _, s_arr, s_port, _ = targets[plain]
            async with asyncio.timeout(STARTUP_TIMEOUT_S):
                while 65000 not in s_arr.by_seq:
                    sock.sendto(probe, ("127.0.0.1", s_port))
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(s_arr.event.wait(), 0.05)
                    s_arr.event.clear()
            s_arr.by_seq.clear()
        for name in targets:
            if targets[name][3]:
                sessions[name] = await join(sock, key, targets[name][2])
        lat: dict[str, list[float]] = {k: [] for k in targets}
        rnd = random.Random(4)
        loop = asyncio.get_running_loop()
        # Every sample has its own slot on an absolute grid, ``interval / len(targets)``
        # apart, so each target gets one datagram per ``interval`` and the previous
        # target has gone back to sleep before the next one is measured (its tail
        # work would otherwise compete for the CPU with the next measurement). The
        # order is a fresh random permutation every round, so no target always
        # follows the same other one.
        slot = args.interval / len(names)
        start = loop.time()
        k = 0
        for i in range(args.samples + WARMUP_SAMPLES):
            order = names[:]
            rnd.shuffle(order)
            for name in order:
                pty, arr, port, sealed = targets[name]
                seq = i & 0xFFFF
                frame = encode(Setpoint(0.0, 0.0, 0.0, float(i % 180), 0), seq)
                data = sessions[name].seal(frame) if sealed else frame
                t0 = time.perf_counter()
                if port:
                    sock.sendto(data, ("127.0.0.1", port))
                else:  # pty-direct: the bench writes the frame into the pty itself
                    os.write(pty.slave, data)
                t1 = await arr.wait_seq(seq)
                if i >= WARMUP_SAMPLES:
                    lat[name].append(t1 - t0)
                k += 1
                await asyncio.sleep(max(0.0, start + k * slot - loop.time()))
        sock.close()
    finally:
        for proc in procs:
            await stop(proc)
        for pty, *_ in targets.values():
            pty.close()
    out: dict[str, object] = {"samples": args.samples, "load_before": load0}
    out["load_after"] = [round(x, 2) for x in os.getloadavg()]
    for name, v in lat.items():
        out[name] = {
            "p50_us": round(pct(v, 50) * 1e6, 1),
            "p99_us": round(pct(v, 99) * 1e6, 1),
            "mean_us": round(statistics.fmean(v) * 1e6, 1),
        }
    base = lat["socat"]
    for name in names:
        if name != "socat":
            out[f"{name}/socat"] = {
                "p50": round(pct(lat[name], 50) / pct(base, 50), 2),
                "p99": round(pct(lat[name], 99) / pct(base, 99), 2),
            }
    # Net of the measuring floor (the bench's own pty reader and the pty itself).
    floor = pct(lat["pty-direct"], 50)
    net = {n: pct(lat[n], 50) - floor for n in ("relay", "socat")}
    out["p50_net_of_pty_direct_us"] = {n: round(v * 1e6, 1) for n, v in net.items()}
    out["relay/socat_p50_net"] = round(net["relay"] / net["socat"], 2) if net["socat"] > 0 else None
    if args.baseline is not None:
        out["baseline"] = str(args.baseline)
        for mine, old in (("relay", BASELINE), ("relay-insecure", BASELINE + "-insecure")):
            out[f"{mine}/{old}"] = {
                "p50": round(pct(lat[mine], 50) / pct(lat[old], 50), 3),
                "p99": round(pct(lat[mine], 99) / pct(lat[old], 99), 3),
            }
    return out


# --------------------------------------------------------------------------- flood


def junk_datagrams(key: bytes, n: int) -> list[bytes]:
    """A mix: random bytes, oversize, and well-formed datagrams with a bad tag (the
    expensive kind: they pass the cheap checks and cost an HMAC each)."""
    rnd = random.Random(1)
    out = []
    frame = encode(Setpoint(0.9, 0.0, 0.0, 0.0, 1), 7)
    hello = seal_handshake(key, Direction.UPLINK, encode(Hello(bytes(16))))  # a recorded one
    for i in range(n):
        kind = i % 4
        if kind == 0:
            out.append(rnd.randbytes(rnd.randint(1, 600)))
        elif kind == 1:
            out.append(rnd.randbytes(1500))
        elif kind == 2:
            good = seal(key, Direction.UPLINK, frame, 10**18 + i)
            out.append(good[:-1] + bytes([good[-1] ^ 0x5A]))
        else:  # genuine, replayed: costs an HMAC, and a CHALLENGE up to 20 a second
            out.append(hello)
    return out


async def read_status(sock: socket.socket, session: Session) -> RelayStatus:
    """The next RELAY_STATUS of the session (the relay sends two a second)."""
    loop = asyncio.get_running_loop()
    with contextlib.suppress(BlockingIOError):
        while True:  # drop the statuses queued during the run: we want a fresh one
            sock.recv(2048)
    async with asyncio.timeout(5):
        while True:
            data = await loop.sock_recv(sock, 2048)
            frame = session.receive(data)
            if frame is not None:
                msg = decode(frame)
                if isinstance(msg, RelayStatus):
                    return msg


async def rejected_by_reason(http_port: int) -> dict[str, int]:
    async with asyncio.timeout(5):
        reader, writer = await asyncio.open_connection("127.0.0.1", http_port)
        writer.write(b"GET /metrics HTTP/1.0\r\n\r\n")
        text = (await reader.read()).decode()
        writer.close()
    out = {}
    for line in text.splitlines():
        if line.startswith("quadlink_relay_datagrams_rejected_total{"):
            reason = line.split('"')[1]
            out[reason] = int(float(line.rsplit(" ", 1)[1]))
    return out


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


async def bench_stream(args: argparse.Namespace, junk_rate: int) -> dict[str, object]:
    tmp = Path(tempfile.mkdtemp(prefix="relay-bench-"))
    key_path = tmp / "k"
    key = write_key_file(key_path)
    arr = Arrivals()
    pty = PtyReader(arr)
    (tmp / "fc").symlink_to(pty.path)
    http_port = free_udp_port()
    proc, port = await start_relay(
        tmp, str(tmp / "fc"), key_path, "--http", f"127.0.0.1:{http_port}"
    )
    sock = udp_socket()
    session = await join(sock, key, port)
    loop = asyncio.get_running_loop()
    sent: dict[int, float] = {}
    lat: list[float] = []
    junk_sent = 0
    junk_secs = 1.0
    dest = ("127.0.0.1", port)

    junk_procs = []
    senders = getattr(args, "senders", 1)
    for _ in range(senders if junk_rate else 0):
        # Separate processes, so that the flood does not slow down our own measuring loop.
        junk_procs.append(
            await asyncio.create_subprocess_exec(
                sys.executable,
                __file__,
                "junk",
                str(port),
                str(junk_rate // senders),
                str(args.seconds + 1.0),
                str(key_path),
                str(getattr(args, "ports", 1)),
                stdout=asyncio.subprocess.PIPE,
            )
        )
    if junk_procs:
        await asyncio.sleep(0.5)  # let the flood reach its rate first

    try:
        cpu0, t0 = cpu_seconds(proc.pid or 0), time.monotonic()
        start = loop.time()
        n = round(args.seconds * 10)
        for k in range(n):
            seq = k & 0xFFFF
            frame = encode(Setpoint(0.3, 0.0, 0.0, 10.0, 1), seq)
            sent[seq] = time.perf_counter()
            sock.sendto(session.seal(frame), dest)
            await asyncio.sleep(max(0.0, start + (k + 1) * 0.1 - loop.time()))
            for s in [s for s in list(sent) if s in arr.by_seq]:
                lat.append(arr.by_seq.pop(s) - sent.pop(s))
        cpu1, t1 = cpu_seconds(proc.pid or 0), time.monotonic()
        # Disarm at once (the next 10 Hz slot), so that the watchdog has no reason to fire.
        sock.sendto(session.seal(encode(Setpoint(0.0), 60000)), dest)
        rss = rss_kib(proc.pid or 0)
        for jp in junk_procs:
            out, _ = await asyncio.wait_for(jp.communicate(), 10)
            n_sent, junk_secs = json.loads(out)
            junk_sent += n_sent
        await asyncio.sleep(0.05)
        for s in [s for s in list(sent) if s in arr.by_seq]:
            lat.append(arr.by_seq.pop(s) - sent.pop(s))
        status = await read_status(sock, session)
        rejected = await rejected_by_reason(http_port)
    finally:
        sock.close()
        await stop(proc)
        pty.close()
    return {
        "seconds": args.seconds,
        "junk_rate_requested": junk_rate,
        "junk_rate_sent": round(junk_sent / junk_secs),
        "junk_sent": junk_sent,
        "valid_sent": n,
        "valid_lost": len(sent),
        "failsafe_count": status.failsafe_count,
        "junk_seen_by_relay": status.rx_rejected,
        "status_uptime_s": status.uptime_ms / 1000,
        "rejected_by_reason": rejected,
        "valid_p50_us": round(pct(lat, 50) * 1e6, 1) if lat else None,
        "valid_p90_us": round(pct(lat, 90) * 1e6, 1) if lat else None,
        "valid_p99_us": round(pct(lat, 99) * 1e6, 1) if lat else None,
        "valid_max_us": round(max(lat) * 1e6, 1) if lat else None,
        "relay_cpu_percent": round(100 * (cpu1 - cpu0) / (t1 - t0), 2),
        "relay_rss_mib": round(rss / 1024, 1),
    }


async def send_junk(port: int, rate: int, seconds: float, key_path: Path, ports: int) -> None:
    """The flood: ``rate`` junk datagrams per second on a 1 ms absolute schedule, from
    ``ports`` source ports in turn."""
    from shared.envelope import read_key_file

    junk = junk_datagrams(read_key_file(key_path), 3000)
    socks = [udp_socket() for _ in range(ports)]
    loop = asyncio.get_running_loop()
    tick = 0.001
    start = loop.time()
    sent = 0
    k = 0
    while loop.time() - start < seconds:
        k += 1
        for _ in range(round(rate * k * tick) - sent):
            with contextlib.suppress(BlockingIOError):
                socks[sent % ports].sendto(junk[sent % len(junk)], ("127.0.0.1", port))
            sent += 1
        await asyncio.sleep(max(0.0, start + k * tick - loop.time()))
    print(json.dumps([sent, loop.time() - start]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="scenario", required=True)
    lat = sub.add_parser("latency")
    lat.add_argument("--samples", type=int, default=500)
    lat.add_argument("--interval", type=float, default=0.01, help="seconds between samples")
    lat.add_argument(
        "--baseline",
        type=Path,
        metavar="CHECKOUT",
        help="also measure the relay of another checkout (e.g. a git worktree of an older"
        " commit), sealed and --insecure, interleaved with this one's in the same run",
    )
    fl = sub.add_parser("flood")
    fl.add_argument("--seconds", type=float, default=10.0)
    fl.add_argument("--junk-rate", type=int, default=20000)
    fl.add_argument("--senders", type=int, default=1, help="flood processes")
    fl.add_argument("--ports", type=int, default=1, help="source ports per flood process")
    kn = sub.add_parser("knee")
    kn.add_argument("--seconds", type=float, default=5.0)
    kn.add_argument("--rates", default="20000,40000,60000,80000,100000,150000")
    kn.add_argument("--senders", type=int, default=2)
    kn.add_argument("--ports", type=int, default=64)
    idle = sub.add_parser("idle")
    idle.add_argument("--seconds", type=float, default=30.0)
    junk = sub.add_parser("junk", help="(internal) the flood sender of 'flood'")
    junk.add_argument("port", type=int)
    junk.add_argument("rate", type=int)
    junk.add_argument("seconds", type=float)
    junk.add_argument("key", type=Path)
    junk.add_argument("ports", type=int, nargs="?", default=1)
    for sp in (lat, fl, idle, kn):
        sp.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.scenario == "junk":
        asyncio.run(send_junk(args.port, args.rate, args.seconds, args.key, args.ports))
        return 0
    if args.scenario == "knee":
        for rate in (int(r) for r in args.rates.split(",")):
            d = asyncio.run(bench_stream(args, rate))
            line = {
                k: d[k]
                for k in (
                    "junk_rate_requested",
                    "junk_rate_sent",
                    "valid_sent",
                    "valid_lost",
                    "failsafe_count",
                    "relay_cpu_percent",
                    "valid_p99_us",
                )
            }
            line["junk_seen_by_relay"] = d["junk_seen_by_relay"]
            print(json.dumps(line), flush=True)
        return 0
    if args.scenario == "latency":
        result = asyncio.run(bench_latency(args))
    elif args.scenario == "flood":
        result = asyncio.run(bench_stream(args, args.junk_rate))
    else:
        result = asyncio.run(bench_stream(args, 0))
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
