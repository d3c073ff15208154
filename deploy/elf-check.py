"""Every ELF file given (a file, or every ELF file under a directory, found by its magic)
is for one machine: ``python3 elf-check.py MACHINE PATH...`` (MACHINE is ELF's
``e_machine``: 183 aarch64, 40 arm, 62 x86-64). One line per file that is not, exit 1;
else a summary line (native extensions ``*.so`` counted apart). Used by
deploy/image-foreign.sh on the committed image: its native code must be the Pi's."""

# ruff: noqa: T201
from __future__ import annotations

import struct
import sys
from pathlib import Path

NAMES = {3: "x86", 40: "arm", 62: "x86-64", 183: "aarch64"}


def machine(path: Path) -> int | None:
    """``e_machine`` of an ELF file, None when it is not one."""
    with path.open("rb") as f:
        head = f.read(20)
    if len(head) < 20 or head[:4] != b"\x7fELF":
        return None
    order = "<" if head[5] == 1 else ">"
    value: int = struct.unpack_from(order + "H", head, 18)[0]
    return value


def main(argv: list[str]) -> int:
    want = int(argv[0])
    files: list[Path] = []
    for arg in argv[1:]:
        p = Path(arg)
        if not p.is_dir():
            files.append(p)
            continue
        for q in sorted(p.rglob("*")):
            if q.is_file() and not q.is_symlink() and machine(q) is not None:
                files.append(q)
    bad = 0
    for f in files:
        m = machine(f)
        if m != want:
            bad += 1
            print(f"elf-check: {f}: {NAMES.get(m, m) if m is not None else 'not ELF'}")
    if not files:
        print("elf-check: no ELF files found", file=sys.stderr)
        return 1
    name = NAMES.get(want, str(want))
    ext = sum(".so" in f.name for f in files)
    print(f"elf-check: {len(files) - bad} of {len(files)} ELF files are {name} ({ext} *.so)")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
