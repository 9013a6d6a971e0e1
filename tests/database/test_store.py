import sqlite3

import numpy as np
import pytest

from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database import DatabaseWriter, LandmarkDatabase, LandmarkMap
from cloudvslam.database.schema import SCHEMA_VERSION
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.types import Camera, Features, Landmark

CAMERA = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)


def make_landmarks(count=5, seed=0, with_points=True):
    rng = np.random.default_rng(seed)
    landmarks = []
    for i in range(count):
        n = int(rng.integers(5, 40))
        points = rng.normal(size=(n, 3)).astype(np.float32)
        points[0] = np.nan
        landmarks.append(
            Landmark(
                id=i,
                timestamp_ns=i * 500_000_000,
                world_from_cam=pose_from_rt(
                    rotation_from_quat_xyzw(rng.normal(size=4)), rng.normal(size=3)
                ),
                camera=CAMERA,
                features=Features(
                    rng.uniform(0, 60, (n, 2)).astype(np.float32),
                    rng.integers(0, 256, (n, 32), dtype=np.uint8),
                ),
                points_world=points if with_points else None,
            )
        )
    return landmarks


def write(path, landmarks, **kwargs):
    with DatabaseWriter(path, FeatureSettings(), KeyframeSettings(), **kwargs) as writer:
        for landmark in landmarks:
            writer.add(landmark)


def test_round_trip(tmp_path):
    landmarks = make_landmarks()
    write(tmp_path / "map.db", landmarks)
    with LandmarkDatabase(tmp_path / "map.db") as database:
        assert len(database) == 5
        assert database.feature_settings == FeatureSettings()
        assert database.integrity_problems() == []
        for original, loaded in zip(landmarks, database.iter_landmarks(batch=2), strict=True):
            assert loaded.id == original.id and loaded.timestamp_ns == original.timestamp_ns
            np.testing.assert_allclose(loaded.world_from_cam, original.world_from_cam, atol=1e-12)
            np.testing.assert_array_equal(
                loaded.features.descriptors, original.features.descriptors
            )
            np.testing.assert_array_equal(
                loaded.features.keypoints_uv, original.features.keypoints_uv
            )
            np.testing.assert_array_equal(loaded.points_world, original.points_world)
    landmark_map = LandmarkMap.load(tmp_path / "map.db")
    view = landmark_map.landmark(3)
    np.testing.assert_array_equal(view.features.descriptors, landmarks[3].features.descriptors)
    descriptors, offsets = landmark_map.gather(landmark_map.rows([4, 1]))
    np.testing.assert_array_equal(descriptors[offsets[1] :], landmarks[1].features.descriptors)


def test_refuses_to_overwrite_without_force(tmp_path):
    write(tmp_path / "map.db", make_landmarks(2))
    with pytest.raises(DatabaseError, match=r"exists; pass --force"):
        write(tmp_path / "map.db", make_landmarks(3))
    write(tmp_path / "map.db", make_landmarks(3), overwrite=True)
    assert len(LandmarkDatabase(tmp_path / "map.db")) == 3


def test_an_interrupted_build_leaves_nothing_behind(tmp_path):
    write(tmp_path / "old.db", make_landmarks(2))
    before = (tmp_path / "old.db").read_bytes()
    for target in ("new.db", "old.db"):
        with (
            pytest.raises(KeyboardInterrupt),
            DatabaseWriter(
                tmp_path / target, FeatureSettings(), KeyframeSettings(), overwrite=True
            ) as writer,
        ):
            writer.add(make_landmarks(1)[0])
            raise KeyboardInterrupt
    assert not (tmp_path / "new.db").exists()
    assert (tmp_path / "old.db").read_bytes() == before  # the old database is untouched
    assert sorted(path.name for path in tmp_path.iterdir()) == ["old.db"]  # no partial files


def test_corrupt_and_foreign_files_are_rejected_with_the_path(tmp_path):
    garbage = tmp_path / "garbage.db"
    garbage.write_bytes(b"\x00" * 100 + b"definitely not sqlite" * 50)
    with pytest.raises(DatabaseError, match=r"garbage.db: not a cloudvslam database"):
        LandmarkDatabase(garbage)
    foreign = tmp_path / "foreign.db"
    sqlite3.connect(foreign).execute("CREATE TABLE t (x)").connection.commit()
    with pytest.raises(DatabaseError, match=r"foreign\.db"):
        LandmarkDatabase(foreign)
    with pytest.raises(DatabaseError, match="no such database file"):
        LandmarkDatabase(tmp_path / "missing.db")


def test_wrong_schema_version_is_named(tmp_path):
    path = tmp_path / "map.db"
    write(path, make_landmarks(2))
    connection = sqlite3.connect(path)
    connection.execute("UPDATE metadata SET value = '99' WHERE key = 'schema_version'")
    connection.commit()
    connection.close()
    expected = rf"schema version 99, this cloudvslam reads version {SCHEMA_VERSION}"
    with pytest.raises(DatabaseError, match=expected):
        LandmarkDatabase(path)


def test_a_truncated_blob_is_reported_with_the_landmark(tmp_path):
    path = tmp_path / "map.db"
    write(path, make_landmarks(3))
    connection = sqlite3.connect(path)
    connection.execute("UPDATE landmarks SET descriptors = substr(descriptors, 1, 10) WHERE id = 2")
    connection.commit()
    connection.close()
    database = LandmarkDatabase(path)
    database.read_landmark(1)
    with pytest.raises(DatabaseError, match=r"landmark 2: descriptors blob has 10 bytes"):
        database.read_landmark(2)
    with pytest.raises(DatabaseError, match="landmark 2"):
        LandmarkMap.load(path)


def test_a_truncated_file_is_an_error_not_a_crash(tmp_path):
    path = tmp_path / "map.db"
    write(path, make_landmarks(30))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(DatabaseError):
        LandmarkMap.load(path)


def test_build_database_interrupted_mid_sequence_leaves_no_file(small_room, tmp_path):
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    dataset = open_dataset(small_room)

    class CtrlCAtFrame40(type(dataset)):
        def load_frame(self, index, *, with_depth=True):
            if index >= 40:
                raise KeyboardInterrupt
            return super().load_frame(index, with_depth=with_depth)

    with pytest.raises(KeyboardInterrupt):
        build_database(
            CtrlCAtFrame40(small_room), tmp_path / "map.db", selection=FrameSelection(0, 100)
        )
    assert list(tmp_path.iterdir()) == []
