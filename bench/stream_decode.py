"""The stream decoders' cost per frame: the shared scanner against the loop it replaced.

    .venv/bin/python bench/stream_decode.py [--frames 20000] [--chunk 64] [--repeat 7]

quadlink frames (SETPOINT-sized, 40 B) and MSP frames (an RC frame and an attitude
reply) are encoded once, then fed to each decoder in ``--chunk``-byte reads as a serial
port delivers them, clean and with 10 % of the frames corrupted (one byte flipped: the
resync path). ``baseline`` is the quadlink decoder's own loop as it was before
:class:`shared.stream.ByteScanner` (kept here, verbatim, for the comparison); the best
of ``--repeat`` runs is printed in µs per frame, both in the same run.
"""

from __future__ import annotations

import argparse
import random
import time
from collections import Counter
from collections.abc import Callable

from shared import msp
from shared.frame import (
    MAGIC_BYTES,
    MAX_FRAME_LEN,
    Frame,
    FrameError,
    RejectKind,
    check_candidate,
    encode_frame,
    parse_valid,
)
from shared.stream import StreamDecoder

_KEEP_FOR_MAGIC = len(MAGIC_BYTES) - 1


class BaselineDecoder:
    """shared/stream.py's StreamDecoder before the shared scanner (feed and scan only,
    verbatim)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejects: Counter[RejectKind] = Counter()
        self.frames = 0
        self.garbage_bytes = 0

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        out: list[Frame] = []
        view = memoryview(data)
        for off in range(0, len(view), MAX_FRAME_LEN):
            self._buf += view[off : off + MAX_FRAME_LEN]
            self._scan(out)
        return out

    def _scan(self, out: list[Frame]) -> None:
        buf = self._buf
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(MAGIC_BYTES, pos)
            if start < 0:
                keep_from = max(pos, n - _KEEP_FOR_MAGIC)
                self.garbage_bytes += keep_from - pos
                pos = keep_from
                break
            self.garbage_bytes += start - pos
            try:
                length = check_candidate(buf, start)
            except FrameError as exc:
                self.rejects[exc.kind] += 1
                pos = start + 1
                continue
            if length == 0:
                pos = start
                break
            out.append(parse_valid(buf, start, length))
            self.frames += 1
            pos = start + length
        del buf[:pos]


def stream(frames: list[bytes], corrupt: float, rng: random.Random) -> bytes:
    out = bytearray()
    for f in frames:
        b = bytearray(f)
        if rng.random() < corrupt:
            b[rng.randrange(4, len(b))] ^= 0x5A
        out += b
    return bytes(out)


def run(
    makers: list[Callable[[], object]], data: bytes, chunk: int, n: int, repeat: int
) -> list[float]:
    """Best time per frame (µs) of each decoder, the decoders interleaved run by run."""
    best = [float("inf")] * len(makers)
    for _ in range(repeat):
        for i, make in enumerate(makers):
            feed = make().feed  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            for off in range(0, len(data), chunk):
                feed(data[off : off + chunk])
            best[i] = min(best[i], time.perf_counter() - t0)
    return [b / n * 1e6 for b in best]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--chunk", type=int, default=64)
    p.add_argument("--repeat", type=int, default=7)
    a = p.parse_args()
    rng = random.Random(1)
    ql = [
        encode_frame(Frame(cmd=0x10, seq=i & 0xFFFF, status=0, args=bytes(28)))
        for i in range(a.frames)
    ]
    rc = msp.encode_request(200, bytes(16))
    att = msp.encode(108, bytes(6), msp.MspDirection.FROM_FC)
    mf = [rc if i % 2 else att for i in range(a.frames)]
    print(f"{a.frames} frames, {a.chunk}-byte reads, best of {a.repeat} (µs per frame)")
    for label, corrupt in (("clean", 0.0), ("10 % corrupted", 0.1)):
        qd = stream(ql, corrupt, rng)
        base, new = run([BaselineDecoder, StreamDecoder], qd, a.chunk, a.frames, a.repeat)
        md = stream(mf, corrupt, rng)
        (m,) = run([msp.MspDecoder], md, a.chunk, a.frames, a.repeat)
        print(
            f"  {label:15s} quadlink baseline {base:6.2f}  ByteScanner {new:6.2f}"
            f" ({(new / base - 1) * 100:+.0f} %)   MSP ByteScanner {m:6.2f}"
        )


if __name__ == "__main__":
    main()
