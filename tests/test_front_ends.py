"""Every front-end writes `cloudvslam localize`'s results for the same frames (7-Scenes
500:700:4, the ROS tests' queries): `fleet` loads depth as localize does (the RGB-D pose) and
writes the dataset's convention (7-Scenes: the depth camera's poses); a robot of `serve`
(`--backend remote`) writes the same bytes. The ROS 1 and ROS 2 nodes, on these frames:
tests/ros/test_nodes.py and tests/ros2/test_ros2_nodes.py (their folders hold colour-camera
poses, the same trajectory as `evaluate` reads them: ``testing.front_ends``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from testing.front_ends import assert_same_trajectory

from cloudvslam.assembly import load_map, started_backend
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection
from cloudvslam.errors import DatasetError
from cloudvslam.fleet import RobotSpec, run_fleet
from cloudvslam.pipeline import evaluate_path, localize_dataset
from cloudvslam.remote.server import LocalizationServer
from cloudvslam.results import (
    FRAME_LOG_FILE,
    METRICS_FILE,
    TRAJECTORY_FILE,
    read_json,
    write_run,
)
from cloudvslam.types import PoseSource

QUERIES = "500:700:4"  # tests/ros*/ QUERIES
LOG_COLUMNS = ("frame_index", "status", "pose_source", "best_landmark", "inliers", "tx", "tz", "qw")


def poses_in_log(folder: Path) -> list[tuple[str, ...]]:
    with (folder / FRAME_LOG_FILE).open() as file:
        return [tuple(row[column] for column in LOG_COLUMNS) for row in csv.DictReader(file)]


@pytest.fixture(scope="module")
def localized(seven_scenes, seven_scenes_db, tmp_path_factory):
    out = tmp_path_factory.mktemp("front_ends") / "localize"
    selection = FrameSelection.parse(QUERIES)
    return localize_dataset(seven_scenes, seven_scenes_db, out, LocalizationConfig(), selection)


def test_fleet_writes_what_localize_writes(localized, seven_scenes, seven_scenes_db, tmp_path):
    robot = RobotSpec(name="kinect", dataset=seven_scenes, frames=QUERIES, realtime=False)
    [run] = run_fleet([robot], seven_scenes_db, LocalizationConfig(), tmp_path / "fleet")
    folder = tmp_path / "fleet" / "kinect"
    assert {result.pose_source for result in run.record.results if result.localized} == {
        PoseSource.RGBD
    }
    assert (folder / TRAJECTORY_FILE).read_bytes() == (localized.out / TRAJECTORY_FILE).read_bytes()
    # The frame logs agree but for the timings (measured, so never equal).
    assert poses_in_log(folder) == poses_in_log(localized.out)
    assert run.evaluation.success_of_queries == localized.evaluation.success_of_queries


def test_a_robot_of_serve_writes_what_localize_writes(
    localized, seven_scenes, seven_scenes_db, tmp_path
):
    config = LocalizationConfig()
    loaded = load_map(seven_scenes_db)
    with started_backend(config, seven_scenes_db, loaded) as backend:
        server = LocalizationServer(loaded, config, backend, "127.0.0.1", 0)
        thread = server.start()
        try:
            address = f"{server.address[0]}:{server.address[1]}"
            robot = make_settings(
                LocalizationConfig, {"backend": {"name": "remote", "address": address}}
            )
            localize_dataset(
                seven_scenes, None, tmp_path / "remote", robot, FrameSelection.parse(QUERIES)
            )
        finally:
            server.stop()
            thread.join(timeout=10)
    written = (tmp_path / "remote" / TRAJECTORY_FILE).read_bytes()
    assert written == (localized.out / TRAJECTORY_FILE).read_bytes()
    assert poses_in_log(tmp_path / "remote") == poses_in_log(localized.out)


def test_colour_camera_poses_are_scored_in_the_ground_truths_convention(
    localized, seven_scenes, tmp_path
):
    """A folder of colour-camera poses (as a ROS node writes, knowing no rig) says so, and
    `evaluate` scores it as localize's own folder of depth-camera poses."""
    colour = tmp_path / "colour"
    write_run(colour, localized.record.results, {}, {}, None)
    assert read_json(colour / METRICS_FILE)["trajectory"]["camera"] == "color"
    assert read_json(localized.out / METRICS_FILE)["trajectory"]["camera"] == "depth"
    assert_same_trajectory(colour, localized.record.results, seven_scenes)
    scored = evaluate_path(colour, seven_scenes)
    assert scored.success_of_queries == localized.evaluation.success_of_queries
    want = localized.evaluation
    np.testing.assert_allclose(
        [scored.translation_m.median, scored.translation_m.max, scored.rotation_deg.median],
        [want.translation_m.median, want.translation_m.max, want.rotation_deg.median],
        atol=1e-6,
    )


def test_a_malformed_trajectory_section_is_named(localized, seven_scenes, tmp_path):
    folder = tmp_path / "bad"
    write_run(folder, localized.record.results, {}, {}, None)
    metrics = read_json(folder / METRICS_FILE)
    metrics["trajectory"] = {"camera": "depth", "color_from_depth": [[1.0, 2.0]]}
    (folder / METRICS_FILE).write_text(json.dumps(metrics))
    with pytest.raises(DatasetError, match=r"bad: metrics.json's trajectory section"):
        evaluate_path(Path(folder), seven_scenes)
