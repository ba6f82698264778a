"""What the tests need from the machine: skipped with the fix on a developer's machine, a
failure under CI (``CI`` set, as CI services do), where a skipped test would hide a gap."""

from __future__ import annotations

import os

import pytest


def missing(what: str) -> None:
    """Skip (or, under CI, fail) the calling test because ``what`` is not available."""
    if os.environ.get("CI", "").lower() not in ("", "0", "false", "no"):
        pytest.fail(f"{what} (CI is set: a test that needs it must run, not skip)", pytrace=False)
    pytest.skip(what)
