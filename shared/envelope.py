"""The authenticated UDP envelope (PROTOCOL.md section 5), key files, replay guard.

Datagram layout::

    +----------------------+-------------+------------------+
    | frame (12..512 B)    | counter u64 | tag (16 B)       |
    +----------------------+-------------+------------------+
    tag = HMAC-SHA256(key, direction | frame | counter)[:16]
    direction = 0x55 'U' ground station -> relay, 0x44 'D' relay -> ground station

:func:`seal`, :func:`open_datagram` and :class:`Opener` are pure; :class:`Receiver` adds the
replay guard and reject counters, :class:`CounterSource` the sender's rising
counter. Checks run cheapest first (size, magic, length field, then the HMAC),
so junk costs little.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import logging
import os
import secrets
import stat
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from hashlib import sha256
from pathlib import Path

from shared.frame import (
    MAGIC_BYTES,
    MAX_FRAME_LEN,
    MIN_FRAME_LEN,
    FrameError,
    RejectKind,
)

log = logging.getLogger(__name__)

KEY_LEN_BYTES = 32
TAG_LEN_BYTES = 16
COUNTER_LEN_BYTES = 8
ENVELOPE_OVERHEAD_BYTES = COUNTER_LEN_BYTES + TAG_LEN_BYTES
MIN_DATAGRAM_BYTES = MIN_FRAME_LEN + ENVELOPE_OVERHEAD_BYTES
MAX_DATAGRAM_BYTES = MAX_FRAME_LEN + ENVELOPE_OVERHEAD_BYTES
MAX_COUNTER = 2**64 - 1

_COUNTER = struct.Struct("<Q")


class Direction(IntEnum):
    """The direction byte that goes into the tag, so nothing can be reflected."""

    UPLINK = 0x55  # 'U': ground station -> relay
    DOWNLINK = 0x44  # 'D': relay -> ground station


def _tag(
    key: bytes, direction: Direction, frame: bytes | memoryview, counter_bytes: bytes
) -> bytes:
    mac = hmac.new(key, bytes([direction]), sha256)
    mac.update(frame)
    mac.update(counter_bytes)
    return mac.digest()[:TAG_LEN_BYTES]


def seal(key: bytes, direction: Direction, frame: bytes, counter: int) -> bytes:
    """Wrap one frame's bytes into a datagram."""
    if not 0 <= counter <= MAX_COUNTER:
        raise ValueError("counter does not fit in u64")
    c = _COUNTER.pack(counter)
    return frame + c + _tag(key, direction, frame, c)


class Opener:
    """Checks the envelope of datagrams of one key and direction.

    The HMAC's key schedule is done once, here; each datagram then costs a copy
    of that state instead of a new HMAC (20-25 µs less per datagram on the relay
    with caches as cold as they are between setpoints: docs/PERFORMANCE.md).
    """

    __slots__ = ("_mac",)

    def __init__(self, key: bytes, direction: Direction) -> None:
        self._mac = hmac.new(key, bytes([direction]), sha256)

    def open(self, datagram: bytes) -> tuple[bytes, int]:
        """``(frame bytes, counter)``; raises :class:`~shared.frame.FrameError`.

        Kinds: BAD_SIZE, BAD_MAGIC, BAD_LENGTH or BAD_TAG, checked in that order
        (cheapest first). The counter is not checked against replays: see
        :class:`Receiver`.
        """
        n = len(datagram)
        if not MIN_DATAGRAM_BYTES <= n <= MAX_DATAGRAM_BYTES:
            raise FrameError(RejectKind.BAD_SIZE, f"datagram of {n} bytes")
        if datagram[:4] != MAGIC_BYTES:
            raise FrameError(RejectKind.BAD_MAGIC, "no frame magic")
        frame_len = n - ENVELOPE_OVERHEAD_BYTES
        if datagram[4] | (datagram[5] << 8) != frame_len:
            raise FrameError(RejectKind.BAD_LENGTH, "frame length does not match datagram size")
        signed = n - TAG_LEN_BYTES  # frame and counter
        mac = self._mac.copy()
        mac.update(datagram[:signed])
        if not hmac.compare_digest(mac.digest()[:TAG_LEN_BYTES], datagram[signed:]):
            raise FrameError(RejectKind.BAD_TAG, "authentication tag mismatch")
        return bytes(datagram[:frame_len]), int.from_bytes(datagram[frame_len:signed], "little")


def open_datagram(key: bytes, direction: Direction, datagram: bytes) -> tuple[bytes, int]:
    """Check one datagram's envelope; return ``(frame bytes, counter)`` (see :class:`Opener`)."""
    return Opener(key, direction).open(datagram)


def now_us() -> int:
    """Microseconds since the Unix epoch (wall clock)."""
    return time.time_ns() // 1000


class CounterSource:
    """A sender's counter: ``max(previous + 1, microseconds since the epoch)``."""

    def __init__(self, clock_us: Callable[[], int] = now_us, start: int = 0) -> None:
        self._clock = clock_us
        self._last = start

    @property
    def last(self) -> int:
        return self._last

    def next(self) -> int:
        self._last = max(self._last + 1, self._clock())
        return self._last


class ReplayGuard:
    """The highest counter accepted so far; optionally persisted in a file.

    The file holds the decimal high-water mark and a newline. It is replaced
    atomically (write to a temporary file, fsync, rename, fsync the folder), so
    a crash leaves either the old or the new value, never a torn one.
    """

    def __init__(self, path: Path | None = None) -> None:
        self.path = path
        self.high_water = 0
        self._persisted = 0
        if path is not None:
            self.high_water = self._persisted = self.load(path)

    @staticmethod
    def load(path: Path) -> int:
        """The mark stored in ``path``, 0 when the file does not exist.

        A file that exists but cannot be read as a counter raises ValueError:
        silently starting from 0 would reopen the door to every old datagram.
        """
        try:
            text = path.read_text(encoding="ascii").strip()
        except FileNotFoundError:
            return 0
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: cannot read replay high-water mark: {exc}") from None
        if not text.isdigit() or int(text) > MAX_COUNTER:
            raise ValueError(f"{path}: replay high-water mark {text[:40]!r} is not a counter")
        return int(text)

    def fresh(self, counter: int) -> bool:
        """True when ``counter`` is above every counter accepted so far."""
        return counter > self.high_water

    def accept(self, counter: int) -> None:
        if counter <= self.high_water:
            raise ValueError("counter is not above the high-water mark")
        self.high_water = counter

    @property
    def dirty(self) -> bool:
        """True when the mark in memory is ahead of the one on disk."""
        return self.path is not None and self.high_water != self._persisted

    def persist(self) -> None:
        """Write the mark to :attr:`path` atomically (no-op without a path)."""
        if self.path is None or not self.dirty:
            return
        atomic_write(self.path, f"{self.high_water}\n".encode("ascii"))
        self._persisted = self.high_water


def atomic_write(path: Path, data: bytes, mode: int = 0o600) -> None:
    """Replace ``path`` with ``data`` so that readers see the old or the new file.

    The temporary file is created next to ``path`` under a random name with
    ``O_CREAT | O_EXCL | O_NOFOLLOW`` (a symlink planted at any name, predictable or
    not, is never followed: the open fails and another name is drawn) and gets ``mode``
    with ``fchmod`` on its descriptor (whatever the umask). Then fsync, rename over
    ``path`` (which replaces a symlink at ``path`` itself, never its target), fsync of
    the folder. The temporary file never outlives a failure.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    for _ in range(_TEMP_NAME_TRIES):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
        try:
            fd = os.open(tmp, flags, 0o600)
        except FileExistsError:
            continue
        break
    else:
        raise FileExistsError(errno.EEXIST, "cannot create a temporary file", str(tmp))
    try:
        try:
            os.fchmod(fd, mode)
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


_TEMP_NAME_TRIES = 16


@dataclass
class Receiver:
    """Opens datagrams of one direction: envelope, replay guard, counted rejects."""

    key: bytes
    direction: Direction
    guard: ReplayGuard

    def __post_init__(self) -> None:
        self.rejects: Counter[RejectKind] = Counter()
        self.accepted = 0
        self._opener = Opener(self.key, self.direction)

    def open(self, datagram: bytes) -> bytes | None:
        """The frame bytes of an acceptable datagram, or None (and counted)."""
        try:
            frame, counter = self._opener.open(datagram)
        except FrameError as exc:
            self.rejects[exc.kind] += 1
            return None
        if not self.guard.fresh(counter):
            self.rejects[RejectKind.REPLAY] += 1
            return None
        self.guard.accept(counter)
        self.accepted += 1
        return frame


@dataclass
class Sender:
    """Seals frames of one direction with a rising counter."""

    key: bytes
    direction: Direction
    counter: CounterSource

    def seal(self, frame: bytes) -> bytes:
        return seal(self.key, self.direction, frame, self.counter.next())


# --------------------------------------------------------------------------- key files


class KeyFileError(Exception):
    """A key file that cannot be used; the message names the file and the fix."""


def generate_key() -> bytes:
    return secrets.token_bytes(KEY_LEN_BYTES)


def write_key_file(path: Path, key: bytes | None = None, *, force: bool = False) -> bytes:
    """Write a key file (64 hex characters and a newline, mode 0600); return the key.

    Refuses to overwrite an existing file unless ``force``.
    """
    key = generate_key() if key is None else key
    if len(key) != KEY_LEN_BYTES:
        raise ValueError(f"a key is {KEY_LEN_BYTES} bytes")
    if path.exists() and not force:
        raise KeyFileError(f"{path}: already exists (use --force to replace it)")
    data = (key.hex() + "\n").encode("ascii")
    if force:
        atomic_write(path, data, 0o600)
        return key
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: already exists (use --force to replace it)") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot create key file: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask was
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    return key


KEY_FILE_MAX_BYTES = 2 * KEY_LEN_BYTES + 1
"""A key file is exactly 64 hex digits and an optional newline."""
_HEX_DIGITS = frozenset(b"0123456789abcdefABCDEF")


def _file_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


_KEY_READ_LIMIT = 256


def _what_is_wrong(raw: bytes) -> str:
    text = raw[:-1] if raw.endswith(b"\n") else raw
    if text.endswith(b"\r"):
        return "a Windows line ending (save it with a plain newline)"
    if len(raw) >= _KEY_READ_LIMIT:
        return f"{_KEY_READ_LIMIT} bytes or more"
    if len(text) == 2 * KEY_LEN_BYTES:
        return "a character that is not a hex digit (spaces count)"
    return f"{len(text)} characters"


def parse_key(raw: bytes) -> bytes | None:
    """The key of a key file's content: exactly 64 hex digits, then at most one ``\n``.

    Nothing else (``bytes.fromhex`` alone would take ``"aa" + 60 spaces + "bb"`` as a
    2-byte key)."""
    text = raw[:-1] if raw.endswith(b"\n") else raw
    if len(text) != 2 * KEY_LEN_BYTES or not _HEX_DIGITS.issuperset(text):
        return None
    return bytes.fromhex(text.decode("ascii"))


def read_key_file(path: Path) -> bytes:
    """Read a key file: a regular file (checked before it is opened: a FIFO would block),
    mode 0600 or stricter, exactly 64 hex digits and an optional newline."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise KeyFileError(f"{path}: key file not found") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot open key file: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{path}: not a regular file ({_file_kind(st.st_mode)})")
    try:
        # O_NONBLOCK: should the path turn into a FIFO after the check, open() still returns
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot open key file: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{path}: not a regular file ({_file_kind(st.st_mode)})")
        if st.st_mode & 0o077:
            raise KeyFileError(
                f"{path}: key file is readable by group or others "
                f"(mode {stat.S_IMODE(st.st_mode):04o}); run: chmod 600 {path}"
            )
        raw = b""
        while len(raw) < _KEY_READ_LIMIT:  # enough to say what is wrong with a bad one
            chunk = os.read(fd, _KEY_READ_LIMIT - len(raw))
            if not chunk:
                break
            raw += chunk
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read key file: {exc.strerror}") from None
    finally:
        os.close(fd)
    key = parse_key(raw)
    if key is None:
        raise KeyFileError(
            f"{path}: not a key file: expected exactly {2 * KEY_LEN_BYTES} hex digits and "
            f"an optional newline, found {_what_is_wrong(raw)}"
        )
    return key
