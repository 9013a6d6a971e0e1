"""Mapping a synthetic room without ground truth: poses, keyframes, database, sessions, safety."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from mapping_helpers import NoTruth, aligned_ate, positions_of

from cloudvslam.building import add_to_database, build_database
from cloudvslam.building.build import resolve_pose_source
from cloudvslam.database import LandmarkDatabase
from cloudvslam.database.export import export_poses
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.tum import read_trajectory
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import transform_points


def test_mapping_matches_ground_truth_it_never_read(room_first_lap, small_room, small_room_lap):
    truth = positions_of(open_dataset(small_room), room_first_lap)
    error, _ = aligned_ate(room_first_lap.world_from_cam[:, :3, 3], truth)
    assert error < 0.02
    # Keyframes at least at the database's 2 Hz (every 5th frame at 10 Hz), more on motion.
    stamps = room_first_lap.timestamps_ns
    assert len(stamps) >= small_room_lap // 5
    assert np.diff(stamps).max() <= 500_000_000 + 1_000_000
    assert room_first_lap.summary.tracking.lost == 0


def test_build_database_with_slam_poses(small_room, small_room_lap, tmp_path):
    dataset = NoTruth(open_dataset(small_room))
    path = tmp_path / "map.db"
    summary = build_database(dataset, path, selection=FrameSelection(0, 60), poses="slam")
    assert summary.pose_source == "slam" and summary.landmarks == summary.keyframes > 0
    truth = open_dataset(small_room)
    with LandmarkDatabase(path) as database:
        landmarks = list(database.iter_landmarks())
        assert '"poses": "slam"' in database.metadata["source"]
    stamps = {truth.timestamp_ns(i): i for i in range(60)}
    truth_xyz = np.array([truth.ground_truth(stamps[k.timestamp_ns])[:3, 3] for k in landmarks])
    estimate_xyz = np.array([k.world_from_cam[:3, 3] for k in landmarks])
    error, alignment = aligned_ate(estimate_xyz, truth_xyz)
    assert error < 0.02
    # The landmarks' 3D points lie where the ground-truth camera saw them (same alignment).
    first = landmarks[0]
    valid = np.isfinite(first.points_world[:, 0])
    truth_pose = truth.ground_truth(stamps[first.timestamp_ns])
    depth = np.linalg.norm(first.points_world[valid] - first.world_from_cam[:3, 3], axis=1)
    assert np.allclose(
        np.linalg.norm(
            transform_points(alignment, first.points_world[valid]) - truth_pose[:3, 3], axis=1
        ),
        depth,
        atol=0.03,
    )


class NoneTruth(NoTruth):
    def ground_truth(self, index: int):
        return None


def test_auto_chooses_ground_truth_where_there_is_some(small_room):
    dataset = open_dataset(small_room)
    assert resolve_pose_source(dataset, None, "auto").source == "gt"
    assert resolve_pose_source(NoneTruth(dataset), None, "auto").source == "slam"
    assert resolve_pose_source(NoTruth(dataset), None, "slam").source == "slam"  # never probes
    with pytest.raises(ConfigError, match="ROS bag"):
        resolve_pose_source(dataset, None, "tf")
    with pytest.raises(ConfigError, match="unknown"):
        resolve_pose_source(dataset, None, "lidar")


class LateTruth(NoTruth):
    """Ground truth from frame ``first`` on, as when motion capture starts late."""

    def __init__(self, inner, first: int) -> None:
        super().__init__(inner)
        self.first = first

    def ground_truth(self, index: int):
        return self.inner.ground_truth(index) if index >= self.first else None


def test_auto_takes_ground_truth_that_starts_late_and_says_how_much_there_is(small_room):
    dataset = open_dataset(small_room)
    frames = len(dataset)
    choice = resolve_pose_source(LateTruth(dataset, 5), None, "auto")
    assert choice.source == "gt"
    assert (
        choice.reason
        == f"chosen by auto: {frames - 5} of {frames} selected frames have ground truth"
    )
    # Most of this selection lacks it: mapped from the images.
    selection = FrameSelection(0, 9)
    assert resolve_pose_source(LateTruth(dataset, 5), selection, "auto").source == "slam"
    assert resolve_pose_source(LateTruth(dataset, 4), selection, "auto").source == "gt"


def test_auto_samples_a_long_selection_evenly(small_room, monkeypatch):
    from cloudvslam.building import build

    dataset = LateTruth(open_dataset(small_room), 0)
    monkeypatch.setattr(build, "AUTO_PROBES", 4)
    asked = []
    original = dataset.ground_truth
    monkeypatch.setattr(
        dataset, "ground_truth", lambda index: asked.append(index) or original(index)
    )
    choice = resolve_pose_source(dataset, FrameSelection(0, 10), "auto")
    assert asked == [0, 3, 6, 9]
    assert choice.reason == (
        "chosen by auto: 4 of 4 selected frames (sampled evenly from 10) have ground truth"
    )


class RepeatedImages(NoTruth):
    """The room with some frames' colour or depth image replaced by the previous frame's, as
    a recorder fills dropped frames (7-Scenes redkitchen has 90 colour and 91 depth copies)."""

    def __init__(self, inner, colour: set[int], depth: set[int]) -> None:
        super().__init__(inner)
        self.colour, self.depth = colour, depth

    def load_frame(self, index: int, *, with_depth: bool = True):
        frame = self.inner.load_frame(index, with_depth=with_depth)
        if index in self.colour or index in self.depth:
            previous = self.inner.load_frame(index - 1, with_depth=with_depth)
            if index in self.colour:
                frame.color_bgr = previous.color_bgr.copy()
            if index in self.depth and with_depth:
                frame.depth_m = previous.depth_m.copy()
        return frame


def test_a_frame_repeating_the_previous_image_is_never_a_keyframe(small_room):
    from cloudvslam.mapping import map_sequence
    from cloudvslam.mapping.settings import MappingSettings

    # At 10 Hz the 2 Hz keyframes fall on about every 5th frame: the copies are put there.
    colour, depth = {5, 15, 25}, {10, 20}
    dataset = RepeatedImages(open_dataset(small_room), colour, depth)
    result = map_sequence(dataset, FrameSelection(0, 30))
    frames = [k.observation.frame_index for k in result.keyframes]
    assert not set(frames) & (colour | depth)
    assert result.summary.tracking.repeated_images == len(colour | depth)
    # The next frame with fresh images takes the keyframe's place.
    assert {6, 11, 16, 21, 26} <= set(frames)
    allowed = MappingSettings.model_validate({"tracking": {"keyframes_from_repeated_images": True}})
    old = map_sequence(dataset, FrameSelection(0, 30), allowed)
    assert {k.observation.frame_index for k in old.keyframes} & (colour | depth)


def interrupt_at(phase: str, after: int = 1):
    def progress(current: str, done: int, total: int) -> None:
        if current == phase and done >= after:
            raise KeyboardInterrupt

    return progress


@pytest.mark.parametrize("phase", ["tracking", "optimization", "keyframes"])
def test_an_interrupted_slam_build_leaves_no_database(small_room, tmp_path, phase):
    path = tmp_path / "map.db"
    with pytest.raises(KeyboardInterrupt):
        build_database(
            NoTruth(open_dataset(small_room)),
            path,
            selection=FrameSelection(0, 30),
            poses="slam",
            progress=interrupt_at(phase, 20 if phase == "tracking" else 1),
        )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("phase", ["tracking", "keyframes"])
def test_an_interrupted_slam_add_leaves_the_database_intact(
    small_room, small_room_db, small_room_lap, tmp_path, phase
):
    path = tmp_path / "map.db"
    shutil.copy(small_room_db, path)
    before = path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        add_to_database(
            NoTruth(open_dataset(small_room)),
            path,
            FrameSelection(small_room_lap, small_room_lap + 30),
            poses="slam",
            progress=interrupt_at(phase, 10 if phase == "tracking" else 1),
        )
    with LandmarkDatabase(path) as database:
        assert database.integrity_problems() == []
    assert path.read_bytes() == before


def test_a_second_session_is_mapped_into_the_first_ones_frame(small_room, small_room_lap, tmp_path):
    truth = open_dataset(small_room)
    path = tmp_path / "map.db"
    first = build_database(
        NoTruth(truth), path, selection=FrameSelection(0, small_room_lap), poses="slam"
    )
    first_xyz = first.mapping.world_from_cam[:, :3, 3]
    _, alignment = aligned_ate(first_xyz, positions_of(truth, first.mapping))
    second = add_to_database(
        NoTruth(truth), path, FrameSelection(small_room_lap, 2 * small_room_lap), poses="slam"
    )
    assert second.landmarks > 0
    assert second.mapping.summary.edges.get("relocalization", 0) >= 1
    added_xyz = transform_points(alignment, second.mapping.world_from_cam[:, :3, 3])
    residual = np.linalg.norm(added_xyz - positions_of(truth, second.mapping), axis=1)
    assert np.sqrt(np.mean(residual**2)) < 0.03
    with LandmarkDatabase(path) as database:
        assert len(database) == first.landmarks + second.landmarks


def test_export_poses_round_trip(small_room_db, tmp_path):
    count = export_poses(small_room_db, tmp_path / "poses.txt")
    stamps, poses = read_trajectory(tmp_path / "poses.txt")
    with LandmarkDatabase(small_room_db) as database:
        ids, expected = database.poses()
        expected_stamps = [landmark.timestamp_ns for landmark in database.iter_landmarks()]
    assert count == len(ids) == len(stamps)
    np.testing.assert_array_equal(stamps, expected_stamps)
    np.testing.assert_allclose(poses, expected, atol=1e-8)


def test_cli_builds_with_slam_and_exports(small_room, tmp_path):
    from typer.testing import CliRunner

    from cloudvslam.cli import app

    runner = CliRunner()
    out = tmp_path / "map.db"
    result = runner.invoke(
        app, ["build-db", str(small_room), "--out", str(out), "--frames", "0:30", "--poses", "slam"]
    )
    assert result.exit_code == 0, result.output
    assert "poses: slam" in result.output and "loops:" in result.output
    assert out.with_suffix(".map.png").is_file()
    result = runner.invoke(app, ["db", "export-poses", str(out), str(tmp_path / "poses.txt")])
    assert result.exit_code == 0, result.output
    assert len(read_trajectory(tmp_path / "poses.txt")[0]) > 0


def test_an_empty_selection_is_an_error_and_writes_nothing(small_room, tmp_path):
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset
    from cloudvslam.errors import ConfigError

    with pytest.raises(ConfigError, match="holds no frame"):
        build_database(
            open_dataset(small_room), tmp_path / "map.db", selection=FrameSelection(5, 5)
        )
    assert not (tmp_path / "map.db").exists()
