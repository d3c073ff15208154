"""``groundstation keygen --force`` never writes through a planted symlink (real program)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from shared.envelope import atomic_write, read_key_file, write_key_file

from .helpers import run_gs


async def test_keygen_force_never_follows_a_planted_symlink(tmp_path: Path) -> None:
    keydir = tmp_path / "keys"
    keydir.mkdir()
    key = keydir / "relay.key"
    old = write_key_file(key)
    elsewhere = tmp_path / "other-user"
    elsewhere.mkdir()
    victim = elsewhere / "stolen"  # does not exist: following the link would create it
    existing = elsewhere / "existing"
    existing.write_text("theirs\n")
    # Every temporary name a careless writer would pick, planted as symlinks.
    planted = [keydir / ".relay.key.tmp", keydir / "relay.key.tmp", keydir / ".relay.key.new"]
    for i, p in enumerate(planted):
        p.symlink_to(victim if i % 2 == 0 else existing)
    r = await run_gs("keygen", "--force", str(key))
    assert r.rc == 0, r.err
    assert not victim.exists() and existing.read_text() == "theirs\n"
    st = os.lstat(key)
    assert stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
    assert read_key_file(key) != old
    assert sorted(keydir.iterdir()) == sorted([key, *planted])  # no temporary file left
    for p in planted:
        assert p.is_symlink()


async def test_keygen_force_replaces_a_symlinked_key_not_its_target(tmp_path: Path) -> None:
    target = tmp_path / "target"
    target.write_text("someone else's file\n")
    key = tmp_path / "relay.key"
    key.symlink_to(target)
    old_umask = os.umask(0)
    try:
        r = await run_gs("keygen", "--force", str(key))
    finally:
        os.umask(old_umask)
    assert r.rc == 0, r.err
    assert target.read_text() == "someone else's file\n"
    assert not key.is_symlink() and stat.S_IMODE(key.stat().st_mode) == 0o600


def test_atomic_write_leaves_nothing_behind_on_failure(tmp_path: Path) -> None:
    d = tmp_path / "d"
    d.mkdir()
    target = d / "sub"
    target.mkdir()
    (target / "x").write_text("x")  # replacing a non-empty directory fails
    with pytest.raises(OSError):
        atomic_write(target, b"data")
    assert sorted(p.name for p in d.iterdir()) == ["sub"]
