"""The authenticated UDP envelope and sessions (PROTOCOL.md section 5), key files.

Datagram layout::

    +----------------------+-------------+------------------+
    | frame (12..512 B)    | counter u64 | tag (16 B)       |
    +----------------------+-------------+------------------+
    tag = HMAC-SHA256(key, direction | frame | counter)[:16]
    direction = 0x55 'U' ground station -> relay, 0x44 'D' relay -> ground station

:func:`seal`, :func:`open_datagram` and :class:`Opener` are pure. The handshake
(HELLO / CHALLENGE / JOIN) is sealed with the long-term key K and counter 0
(:func:`seal_handshake`); :func:`session_key` derives S from both nonces, and a
:class:`Session` seals and opens the rest with S: :class:`SessionCounter` is the
sender's counter (µs since S was derived), :class:`Freshness` the receiver's
replay and staleness rules. Clocks are injected, nothing here does I/O except
the key files. Checks run cheapest first (size, magic, length field, then the
HMAC, then the counter), so junk costs little.

Session key and counters::

    S = HMAC-SHA256(K, b"quadlink-session-v2" | nonce_g | nonce_r)
    sender:   counter = max(previous + 1, µs since it derived S)
    receiver: drop counter <= highest accepted                       (replay)
              d = µs since it derived S - counter
              d_min = min d of the last 100 accepted
              drop d > d_min + max_age                               (stale)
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
from collections import Counter, deque
from collections.abc import Callable
from enum import IntEnum
from hashlib import sha256
from pathlib import Path

from shared.defaults import MAX_AGE_S
from shared.errors import SharedError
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


def datagram_counter(datagram: bytes) -> int | None:
    """The counter field of a datagram of a plausible size (None otherwise), unverified.

    Only to choose the key to verify with: counter 0 is the handshake (k = K), any
    other counter a session (k = S). The tag decides everything else.
    """
    n = len(datagram)
    if not MIN_DATAGRAM_BYTES <= n <= MAX_DATAGRAM_BYTES:
        return None
    end = n - TAG_LEN_BYTES
    return int.from_bytes(datagram[end - COUNTER_LEN_BYTES : end], "little")


# --------------------------------------------------------------------------- sessions

HANDSHAKE_COUNTER = 0
"""HELLO, CHALLENGE, JOIN (and its answer) and the dial-mode pre-session RELAY_STATUS
are sealed with the long-term key K and this counter; freshness comes from the nonces."""
NONCE_LEN_BYTES = 16
SESSION_KEY_LABEL = b"quadlink-session-v2"
DEFAULT_MAX_AGE_S = MAX_AGE_S
"""A session datagram older than this (relative to the freshest seen) is stale."""
FRESHNESS_WINDOW = 100
"""d_min is the smallest d of the last this many accepted datagrams."""
US_PER_S = 1_000_000


def monotonic_us() -> int:
    """Microseconds of the monotonic clock (any origin; sessions subtract their start)."""
    return time.monotonic_ns() // 1000


def new_nonce() -> bytes:
    """A fresh handshake nonce from the operating system's CSPRNG (``secrets``)."""
    return secrets.token_bytes(NONCE_LEN_BYTES)


def session_key(key: bytes, nonce_g: bytes, nonce_r: bytes) -> bytes:
    """``S = HMAC-SHA256(K, b"quadlink-session-v2" | nonce_g | nonce_r)`` (32 bytes)."""
    if len(nonce_g) != NONCE_LEN_BYTES or len(nonce_r) != NONCE_LEN_BYTES:
        raise ValueError(f"nonces are {NONCE_LEN_BYTES} bytes")
    return hmac.new(key, SESSION_KEY_LABEL + nonce_g + nonce_r, sha256).digest()


class SessionCounter:
    """A sender's counter in a session: ``max(previous + 1, µs since it derived S)``.

    ``clock_us`` is any monotonic microsecond clock; the session starts at its
    value when the counter is made. The first counter is at least 1 (0 is the
    handshake's).
    """

    __slots__ = ("_clock", "_last", "_t0")

    def __init__(self, clock_us: Callable[[], int] = monotonic_us) -> None:
        self._clock = clock_us
        self._t0 = clock_us()
        self._last = HANDSHAKE_COUNTER

    @property
    def last(self) -> int:
        return self._last

    def next(self) -> int:
        self._last = min(max(self._last + 1, self._clock() - self._t0), MAX_COUNTER)
        return self._last


class Freshness:
    """A receiver's counter rules in a session: no replay, nothing stale.

    * ``replay``: a counter not above the highest accepted in the session;
    * ``stale``: with ``d = (µs since this receiver derived S) - counter``, ``d_min``
      the smallest d of the last :data:`FRESHNESS_WINDOW` accepted datagrams, a
      datagram whose d exceeds ``d_min + max_age``. The first datagram of a
      session sets d_min (it cannot be older than the session).

    d_min is kept with a monotonic queue (amortised O(1) per datagram). Pure:
    the clock is injected.
    """

    __slots__ = ("_clock", "_mins", "_n", "_t0", "high", "max_age_us", "window")

    def __init__(
        self,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        clock_us: Callable[[], int] = monotonic_us,
        window: int = FRESHNESS_WINDOW,
    ) -> None:
        if not max_age_s > 0 or window < 1:
            raise ValueError("max_age_s must be > 0 and window >= 1")
        self.max_age_us = round(max_age_s * US_PER_S)
        self.window = window
        self._clock = clock_us
        self._t0 = clock_us()
        self.high = HANDSHAKE_COUNTER
        """The highest counter accepted in the session."""
        self._n = 0
        self._mins: deque[tuple[int, int]] = deque()  # (index, d), d rising

    @property
    def d_min(self) -> int | None:
        return self._mins[0][1] if self._mins else None

    def _d(self, counter: int) -> int:
        return self._clock() - self._t0 - counter

    def check(self, counter: int) -> RejectKind | None:
        """Why ``counter`` is to be dropped (REPLAY, STALE), or None; changes nothing."""
        if counter <= self.high:
            return RejectKind.REPLAY
        if self._mins and self._d(counter) > self._mins[0][1] + self.max_age_us:
            return RejectKind.STALE
        return None

    def accept(self, counter: int) -> None:
        """Record ``counter`` as accepted (after :meth:`check` passed)."""
        d = self._d(counter)
        self.high = counter
        self._n += 1
        mins = self._mins
        while mins and mins[-1][1] >= d:
            mins.pop()
        mins.append((self._n, d))
        while mins[0][0] <= self._n - self.window:
            mins.popleft()


class Session:
    """One session, as one side sees it: the key S, the sender's counter, the receiver's
    freshness and its counted rejects.

    ``inbound`` is the direction this side receives (the relay: UPLINK). Build it
    right when S is derived: both clocks start then.
    """

    def __init__(
        self,
        key: bytes,
        nonce_g: bytes,
        nonce_r: bytes,
        inbound: Direction,
        *,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        clock_us: Callable[[], int] = monotonic_us,
    ) -> None:
        self.nonce_g = nonce_g
        self.nonce_r = nonce_r
        self.key = session_key(key, nonce_g, nonce_r)
        self.inbound = inbound
        self.outbound = Direction.DOWNLINK if inbound == Direction.UPLINK else Direction.UPLINK
        self._opener = Opener(self.key, inbound)
        self.counter = SessionCounter(clock_us)
        self.freshness = Freshness(max_age_s, clock_us)
        self.rejects: Counter[RejectKind] = Counter()
        self.accepted = 0

    def seal(self, frame: bytes) -> bytes:
        return seal(self.key, self.outbound, frame, self.counter.next())

    def open(self, datagram: bytes) -> tuple[bytes, int]:
        """``(frame bytes, counter)`` of a datagram of this session; raises FrameError
        (BAD_SIZE, BAD_MAGIC, BAD_LENGTH, BAD_TAG, REPLAY, STALE). Call
        :meth:`accept` once the frame itself is accepted."""
        frame, counter = self._opener.open(datagram)
        why = self.freshness.check(counter)
        if why is not None:
            raise FrameError(why, f"counter {counter}: {why}")
        return frame, counter

    def accept(self, counter: int) -> None:
        self.freshness.accept(counter)
        self.accepted += 1

    def receive(self, datagram: bytes) -> bytes | None:
        """Open and accept in one step; None (counted in :attr:`rejects`) when dropped."""
        try:
            frame, counter = self.open(datagram)
        except FrameError as exc:
            self.rejects[exc.kind] += 1
            return None
        self.accept(counter)
        return frame


def seal_handshake(key: bytes, direction: Direction, frame: bytes) -> bytes:
    """A handshake datagram (or dial mode's pre-session status): k = K, counter 0."""
    return seal(key, direction, frame, HANDSHAKE_COUNTER)


_TEMP_NAME_TRIES = 16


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


# --------------------------------------------------------------------------- key files


class KeyFileError(SharedError):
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
