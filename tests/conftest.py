"""Shared fixtures: where the real data lives; under CI its absence is a failure, not a skip."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(
    os.environ.get(
        "CLOUDVSLAM_7SCENES", REPOSITORY.parent / "shared" / "datasets" / "7scenes_redkitchen"
    )
)


def running_in_ci() -> bool:
    """`.ci/run` sets CI=true: then missing data or system parts fail instead of skipping."""
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def skip_or_fail(reason: str) -> None:
    if running_in_ci():
        pytest.fail(f"{reason} (CI=true: optional parts must be present)")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """The 7-Scenes redkitchen sequence of ../shared/datasets."""
    if not (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        skip_or_fail(f"7-Scenes data not found at {SEVEN_SCENES}")
    return SEVEN_SCENES
