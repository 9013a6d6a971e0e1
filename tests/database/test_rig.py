"""Schema 3: the rig in the database, landmark poses stored in the dataset's convention and
handed out as the colour camera's, distortion of the cameras."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database import DatabaseAppender, DatabaseWriter, LandmarkDatabase, LandmarkMap
from cloudvslam.database.export import export_poses
from cloudvslam.datasets.tum import read_trajectory
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import invert_pose, pose_from_rt, pose_from_tum, rotation_from_quat_xyzw
from cloudvslam.types import Camera, CameraRig, Features, Landmark

COLOR = Camera(64, 48, 50.0, 51.0, 31.5, 23.5, k1=-0.12, k2=0.05, p1=0.001, p2=-0.002, k3=0.01)
DEPTH = Camera(64, 48, 56.0, 56.0, 32.0, 24.0)
COLOR_FROM_DEPTH = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.004, -0.004, 0.001, 1.0])), [-0.025, 0.0001, 0.002]
)
RIG = CameraRig(COLOR, DEPTH, COLOR_FROM_DEPTH, "depth")


def landmark(landmark_id: int, seed: int) -> Landmark:
    rng = np.random.default_rng(seed)
    return Landmark(
        landmark_id,
        landmark_id * 500_000_000,
        pose_from_rt(rotation_from_quat_xyzw(rng.normal(size=4)), rng.normal(size=3)),
        COLOR,
        Features(
            rng.uniform(0, 60, (20, 2)).astype(np.float32),
            rng.integers(0, 256, (20, 32), dtype=np.uint8),
        ),
        rng.normal(size=(20, 3)).astype(np.float32),
    )


def write(path, landmarks, rig=RIG):
    with DatabaseWriter(path, FeatureSettings(), KeyframeSettings(), rig=rig) as writer:
        for item in landmarks:
            writer.add(item)


def stored_poses(path) -> np.ndarray:
    connection = sqlite3.connect(path)
    rows = connection.execute("SELECT tx, ty, tz, qx, qy, qz, qw FROM landmarks ORDER BY id")
    poses = np.array([pose_from_tum(np.array(row)) for row in rows])
    connection.close()
    return poses


def test_poses_are_stored_in_the_datasets_convention_and_read_as_the_colour_cameras(tmp_path):
    landmarks = [landmark(i, i) for i in range(3)]
    write(tmp_path / "map.db", landmarks)
    # In the file: world_from_depth = world_from_color @ color_from_depth.
    for original, stored in zip(landmarks, stored_poses(tmp_path / "map.db"), strict=True):
        np.testing.assert_allclose(stored, original.world_from_cam @ COLOR_FROM_DEPTH, atol=1e-12)
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert database.rig == RIG
        assert database.rig.color == COLOR and COLOR.has_distortion
        for original, loaded in zip(landmarks, database.iter_landmarks(), strict=True):
            np.testing.assert_allclose(loaded.world_from_cam, original.world_from_cam, atol=1e-12)
            assert loaded.camera == COLOR
        _, poses = database.poses()
        np.testing.assert_allclose(poses[1], landmarks[1].world_from_cam, atol=1e-12)
    np.testing.assert_allclose(
        LandmarkMap.load(tmp_path / "map.db").world_from_cam[2],
        landmarks[2].world_from_cam,
        atol=1e-12,
    )


def test_export_poses_writes_the_datasets_convention(tmp_path):
    landmarks = [landmark(i, 10 + i) for i in range(3)]
    write(tmp_path / "map.db", landmarks)
    assert export_poses(tmp_path / "map.db", tmp_path / "poses.txt") == 3
    stamps, poses = read_trajectory(tmp_path / "poses.txt")
    assert stamps.tolist() == [item.timestamp_ns for item in landmarks]
    for original, exported in zip(landmarks, poses, strict=True):
        np.testing.assert_allclose(exported, original.world_from_cam @ COLOR_FROM_DEPTH, atol=1e-8)


def test_without_a_rig_the_first_landmarks_camera_is_registered(tmp_path):
    item = landmark(0, 3)
    write(tmp_path / "map.db", [item], rig=None)
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert database.rig == CameraRig.registered(COLOR)
    np.testing.assert_allclose(stored_poses(tmp_path / "map.db")[0], item.world_from_cam)


def test_an_empty_map_has_no_rig_until_landmarks_are_added(tmp_path):
    write(tmp_path / "map.db", [], rig=None)
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert database.rig is None
    with DatabaseAppender(tmp_path / "map.db", RIG) as appender:
        appender.add(landmark(appender.next_id, 4))
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert database.rig == RIG


def test_added_landmarks_take_the_maps_convention(tmp_path):
    write(tmp_path / "map.db", [landmark(0, 5)])
    added = landmark(1, 6)
    # Another sensor's landmarks: stored in the map's convention all the same.
    with DatabaseAppender(tmp_path / "map.db", CameraRig.registered(COLOR)) as appender:
        appender.add(added)
    np.testing.assert_allclose(
        stored_poses(tmp_path / "map.db")[1], added.world_from_cam @ COLOR_FROM_DEPTH, atol=1e-12
    )
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert database.rig == RIG
        np.testing.assert_allclose(
            database.read_landmark(1).world_from_cam, added.world_from_cam, atol=1e-12
        )
        np.testing.assert_allclose(
            invert_pose(database.read_landmark(1).world_from_cam) @ added.world_from_cam,
            np.eye(4),
            atol=1e-12,
        )


def test_the_same_sensor_read_back_agrees_and_another_is_warned_of(tmp_path, caplog):
    write(tmp_path / "map.db", [landmark(0, 5)])
    # The map's own rig as arithmetic on read-back values may give it: a few last bits off.
    nudged = COLOR_FROM_DEPTH.copy()
    nudged[0, 3] += 1.5e-17
    same = CameraRig(COLOR, DEPTH, nudged, "depth")
    assert same != RIG and same.agrees_with(RIG)
    other = CameraRig(
        COLOR, DEPTH, COLOR_FROM_DEPTH @ pose_from_rt(np.eye(3), [1e-3, 0, 0]), "depth"
    )
    assert not other.agrees_with(RIG)
    assert not CameraRig.registered(COLOR).agrees_with(RIG)
    for rig, warned in ((same, False), (other, True)):
        caplog.clear()
        with caplog.at_level("WARNING"), DatabaseAppender(tmp_path / "map.db", rig):
            pass
        assert ("sensor differs" in caplog.text) == warned


def test_a_version_2_database_is_refused_with_rebuild_it(tmp_path):
    write(tmp_path / "map.db", [landmark(0, 7)])
    connection = sqlite3.connect(tmp_path / "map.db")
    connection.execute("UPDATE metadata SET value = '2' WHERE key = 'schema_version'")
    connection.commit()
    connection.close()
    with pytest.raises(DatabaseError, match=r"schema version 2.*reads version 3; rebuild it"):
        LandmarkDatabase(tmp_path / "map.db")
