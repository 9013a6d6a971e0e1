"""Test-side helpers of the ROS 2 tests (a module name of its own: every conftest is named
``conftest``)."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path


def read_records(path: Path) -> list[dict]:
    """The JSON lines a probe wrote so far."""
    if not path.is_file():
        return []
    lines = path.read_text().splitlines()
    records = []
    for line in lines:
        with contextlib.suppress(ValueError):  # a line being written
            records.append(json.loads(line))
    return records
