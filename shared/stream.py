"""Streaming frame decoder for byte streams (the serial link). No I/O.

Feed it whatever bytes arrived; it returns the complete frames found so far
and keeps at most one unfinished frame (``MAX_FRAME_LEN - 1`` bytes) buffered.

Resync rule (PROTOCOL.md section 1): scan for the magic; a candidate whose
length is outside 12..512, or whose crc is wrong, is rejected by skipping
**one** byte past the start of its magic and scanning again, so that a
corrupted frame never swallows the good frames behind it. Nothing here
raises on input; every rejection is counted in :attr:`StreamDecoder.rejects`.
The loop is :class:`ByteScanner`'s, which :class:`shared.msp.MspDecoder` shares
(``bench/stream_decode.py`` measures it against the loop it replaced).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any, ClassVar, Generic, TypeVar

from shared.frame import (
    MAGIC_BYTES,
    MAX_FRAME_LEN,
    Frame,
    FrameError,
    RejectKind,
    check_candidate,
    parse_valid,
)

F = TypeVar("F")
K = TypeVar("K")


class ByteScanner(Generic[F, K]):
    """The resync loop of a byte-stream decoder, for any framing with a magic.

    ``feed(bytes) -> list[F]``. A subclass gives the framing: :attr:`MAGIC`,
    :attr:`CHUNK` (bytes appended per scan, at least its longest frame), the
    :attr:`TRUNCATED` reject kind, :meth:`_candidate` and :meth:`_parse`. The rule
    (PROTOCOL.md section 1, and the same for MSP): find the magic; a candidate that
    is not a frame is rejected by skipping **one** byte past the start of its magic
    and scanning again, so a corrupted frame never swallows the good frames behind
    it; nothing raises on input; every rejection is counted in :attr:`rejects`.
    Used by :class:`StreamDecoder` (quadlink) and :class:`shared.msp.MspDecoder`.
    """

    MAGIC: ClassVar[bytes]
    CHUNK: ClassVar[int]
    TRUNCATED: ClassVar[Any]
    """The reject kind counted by :meth:`flush` (type K)."""
    REJECT: ClassVar[type[Exception]]
    """What :meth:`_candidate` raises for a candidate that is not a frame; its ``kind``
    attribute is the reject kind (type K)."""

    _scan_cfg: ClassVar[
        tuple[bytes, bytes, int, Callable[..., Any], Callable[..., Any], type[Exception]]
    ]
    """What :meth:`_scan` needs, looked up once per subclass (the quadlink path is hot)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "MAGIC" in cls.__dict__:
            m = cls.MAGIC
            cls._scan_cfg = (m, m[:1], len(m) - 1, cls._candidate, cls._parse, cls.REJECT)

    def __init__(self) -> None:
        self._buf = bytearray()
        self.rejects: Counter[K] = Counter()
        self.frames = 0
        self.garbage_bytes = 0
        """Bytes skipped while looking for a magic (not counted as rejects)."""

    @staticmethod
    def _candidate(buf: bytearray, start: int) -> int:
        """The candidate at ``start`` (its magic matched): its length when a complete,
        valid frame is there, 0 when more bytes are needed; raises :attr:`REJECT` when
        it is not a frame (an exception: free on the hot path, where frames are good)."""
        raise NotImplementedError

    @staticmethod
    def _parse(buf: bytearray, start: int, length: int) -> F:
        """The frame of a candidate :meth:`_candidate` accepted."""
        raise NotImplementedError

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame (for example after the link was reopened)."""
        self._buf.clear()

    def feed(self, data: bytes | bytearray | memoryview) -> list[F]:
        out: list[F] = []
        chunk = self.CHUNK
        if len(data) <= chunk:  # the usual serial read
            self._buf += data
            self._scan(out)
            return out
        # Work in slices so that a huge write never grows the buffer without bound.
        view = memoryview(data)
        for off in range(0, len(view), chunk):
            self._buf += view[off : off + chunk]
            self._scan(out)
        return out

    def flush(self) -> list[F]:
        """Give up on a frame that never completed, and return what lies behind it.

        Call it when the stream ends or goes quiet (a serial sender writes a
        frame in one go, so a pause in the middle of one means its length field
        was corrupt). The unfinished candidate counts as TRUNCATED and is
        skipped by one byte, exactly like any other bad candidate.
        """
        out: list[F] = []
        magic = self.MAGIC
        while len(self._buf) >= len(magic) and self._buf.startswith(magic):
            self.rejects[self.TRUNCATED] += 1
            del self._buf[:1]
            self._scan(out)
        return out

    def _scan(self, out: list[F]) -> None:
        buf = self._buf
        magic, first, keep, candidate, parse, reject = self._scan_cfg
        pos = 0
        while True:
            start = buf.find(magic, pos)
            if start < 0:
                # Keep the longest tail that could be the beginning of a magic.
                n = len(buf)
                i = buf.find(first, max(pos, n - keep))
                while i >= 0 and not magic.startswith(buf[i:]):
                    i = buf.find(first, i + 1)
                keep_from = n if i < 0 else i
                self.garbage_bytes += keep_from - pos
                pos = keep_from
                break
            self.garbage_bytes += start - pos
            try:
                length = candidate(buf, start)
            except reject as exc:
                self.rejects[exc.kind] += 1  # type: ignore[attr-defined]
                pos = start + 1
                continue
            if length == 0:
                pos = start  # incomplete: wait for more bytes
                break
            out.append(parse(buf, start, length))
            self.frames += 1
            pos = start + length
        del buf[:pos]


class StreamDecoder(ByteScanner[Frame, RejectKind]):
    """Incremental quadlink decoder: ``feed(bytes) -> list[Frame]``; holds at most one
    unfinished frame (``MAX_FRAME_LEN - 1`` bytes)."""

    MAGIC = MAGIC_BYTES
    CHUNK = MAX_FRAME_LEN
    TRUNCATED = RejectKind.TRUNCATED
    REJECT = FrameError
    _candidate = staticmethod(check_candidate)
    _parse = staticmethod(parse_valid)


def count_rejects(*counters: Counter[RejectKind]) -> dict[str, int]:
    """Merge reject counters into a plain ``{kind: count}`` dict (for status and metrics)."""
    total: Counter[RejectKind] = Counter()
    for c in counters:
        total.update(c)
    return {str(k): v for k, v in sorted(total.items())}
