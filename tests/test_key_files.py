"""Strict key files, in process and through the real `relay` and `groundstation` programs."""

from __future__ import annotations

import asyncio
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.envelope import KeyFileError, parse_key, read_key_file, write_key_file
from tests.fuzzing import fuzz_examples

BIN = Path(sys.executable).parent
HEX = "0123456789abcdef" * 4
SPACED = "aa" + " " * 60 + "bb"
"""The report's case: ``bytes.fromhex`` skips the spaces and reads a 2-byte key."""


def _content(text: str) -> Callable[[Path], None]:
    def make(path: Path) -> None:
        path.write_text(text, encoding="ascii", newline="")
        path.chmod(0o600)

    return make


def _dir(path: Path) -> None:
    path.mkdir(mode=0o700)


def _fifo(path: Path) -> None:
    os.mkfifo(path, 0o600)


BAD: list[tuple[str, Callable[[Path], None], str]] = [
    ("spaces", _content(SPACED + "\n"), "not a hex digit"),
    ("two_newlines", _content(HEX + "\n\n"), "found 65 characters"),
    ("crlf", _content(HEX + "\r\n"), "a Windows line ending"),
    ("leading_space", _content(" " + HEX), "found 65 characters"),
    ("short", _content("aabb\n"), "found 4 characters"),
    ("empty", _content(""), "found 0 characters"),
    ("long", _content(HEX * 5), "256 bytes or more"),
    ("not_hex", _content("zz" * 32 + "\n"), "not a hex digit"),
    ("directory", _dir, "not a regular file (a directory)"),
    ("fifo", _fifo, "not a regular file (a FIFO)"),
]


def test_parse_key_is_exact() -> None:
    assert parse_key(HEX.encode()) == bytes.fromhex(HEX)
    assert parse_key(HEX.upper().encode() + b"\n") == bytes.fromhex(HEX)
    for bad in (SPACED, HEX + "\n\n", HEX + " ", "\n" + HEX, HEX[:-1] + "\n", HEX + "\r\n"):
        assert parse_key(bad.encode()) is None, bad


@pytest.mark.parametrize(("name", "make", "match"), BAD, ids=[b[0] for b in BAD])
def test_bad_key_files_in_process(
    tmp_path: Path, name: str, make: Callable[[Path], None], match: str
) -> None:
    path = tmp_path / name
    make(path)
    with pytest.raises(KeyFileError, match=re.escape(match)):
        read_key_file(path)


def test_a_good_key_file_with_and_without_newline(tmp_path: Path) -> None:
    a = tmp_path / "a"
    _content(HEX + "\n")(a)
    b = tmp_path / "b"
    _content(HEX)(b)
    assert read_key_file(a) == read_key_file(b) == bytes.fromhex(HEX)
    key = write_key_file(tmp_path / "d")
    assert read_key_file(tmp_path / "d") == key


async def _run(*argv: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec(
        *argv,
        stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        _, err = await asyncio.wait_for(proc.communicate(), 20)  # a FIFO must not hang it
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    assert proc.returncode is not None
    return proc.returncode, err.decode()


@pytest.mark.parametrize(("name", "make", "match"), BAD, ids=[b[0] for b in BAD])
async def test_relay_and_groundstation_refuse_bad_key_files(
    tmp_path: Path, name: str, make: Callable[[Path], None], match: str
) -> None:
    path = tmp_path / name
    make(path)
    relay = (
        str(BIN / "relay"), "--serial", str(tmp_path / "fc"), "--listen", "127.0.0.1:0",
        "--key", str(path), "--state-dir", str(tmp_path / "state"),
    )  # fmt: skip
    gs = (str(BIN / "groundstation"), "modules", "--relay", "127.0.0.1:9", "--key", str(path))
    for argv in (relay, gs):
        rc, err = await _run(*argv)
        assert rc == 2, (argv[0], err)
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert str(path) in err and match in err, err


@settings(max_examples=fuzz_examples(5_000), deadline=None)
@given(
    st.one_of(
        st.binary(max_size=80),
        st.text("0123456789abcdefABCDEF \t\r\n", min_size=60, max_size=70).map(str.encode),
    )
)
def test_parse_key_accepts_exactly_the_format(raw: bytes) -> None:
    key = parse_key(raw)
    ok = re.fullmatch(rb"[0-9a-fA-F]{64}\n?", raw) is not None
    assert (key is not None) == ok
    if key is not None:
        assert len(key) == 32 and key.hex() == raw[:64].decode().lower()
