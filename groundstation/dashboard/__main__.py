"""``python -m groundstation.dashboard replay LOG --dashboard HOST:PORT [--speed X]``."""

from __future__ import annotations

from groundstation.dashboard.cli import main

raise SystemExit(main())
