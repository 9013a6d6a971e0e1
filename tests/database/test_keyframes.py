"""Which frames become keyframes: by time (the paper's 2 Hz) or by motion."""

import numpy as np
import pytest

from cloudvslam.building import build_database
from cloudvslam.building.build import select_keyframes, select_keyframes_by_motion
from cloudvslam.config import BuildConfig, KeyframeSettings, make_settings
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import pose_from_rt


def yaw(degrees: float) -> np.ndarray:
    angle = np.radians(degrees)
    return np.array(
        [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    )


def test_by_time_every_period():
    stamps = [round(i * 1e9 / 30) for i in range(61)]
    assert select_keyframes(stamps, 2.0) == [0, 15, 30, 45, 60]
    # 4 Hz is 7.5 frames: each keyframe is the first frame a full period after the last one.
    assert select_keyframes(stamps, 4.0) == list(range(0, 61, 8))


def test_by_motion_distance_or_angle_since_the_last_keyframe():
    # 4 cm per frame along x, then turning on the spot by 3 degrees per frame.
    poses = [pose_from_rt(np.eye(3), [0.04 * i, 0, 0]) for i in range(6)]
    poses += [pose_from_rt(yaw(3.0 * k), [0.2, 0, 0]) for k in range(1, 7)]
    poses.insert(3, None)  # a frame without a pose is never a keyframe
    chosen = select_keyframes_by_motion(poses, 0.1, 10.0)
    # Positions: 0 (start), 4 = 0.12 m, then 4 + ... : 0.20 m at 6 is 0.08 from 4, not yet;
    # the turns reach 12 degrees at the 4th turn (position 10).
    assert chosen == [0, 4, 10]
    assert select_keyframes_by_motion(poses, 0.1, None) == [0, 4]
    assert select_keyframes_by_motion(poses, None, 5.0) == [0, 8, 10, 12]


def test_settings_by_motion():
    assert not KeyframeSettings().by_motion
    assert KeyframeSettings(min_distance_m=0.1).by_motion
    assert KeyframeSettings(min_angle_deg=10.0).by_motion
    with pytest.raises(ConfigError, match="min_distance_m"):
        make_settings(BuildConfig, {"keyframes": {"min_distance_m": -1.0}})


def test_a_database_built_by_motion(small_room, small_room_lap, tmp_path):
    dataset = open_dataset(small_room)
    config = make_settings(BuildConfig, {"keyframes": {"min_distance_m": 0.5}})
    summary = build_database(
        dataset, tmp_path / "map.db", config, FrameSelection(0, small_room_lap)
    )
    with LandmarkDatabase(tmp_path / "map.db") as database:
        _, poses = database.poses()
        assert database.keyframe_settings.min_distance_m == 0.5
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    # Each keyframe is the first frame 0.5 m from the previous one (frames 10 Hz apart).
    assert np.all(steps >= 0.5) and np.all(steps < 0.75)
    assert summary.keyframes == len(poses)
