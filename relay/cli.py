"""Console script `relay` (not yet implemented)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("relay: not yet implemented", file=sys.stderr)
    return 3


if __name__ == "__main__":
    raise SystemExit(main())
