"""Files of a run are in the dataset's convention: for 7-Scenes the depth camera's."""

from __future__ import annotations

import numpy as np
import pytest

from cloudvslam.building import build_database
from cloudvslam.config import BuildConfig, LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.tum import read_trajectory
from cloudvslam.geometry import invert_pose, pose_errors, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.pipeline import evaluate_path, localize_dataset
from cloudvslam.results import localized_trajectory, read_frame_log, write_run
from cloudvslam.types import Camera, CameraRig, LocalizationResult, Status

# A rig like a Kinect v1's, with a larger baseline so that conventions cannot be confused:
# the depth camera 6 cm to the colour camera's left, turned by 2 degrees.
COLOR_FROM_DEPTH = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.01, -0.012, 0.004, 1.0])), [-0.06, 0.004, 0.01]
)
RIG = CameraRig(
    Camera(320, 240, 262.5, 262.5, 159.5, 119.5, k1=-0.1, k2=0.05),
    Camera(320, 240, 290.0, 290.0, 160.0, 120.0),
    COLOR_FROM_DEPTH,
    poses_of="depth",
)


def test_a_run_writes_the_depth_cameras_poses(tmp_path):
    world_from_color = pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.1, 0.2, 0.3, 1.0])), [1, 2, 3]
    )
    results = [
        LocalizationResult(7, 7 * 33_333_333, Status.OK, world_from_cam=world_from_color),
        LocalizationResult(8, 8 * 33_333_333, Status.LOST),
    ]
    write_run(tmp_path, results, {}, {}, RIG)
    stamps, poses = read_trajectory(tmp_path / "trajectory.txt")
    expected = world_from_color @ COLOR_FROM_DEPTH  # world_from_depth
    assert stamps.tolist() == [7 * 33_333_333]
    np.testing.assert_allclose(poses[0], expected, atol=1e-8)
    logged = read_frame_log(tmp_path / "frames.csv")
    np.testing.assert_allclose(logged[0].world_from_cam, expected, atol=1e-8)
    assert logged[1].world_from_cam is None
    _, in_memory = localized_trajectory(results, RIG)
    np.testing.assert_allclose(in_memory[0], expected, atol=1e-12)
    # A registered rig changes nothing.
    _, same = localized_trajectory(results, CameraRig.registered(RIG.color))
    np.testing.assert_array_equal(same[0], world_from_color)


@pytest.fixture(scope="module")
def rig_sequence(tmp_path_factory):
    """Two laps of the synthetic room seen by ``RIG``, in the 7-Scenes layout with rig.json."""
    from cloudvslam.synth import SynthSettings, synthesize_rig_sequence

    folder = tmp_path_factory.mktemp("rig") / "scene"
    settings = SynthSettings(scene="room", width=320, height=240, fps=5.0, laps=2)
    synthesize_rig_sequence(folder, settings, RIG)
    return folder


def test_localizing_a_seven_scenes_sequence_writes_its_convention(rig_sequence, tmp_path):
    """Known answer: the pose files hold the depth camera's poses (rig.json says so); the
    trajectory a run writes matches them, not the colour camera's 6 cm away."""
    dataset = open_dataset(rig_sequence)
    assert dataset.format_name == "7scenes" and dataset.rig == RIG
    lap = len(dataset) // 2
    database = tmp_path / "map.db"
    build_database(
        dataset,
        database,
        make_settings(BuildConfig, {"keyframes": {"rate_hz": 10.0}}),
        FrameSelection(0, lap),
    )
    run = localize_dataset(
        rig_sequence,
        database,
        tmp_path / "run",
        make_settings(LocalizationConfig, {}),
        FrameSelection(lap, 2 * lap),
    )
    assert run.evaluation.pose_sources == {"rgbd": run.evaluation.localized}
    assert run.evaluation.localized >= 0.9 * lap
    assert run.evaluation.translation_m.median < 0.005
    stamps, poses = read_trajectory(tmp_path / "run" / "trajectory.txt")
    for stamp, pose in zip(stamps, poses, strict=True):
        index = round(stamp * 30 / 1e9)
        depth_pose = np.loadtxt(rig_sequence / f"frame-{index:06d}.pose.txt")
        color_pose = depth_pose @ invert_pose(COLOR_FROM_DEPTH)
        assert pose_errors(pose, depth_pose)[0] < 0.02
        assert pose_errors(pose, color_pose)[0] > 0.04
    # `cloudvslam evaluate` of the folder against the dataset agrees with the run's own.
    again = evaluate_path(tmp_path / "run", rig_sequence)
    assert again.translation_m.median == pytest.approx(run.evaluation.translation_m.median)
    # The database exports the same convention.
    from cloudvslam.database.export import export_poses

    export_poses(database, tmp_path / "keyframes.txt")
    key_stamps, key_poses = read_trajectory(tmp_path / "keyframes.txt")
    index = round(key_stamps[3] * 30 / 1e9)
    np.testing.assert_allclose(
        key_poses[3], np.loadtxt(rig_sequence / f"frame-{index:06d}.pose.txt"), atol=1e-6
    )
