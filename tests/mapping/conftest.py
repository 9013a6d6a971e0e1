"""The first lap of the synthetic room, mapped without ground truth."""

from __future__ import annotations

import pytest
from mapping_helpers import NoTruth

from cloudvslam.datasets import FrameSelection, open_dataset


@pytest.fixture(scope="session")
def room_first_lap(small_room, small_room_lap):
    """Mapping of the first lap of the small room (10 Hz), without ground truth."""
    from cloudvslam.mapping import map_sequence

    dataset = NoTruth(open_dataset(small_room))
    return map_sequence(dataset, FrameSelection(0, small_room_lap))
