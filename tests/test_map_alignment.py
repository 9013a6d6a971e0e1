"""A SLAM map's alignment onto a dataset's ground truth: the rigid transform between the map's
frame and the ground truth's is recovered from the map's keyframes alone, in the dataset's
convention (a rig whose ground truth is the depth camera's)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import DatasetError
from cloudvslam.evaluation import MAP_FIT, evaluate
from cloudvslam.geometry import pose_from_rt
from cloudvslam.map_alignment import align_map
from cloudvslam.types import Camera, CameraRig

CAMERA = Camera(64, 48, 50.0, 50.0, 32.0, 24.0)


def pose(rotation_vector, translation) -> np.ndarray:
    return pose_from_rt(cv2.Rodrigues(np.asarray(rotation_vector, float))[0], translation)


COLOR_FROM_DEPTH = pose(np.array([0.0, 0.02, -0.01]), np.array([0.025, 0.0, 0.0]))
RIG = CameraRig(CAMERA, CAMERA, COLOR_FROM_DEPTH, poses_of="depth")


def keyframe_map(world_from_cam: np.ndarray, stamps_ns: np.ndarray) -> LandmarkMap:
    count = len(world_from_cam)
    return LandmarkMap(
        ids=np.arange(count, dtype=np.int64),
        world_from_cam=world_from_cam,
        timestamps_ns=stamps_ns,
        camera_index=np.zeros(count, np.int32),
        cameras=[CAMERA],
        offsets=np.zeros(count + 1, np.int64),
        keypoints_uv=np.zeros((0, 2), np.float32),
        descriptors=np.zeros((0, 32), np.uint8),
        points_world=np.zeros((0, 3), np.float32),
        has_points=np.zeros(count, bool),
    )


def path(count: int, rng: np.random.Generator) -> np.ndarray:
    """Colour-camera poses along a curved walk, turning."""
    poses = []
    for step in range(count):
        angle = 0.15 * step
        position = np.array([np.cos(angle), 0.3 * np.sin(angle), 0.05 * step])
        poses.append(pose([0.0, angle, 0.1], position + rng.normal(0, 1e-3, 3)))
    return np.array(poses)


def test_the_maps_frame_is_recovered_from_its_keyframes_and_scores_the_queries():
    rng = np.random.default_rng(4)
    truth_from_map = pose(np.array([0.3, -1.1, 0.4]), np.array([2.0, -0.5, 1.2]))
    truth_color = path(40, rng)
    stamps = np.arange(40, dtype=np.int64) * 33_333_333
    in_map = np.linalg.inv(truth_from_map) @ truth_color  # what SLAM gives, in its own frame
    truth_dataset = RIG.dataset_pose(truth_color)  # the depth camera's, as 7-Scenes
    keyframes = slice(0, 40, 5)
    alignment = align_map(
        keyframe_map(in_map[keyframes], stamps[keyframes]), stamps, truth_dataset, RIG
    )
    assert alignment.keyframes == 8
    np.testing.assert_allclose(alignment.truth_from_map, truth_from_map, atol=1e-9)
    assert alignment.rmse_m < 1e-9
    # The queries (the other frames), scored after the map's alignment: no error left; without
    # it, everything is metres off.
    queries = np.setdiff1d(np.arange(40), np.arange(40)[keyframes])
    estimates = RIG.dataset_pose(in_map[queries])
    scored = evaluate(
        stamps[queries], estimates, stamps, truth_dataset, alignment=alignment.truth_from_map
    )
    assert scored.aligned and scored.alignment_fit == MAP_FIT
    assert scored.translation_m.max < 1e-9 and scored.ate_aligned_rmse_m < 1e-9
    assert evaluate(stamps[queries], estimates, stamps, truth_dataset).translation_m.median > 1


def test_a_map_of_another_dataset_is_refused():
    rng = np.random.default_rng(5)
    poses = path(6, rng)
    stamps = np.arange(6, dtype=np.int64) * 1_000_000_000
    with pytest.raises(DatasetError, match=r"0 of the map's 6 keyframes have a ground-truth"):
        align_map(keyframe_map(poses, stamps + 10**12), stamps, poses, RIG)
