"""Streaming frame decoder for byte streams (the serial link). No I/O.

Feed it whatever bytes arrived; it returns the complete frames found so far
and keeps at most one unfinished frame (``MAX_FRAME_LEN - 1`` bytes) buffered.

Resync rule (PROTOCOL.md section 1): scan for the magic; a candidate whose
length is outside 12..512, or whose crc is wrong, is rejected by skipping
**one** byte past the start of its magic and scanning again, so that a
corrupted frame never swallows the good frames behind it. Nothing here
raises on input; every rejection is counted in :attr:`StreamDecoder.rejects`.
"""

from __future__ import annotations

from collections import Counter

from shared.frame import (
    MAGIC_BYTES,
    MAX_FRAME_LEN,
    Frame,
    FrameError,
    RejectKind,
    check_candidate,
    parse_valid,
)

_KEEP_FOR_MAGIC = len(MAGIC_BYTES) - 1


class StreamDecoder:
    """Incremental decoder: ``feed(bytes) -> list[Frame]``."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejects: Counter[RejectKind] = Counter()
        self.frames = 0
        self.garbage_bytes = 0
        """Bytes skipped while looking for a magic (not counted as rejects)."""

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (for example after the link was reopened)."""
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        out: list[Frame] = []
        # Work in slices so that a huge write never grows the buffer without bound.
        view = memoryview(data)
        for off in range(0, len(view), MAX_FRAME_LEN):
            self._buf += view[off : off + MAX_FRAME_LEN]
            self._scan(out)
        return out

    def flush(self) -> list[Frame]:
        """Give up on a frame that never completed, and return what lies behind it.

        Call it when the stream ends or goes quiet (a serial sender writes a
        frame in one go, so a pause in the middle of one means its length field
        was corrupt). The unfinished candidate counts as TRUNCATED and is
        skipped by one byte, exactly like any other bad candidate.
        """
        out: list[Frame] = []
        while len(self._buf) >= len(MAGIC_BYTES) and self._buf.startswith(MAGIC_BYTES):
            self.rejects[RejectKind.TRUNCATED] += 1
            del self._buf[:1]
            self._scan(out)
        return out

    def _scan(self, out: list[Frame]) -> None:
        buf = self._buf
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(MAGIC_BYTES, pos)
            if start < 0:
                # Keep a tail that could be the beginning of a magic.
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
                pos = start  # incomplete: wait for more bytes
                break
            out.append(parse_valid(buf, start, length))
            self.frames += 1
            pos = start + length
        del buf[:pos]


def count_rejects(*counters: Counter[RejectKind]) -> dict[str, int]:
    """Merge reject counters into a plain ``{kind: count}`` dict (for status and metrics)."""
    total: Counter[RejectKind] = Counter()
    for c in counters:
        total.update(c)
    return {str(k): v for k, v in sorted(total.items())}
