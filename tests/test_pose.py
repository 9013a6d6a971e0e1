"""The pose step: auto picks the RGB-D pose where the query has depth; the temporal terms."""

from __future__ import annotations

import numpy as np
import pytest
from testing.pose_inputs import inline_localizer

from cloudvslam.assembly import load_map
from cloudvslam.datasets import open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import invert_pose, pose_errors
from cloudvslam.pose import PoseEstimator, predict_constant_velocity, resolve_pose_mode
from cloudvslam.rgbd_pose import keypoint_depths
from cloudvslam.types import PoseSource, QueryFeatures, Status

localizer_for = inline_localizer


def test_auto_is_rgbd_where_the_query_has_depth_else_pnp(small_room, small_room_db, small_room_lap):
    dataset = open_dataset(small_room)
    localizer = localizer_for(small_room_db)
    assert localizer.pose_mode is PoseSource.RGBD and localizer.needs_depth
    index = small_room_lap + 7
    with_depth = localizer.localize(dataset.load_frame(index, with_depth=True))
    colour_only = localizer_for(small_room_db).localize(dataset.load_frame(index, with_depth=False))
    assert with_depth.status is Status.OK and colour_only.status is Status.OK
    assert with_depth.pose_source is PoseSource.RGBD
    assert colour_only.pose_source is PoseSource.PNP
    truth = dataset.ground_truth(index)
    assert pose_errors(with_depth.world_from_cam, truth)[0] < 0.01
    assert pose_errors(colour_only.world_from_cam, truth)[0] < 0.02
    pnp = localizer_for(small_room_db, pose={"mode": "pnp"})
    assert not pnp.needs_depth
    assert pnp.localize(dataset.load_frame(index, with_depth=True)).pose_source is PoseSource.PNP


def test_a_robot_can_send_keypoint_depths_instead_of_images(
    small_room, small_room_db, small_room_lap
):
    dataset = open_dataset(small_room)
    frame = dataset.load_frame(small_room_lap + 3, with_depth=True)
    localizer = localizer_for(small_room_db)
    features = localizer.extractor.extract(frame.color_bgr, camera=frame.camera)
    depth = keypoint_depths(features.keypoints_uv, frame.depth_m, frame.camera)
    query = QueryFeatures(frame.index, frame.timestamp_ns, frame.camera, features, depth)
    result = localizer.localize_features(query)
    assert result.pose_source is PoseSource.RGBD
    assert pose_errors(result.world_from_cam, frame.world_from_cam)[0] < 0.01


def test_pose_modes_need_points_for_pnp_and_rgbd(small_room_db):
    landmark_map = load_map(small_room_db).landmark_map
    assert resolve_pose_mode("auto", landmark_map) is PoseSource.RGBD
    assert resolve_pose_mode("pnp", landmark_map) is PoseSource.PNP
    assert resolve_pose_mode("landmark", landmark_map) is PoseSource.LANDMARK
    landmark_map.has_points[:] = False
    assert resolve_pose_mode("auto", landmark_map) is PoseSource.LANDMARK
    for mode in ("pnp", "rgbd"):
        with pytest.raises(ConfigError, match=f"--pose {mode} needs landmarks with 3D points"):
            resolve_pose_mode(mode, landmark_map)


def captured_queries(small_room, small_room_db, small_room_lap, count=4):
    """Consecutive lap-2 queries with depth and the ranked candidates their search gave."""
    dataset = open_dataset(small_room)
    localizer = localizer_for(small_room_db)
    captured = []
    original = localizer.pose.estimate

    def spy(query, ranked, use_motion=True, with_covariance=True):
        captured.append((query, list(ranked)))
        return original(query, ranked, use_motion, with_covariance)

    localizer.pose.estimate = spy
    for index in range(small_room_lap + 10, small_room_lap + 10 + count):
        localizer.localize(dataset.load_frame(index, with_depth=True))
    return localizer, captured


def test_the_previous_frame_informs_the_next_only_when_asked_and_recent(
    small_room, small_room_db, small_room_lap
):
    localizer, captured = captured_queries(small_room, small_room_db, small_room_lap)
    landmark_map, settings = localizer.map, localizer.pose.settings
    (first, first_ranked), (second, second_ranked) = captured[0], captured[1]

    def fresh() -> PoseEstimator:
        return PoseEstimator(landmark_map, PoseSource.RGBD, settings, 8.0)

    alone = fresh().estimate(second, second_ranked).world_from_cam
    chained = fresh()
    chained.estimate(first, first_ranked)
    linked = chained.estimate(second, second_ranked).world_from_cam
    assert not np.allclose(linked, alone, atol=1e-9)  # the previous frame took part
    assert pose_errors(linked, alone)[0] < 0.01  # with a small weight
    # Relocalization (use_motion=False) ignores it, as does a frame too far back in time.
    unlinked = fresh()
    unlinked.estimate(first, first_ranked)
    np.testing.assert_allclose(
        unlinked.estimate(second, second_ranked, False).world_from_cam, alone
    )
    stale = fresh()
    stale.estimate(first, first_ranked)
    later = QueryFeatures(
        second.frame_index,
        first.timestamp_ns + int(settings.temporal_max_gap_s * 1e9) + 1,
        second.camera,
        second.features,
        second.keypoint_depth_m,
    )
    np.testing.assert_allclose(stale.estimate(later, second_ranked).world_from_cam, alone)
    off = PoseEstimator(
        landmark_map, PoseSource.RGBD, settings.model_copy(update={"previous_frame_weight": 0}), 8.0
    )
    off.estimate(first, first_ranked)
    np.testing.assert_allclose(off.estimate(second, second_ranked).world_from_cam, alone)


def test_the_motion_prior_pulls_towards_the_constant_velocity_prediction(
    small_room, small_room_db, small_room_lap
):
    localizer, captured = captured_queries(small_room, small_room_db, small_room_lap)
    settings = localizer.pose.settings.model_copy(
        update={"previous_frame_weight": 0.0, "motion_sigma_m": 1e-5, "motion_sigma_deg": 1e-3}
    )
    estimator = PoseEstimator(localizer.map, PoseSource.RGBD, settings, 8.0)
    poses = [estimator.estimate(query, ranked).world_from_cam for query, ranked in captured[:3]]
    free = PoseEstimator(
        localizer.map,
        PoseSource.RGBD,
        settings.model_copy(update={"motion_sigma_m": None}),
        8.0,
    )
    measured = [free.estimate(query, ranked).world_from_cam for query, ranked in captured[:3]]
    # The third frame: predicted from the first two, a very tight prior wins.
    from cloudvslam.pose import _Tracked

    stamps = [query.timestamp_ns for query, _ in captured[:3]]
    prediction = predict_constant_velocity(
        _Tracked(stamps[0], poses[0]), _Tracked(stamps[1], poses[1]), stamps[2]
    )
    assert pose_errors(poses[2], prediction)[0] < pose_errors(measured[2], prediction)[0]
    assert pose_errors(poses[2], prediction)[0] < 1e-3


def test_constant_velocity_prediction():
    from cloudvslam.geometry import pose_from_rt
    from cloudvslam.pose import _Tracked

    def pose_at(t: float) -> np.ndarray:
        angle = 0.1 * t
        rotation = np.array(
            [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
        )
        return pose_from_rt(rotation, [0.2 * t, 0.0, 0.0])

    # Constant body-frame motion from 0 to 1 (in the frame of the pose at 0), applied twice.
    step = invert_pose(pose_at(0)) @ pose_at(1)
    expected = pose_at(1) @ step @ step
    predicted = predict_constant_velocity(
        _Tracked(0, pose_at(0)), _Tracked(1_000, pose_at(1)), 3_000
    )
    np.testing.assert_allclose(predicted, expected, atol=1e-12)
