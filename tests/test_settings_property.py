"""Random settings inside their declared ranges: no exception escapes the localizer, and no
non-finite number reaches a results file (issue: a ``pixel_sigma`` of 1e-300 once gave ``ok``
frames with NaN poses). The ranges are read from the settings models themselves, so a new
setting is drawn as soon as it is declared."""

from __future__ import annotations

import math
import re
import typing

import annotated_types
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from cloudvslam.assembly import load_map, make_localizer, started_backend
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.evaluation import evaluate
from cloudvslam.geometry import is_rigid
from cloudvslam.pipeline import ground_truth_of
from cloudvslam.playback import run_sequence
from cloudvslam.results import FRAME_LOG_FILE, TRAJECTORY_FILE, localized_trajectory, write_run
from cloudvslam.types import PoseSource, Status

# What the localizer computes with; backend and playback choose where and when it runs.
SECTIONS = ("match", "verify", "search", "retrieval", "pose")
NON_FINITE = re.compile(r"(?i)\b(nan|inf|infinity)\b")


def _limits(field: FieldInfo) -> tuple[float, float, bool, bool]:
    """(low, high, low excluded, high excluded) of a numeric setting."""
    low = high = math.nan
    low_open = high_open = False
    for item in field.metadata:
        if isinstance(item, annotated_types.Gt):
            low, low_open = float(item.gt), True
        elif isinstance(item, annotated_types.Ge):
            low = float(item.ge)
        elif isinstance(item, annotated_types.Lt):
            high, high_open = float(item.lt), True
        elif isinstance(item, annotated_types.Le):
            high = float(item.le)
    return low, high, low_open, high_open


def value_strategy(field: FieldInfo) -> st.SearchStrategy | None:
    """Values inside a setting's declared range (None: a free-form string, left default)."""
    kinds = typing.get_args(field.annotation) or (field.annotation,)
    if typing.get_origin(field.annotation) is typing.Literal:
        return st.sampled_from(kinds)
    optional = type(None) in kinds
    if bool in kinds:
        return st.booleans()
    low, high, low_open, high_open = _limits(field)
    if int in kinds:
        strategy = st.integers(int(low) + low_open, int(high) - high_open)
    elif float in kinds:
        strategy = st.floats(
            low, high, exclude_min=low_open, exclude_max=high_open, allow_nan=False
        )
    else:
        return None
    return st.none() | strategy if optional else strategy


def section_strategy(model: type[BaseModel]) -> st.SearchStrategy[dict]:
    drawn = {name: value_strategy(field) for name, field in model.model_fields.items()}
    return st.fixed_dictionaries({name: s for name, s in drawn.items() if s is not None})


def config_strategy() -> st.SearchStrategy[dict]:
    fields = LocalizationConfig.model_fields
    return st.fixed_dictionaries(
        {name: section_strategy(fields[name].annotation) for name in SECTIONS}
    )


@pytest.fixture(scope="module")
def room(small_room, small_room_db, small_room_lap):
    return open_dataset(small_room), load_map(small_room_db), small_room_db, small_room_lap


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow is a bug, not noise
@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,  # the same examples in every CI run
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(sections=config_strategy())
def test_random_settings_in_range_never_raise_nor_write_a_non_finite_number(
    room, tmp_path, sections
):
    dataset, loaded, database, lap = room
    # Drawn inside the declared ranges, so a refusal here is a range that lies.
    config = make_settings(LocalizationConfig, sections)
    selection = FrameSelection(lap, lap + 9, 3)
    with started_backend(config, database, loaded) as backend:
        localizer = make_localizer(loaded, config, backend)
        record = run_sequence(
            dataset, localizer, selection, with_depth=localizer.pose_mode is PoseSource.RGBD
        )
    assert len(record.results) == len(selection.indices(len(dataset)))
    for result in record.results:
        assert result.status is not Status.ERROR, result.message  # an exception of ours
        if result.world_from_cam is not None:
            assert is_rigid(result.world_from_cam), result
        if result.world_covariance is not None:
            assert np.all(np.isfinite(result.world_covariance)), result
    truth_ns, truth_poses = ground_truth_of(dataset, selection)
    stamps, poses = localized_trajectory(record.results)
    evaluation = evaluate(stamps, poses, truth_ns, truth_poses, record.results, record.wall_s)
    folder = tmp_path / f"run-{abs(hash(repr(sections)))}"
    write_run(
        folder,
        record.results,
        config.model_dump(mode="json"),
        {"e": evaluation.to_dict()},
        dataset.rig,
    )
    for name in (TRAJECTORY_FILE, FRAME_LOG_FILE):
        text = (folder / name).read_text()
        assert not NON_FINITE.search(text), f"{name}: {NON_FINITE.search(text)!r} in {sections}"
