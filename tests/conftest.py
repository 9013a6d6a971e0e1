"""Shared fixtures: where the real data lives; under CI its absence is a failure, not a skip."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from testing.requirements import skip_or_fail

REPOSITORY = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(
    os.environ.get(
        "CLOUDVSLAM_7SCENES", REPOSITORY.parent / "shared" / "datasets" / "7scenes_redkitchen"
    )
)


@pytest.fixture(scope="session")
def seven_scenes() -> Path:
    """The 7-Scenes redkitchen sequence of ../shared/datasets."""
    if not (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        skip_or_fail(f"7-Scenes data not found at {SEVEN_SCENES}")
    return SEVEN_SCENES


@pytest.fixture(scope="session")
def small_room(tmp_path_factory) -> Path:
    """A synthetic room, two laps at 320 x 240 and 10 Hz, with ground truth (TUM layout)."""
    from cloudvslam.synth import synthesize

    folder = tmp_path_factory.mktemp("small_room") / "scene"
    synthesize(folder, SMALL_ROOM, workers=1)
    return folder


@pytest.fixture(scope="session")
def tiny_room(tmp_path_factory) -> Path:
    """A synthetic room at 160 x 120 and 2 Hz, one lap of 4 s: 8 frames, each a keyframe (a
    map's pose graph in a second)."""
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings.at_size(160, 120, scene="room", fps=2.0, laps=1, lap_seconds=4.0)
    folder = tmp_path_factory.mktemp("tiny_room") / "scene"
    synthesize(folder, settings, workers=1)
    return folder


@pytest.fixture(scope="session")
def small_room_db(small_room, tmp_path_factory) -> Path:
    """Database of the first lap of ``small_room`` at 2 Hz (with a vocabulary)."""
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    path = tmp_path_factory.mktemp("small_room_db") / "map.db"
    build_database(open_dataset(small_room), path, selection=FrameSelection(0, SMALL_ROOM_LAP))
    return path


@pytest.fixture(scope="session")
def small_room_lap() -> int:
    """First frame of the second lap of ``small_room``."""
    return SMALL_ROOM_LAP


def _small_room_settings():
    from cloudvslam.synth import SynthSettings

    return SynthSettings.at_size(320, 240, scene="room", fps=10.0, lap_seconds=12.0)


SMALL_ROOM = _small_room_settings()
SMALL_ROOM_LAP = int(SMALL_ROOM.fps * SMALL_ROOM.lap_seconds)


@pytest.fixture(scope="session")
def seven_scenes_db(seven_scenes, tmp_path_factory) -> Path:
    """The core issue's database: 7-Scenes frames 0:500 at 2 Hz (every 15th frame)."""
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    path = tmp_path_factory.mktemp("seven_scenes_db") / "map.db"
    build_database(open_dataset(seven_scenes), path, selection=FrameSelection(0, 500))
    return path


@pytest.fixture(scope="session")
def seven_scenes_inline_run(seven_scenes, seven_scenes_db, tmp_path_factory):
    """The 7-Scenes split localized offline with the default settings (inline, the prior on):
    queries 500:1000 against ``seven_scenes_db``; its results folder is ``run.out``. Shared by
    the acceptance test and the backends' whole-split comparisons (one run of ~20 s)."""
    from cloudvslam.config import LocalizationConfig
    from cloudvslam.datasets import FrameSelection
    from cloudvslam.pipeline import localize_dataset

    out = tmp_path_factory.mktemp("seven_scenes_inline") / "run"
    return localize_dataset(
        seven_scenes, seven_scenes_db, out, LocalizationConfig(), FrameSelection(500, 1000)
    )
