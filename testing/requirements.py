"""What a test needs from the machine: skip without it, fail under CI (``.ci/run`` sets
CI=true, so that in CI everything really runs)."""

from __future__ import annotations

import os

import pytest


def running_in_ci() -> bool:
    """`.ci/run` sets CI=true: then missing data or system parts fail instead of skipping."""
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def skip_or_fail(reason: str) -> None:
    """Skip the calling test (or module), or under CI fail it: optional parts must be
    present there."""
    if running_in_ci():
        pytest.fail(f"{reason} (CI=true: optional parts must be present)", pytrace=False)
    pytest.skip(reason, allow_module_level=True)
