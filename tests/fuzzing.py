"""Example budgets for the fuzz tests (see tests/conftest.py for the profiles)."""

from __future__ import annotations

import os

FUZZ_SCALE = 1.0 if os.environ.get("CI") else 0.1
"""CI runs the full budget; a developer's run a tenth of it."""


def fuzz_examples(ci_budget: int) -> int:
    """Examples for a fuzz test whose CI budget is ``ci_budget``."""
    return max(50, int(ci_budget * FUZZ_SCALE))
