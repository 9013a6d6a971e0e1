"""Tracking against the local map (cloudvslam.tracking), on real data: 7-Scenes redkitchen
with a sparse map (frames 0:250 at 0.5 Hz, 5 keyframes) and queries off its path, where no
single keyframe gives the search enough inliers. The expectation is independent of the code:
the published ground truth."""

import numpy as np
import pytest

from cloudvslam.building import build_database
from cloudvslam.config import BuildConfig, LocalizationConfig, make_settings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.geometry import rotation_angle_deg
from cloudvslam.pipeline import localize_dataset
from cloudvslam.tracking import LocalMap
from cloudvslam.types import Stage, Status

# Inside the tuning split (queries 250:500; the scored split is 500:1000): a stretch the
# search loses against the sparse map.
QUERIES = FrameSelection(318, 342)


@pytest.fixture(scope="module")
def sparse_map(seven_scenes, tmp_path_factory):
    path = tmp_path_factory.mktemp("sparse_map") / "map.db"
    config = make_settings(BuildConfig, {"keyframes": {"rate_hz": 0.5}})
    build_database(open_dataset(seven_scenes), path, config, FrameSelection(0, 250))
    return path


def run(seven_scenes, sparse_map, out, backend=None, **tracking):
    settings = {"tracking": tracking} if tracking else {}
    config = make_settings(LocalizationConfig, {**settings, "backend": backend or {}})
    return localize_dataset(seven_scenes, sparse_map, out, config, QUERIES).record.results


def errors(seven_scenes, result):
    """Translation (m) and rotation (deg) error of a result against the ground truth, both
    in the depth camera's convention (the dataset's)."""
    dataset = open_dataset(seven_scenes)
    truth = dataset.ground_truth(result.frame_index)
    estimate = dataset.rig.dataset_pose(result.world_from_cam)
    rotation = rotation_angle_deg(truth[:3, :3].T @ estimate[:3, :3])
    return float(np.linalg.norm(truth[:3, 3] - estimate[:3, 3])), rotation


def test_frames_the_search_loses_are_tracked_to_within_10_cm(seven_scenes, sparse_map, tmp_path):
    without = run(seven_scenes, sparse_map, tmp_path / "off", enabled=False)
    lost = {result.frame_index for result in without if result.status is Status.LOST}
    assert len(lost) >= 8  # the stretch this test is about

    tracked_run = run(seven_scenes, sparse_map, tmp_path / "on")
    tracked = [result for result in tracked_run if result.stage is Stage.LOCAL_MAP]
    assert {result.frame_index for result in tracked} <= lost
    assert len(tracked) >= len(lost) // 2
    print(f"lost without tracking {sorted(lost)}, tracked {[r.frame_index for r in tracked]}")
    for result in tracked:
        assert result.status is Status.OK and result.inliers >= 30
        assert result.message.startswith("tracked on the local map")
        translation_m, rotation_deg = errors(seven_scenes, result)
        assert translation_m < 0.10 and rotation_deg < 10.0, result.frame_index
    # Before the first tracked frame, every frame is placed as without tracking (after it,
    # the next frames' RGB-D pose also uses the tracked frame's points).
    first_tracked = min(result.frame_index for result in tracked)
    before = [result for result in without if result.frame_index < first_tracked]
    assert any(result.status is Status.OK for result in before)
    for old, new in zip(before, tracked_run, strict=False):
        assert old.status is new.status
        if old.status is Status.OK:
            assert np.array_equal(old.world_from_cam, new.world_from_cam)


def test_a_stale_last_pose_is_not_tracked_from(seven_scenes, sparse_map, tmp_path):
    # 1 ms: every lost frame is at least a frame period (33 ms) after the last placed one.
    results = run(seven_scenes, sparse_map, tmp_path / "stale", max_gap_s=0.001)
    assert not any(result.stage is Stage.LOCAL_MAP for result in results)


def test_the_local_map_pools_the_nearest_keyframes_points(sparse_map):
    landmark_map = LandmarkMap.load(sparse_map)
    position = landmark_map.positions_xyz[2] + np.array([0.05, 0.0, 0.0])
    local = LocalMap.around(landmark_map, position, 3)
    distances = np.linalg.norm(landmark_map.positions_xyz - position, axis=1)
    assert list(local.rows) == list(np.argsort(distances)[:3])
    assert local.rows[0] == 2
    for point, words, owner, index in zip(
        local.points_world, local.words, local.owners, local.indices, strict=True
    ):
        landmark = landmark_map.landmark(int(landmark_map.ids[owner]))
        assert np.array_equal(point, landmark.points_world[index].astype(np.float64))
        assert np.array_equal(words.view(np.uint8), landmark.features.descriptors[index])
    with_depth = sum(
        int(np.isfinite(landmark_map.landmark(int(landmark_map.ids[row])).points_world[:, 0]).sum())
        for row in local.rows
    )
    assert len(local.points_world) == with_depth


def test_worker_processes_track_the_same_poses(seven_scenes, sparse_map, tmp_path):
    inline = run(seven_scenes, sparse_map, tmp_path / "inline")
    process = run(
        seven_scenes, sparse_map, tmp_path / "process", backend={"name": "process", "workers": 2}
    )
    assert any(result.stage is Stage.LOCAL_MAP for result in inline)
    assert [r.stage for r in inline] == [r.stage for r in process]
    for a, b in zip(inline, process, strict=True):
        assert a.status is b.status
        if a.status is Status.OK:
            assert np.array_equal(a.world_from_cam, b.world_from_cam)
