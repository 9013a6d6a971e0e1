"""The search state machine: neighbourhood, expansion, full-database fallback, lost frames."""

import numpy as np

from cloudvslam.assembly import task_settings_of
from cloudvslam.backends.inline import inline_backend
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.database import LandmarkMap
from cloudvslam.features import FeatureExtractor
from cloudvslam.localization import Localizer
from cloudvslam.pose import EstimatedPose
from cloudvslam.types import (
    Camera,
    Features,
    Landmark,
    PoseSource,
    QueryFeatures,
    Stage,
    Status,
)

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)


def floor_map(seed=0, rows=6, columns=10, spacing=0.5):
    """Landmarks on a floor grid with random descriptors and 3D points."""
    rng = np.random.default_rng(seed)
    landmarks = []
    for index in range(rows * columns):
        pose = np.eye(4)
        pose[:3, 3] = [(index % columns) * spacing, (index // columns) * spacing, 1.2]
        landmarks.append(
            Landmark(
                id=index,
                timestamp_ns=index,
                world_from_cam=pose,
                camera=CAMERA,
                features=Features(
                    rng.uniform(0, 600, (200, 2)).astype(np.float32),
                    rng.integers(0, 256, (200, 32), dtype=np.uint8),
                ),
                points_world=rng.normal(size=(200, 3)).astype(np.float32),
            )
        )
    return LandmarkMap.from_landmarks(landmarks)


def make_localizer(landmark_map, **overrides):
    config = make_settings(LocalizationConfig, overrides)
    backend = inline_backend(landmark_map, task_settings_of(config))
    return Localizer.from_config(landmark_map, backend, FeatureExtractor(), config)


def unmatchable_query(seed=9):
    rng = np.random.default_rng(seed)
    return QueryFeatures(
        0,
        0,
        CAMERA,
        Features(
            rng.uniform(0, 600, (300, 2)).astype(np.float32),
            rng.integers(0, 256, (300, 32), dtype=np.uint8),
        ),
    )


def test_a_query_that_cannot_match_expands_then_searches_everything():
    landmark_map = floor_map()
    localizer = make_localizer(
        landmark_map, search={"radius_m": 0.6, "growth": 2.0, "max_failures": 2}
    )
    localizer.prior_xyz = np.array([2.0, 1.0, 1.2])
    result = localizer.localize_features(unmatchable_query())
    assert result.status is Status.LOST
    assert result.rounds == 3  # neighbourhood, expanded, full
    assert result.stage is Stage.FULL
    assert result.landmarks_searched == len(landmark_map)  # each landmark searched once
    parts = [entry.split(":")[0] for entry in result.workers.split()]
    assert any(part.startswith("n") for part in parts) and any(
        part.startswith("e") for part in parts
    )
    assert any(part.startswith("f") for part in parts)
    np.testing.assert_array_equal(localizer.prior_xyz, [2.0, 1.0, 1.2])  # lost: prior kept


def test_max_failures_sets_the_number_of_neighbourhood_rounds():
    landmark_map = floor_map()
    localizer = make_localizer(landmark_map, search={"radius_m": 0.3, "max_failures": 3})
    localizer.prior_xyz = np.array([2.0, 1.0, 1.2])
    result = localizer.localize_features(unmatchable_query())
    assert result.rounds == 4 and result.stage is Stage.FULL
    assert result.landmarks_searched == len(landmark_map)


def test_without_a_prior_the_whole_database_is_searched_at_once():
    landmark_map = floor_map()
    localizer = make_localizer(landmark_map)
    result = localizer.localize_features(unmatchable_query())
    assert result.rounds == 1 and result.stage is Stage.FULL
    assert result.landmarks_searched == len(landmark_map)


def landmark_copy_query(landmark_map, row=23):
    """A query that sees exactly what landmark ``row`` saw, its 3D points made consistent."""
    target = landmark_map.landmark(row)
    rng = np.random.default_rng(1)
    points_cam = rng.uniform([-1, -0.8, 2], [1, 0.8, 4], (200, 3))
    uv = np.column_stack(
        [
            CAMERA.fx * points_cam[:, 0] / points_cam[:, 2] + CAMERA.cx,
            CAMERA.fy * points_cam[:, 1] / points_cam[:, 2] + CAMERA.cy,
        ]
    )
    landmark_map.points_world[landmark_map.offsets[row] : landmark_map.offsets[row + 1]] = (
        points_cam + target.position_xyz
    )
    return QueryFeatures(
        0, 0, CAMERA, Features(uv.astype(np.float32), target.features.descriptors.copy())
    )


def test_a_pose_that_is_not_finite_and_rigid_is_never_ok():
    landmark_map = floor_map()
    query = landmark_copy_query(landmark_map)
    localizer = make_localizer(landmark_map, search={"radius_m": 0.6})
    for broken in (np.full((4, 4), np.nan), np.diag([2.0, 1.0, 1.0, 1.0])):

        def estimate(query, ranked, use_motion=True, with_covariance=True, pose=broken):
            return EstimatedPose(pose, PoseSource.PNP)

        localizer.pose.estimate = estimate  # an estimator that degenerated
        localizer.prior_xyz = np.array([1.4, 1.1, 1.2])
        result = localizer.localize_features(query)
        assert result.status is Status.LOST and result.world_from_cam is None
        assert "not a finite rigid transform" in result.message
        assert result.best_landmark_id == 23  # the search itself found the landmark
        assert localizer.prior_xyz.tolist() == [1.4, 1.1, 1.2]  # the prior is kept


def test_a_landmark_copy_is_found_in_the_first_neighbourhood():
    landmark_map = floor_map()
    target = landmark_map.landmark(23)  # at (1.5, 1.0)
    # The query sees exactly what landmark 23 saw, with its 3D points consistent: project them.
    rng = np.random.default_rng(1)
    points_cam = rng.uniform([-1, -0.8, 2], [1, 0.8, 4], (200, 3))
    uv = np.column_stack(
        [
            CAMERA.fx * points_cam[:, 0] / points_cam[:, 2] + CAMERA.cx,
            CAMERA.fy * points_cam[:, 1] / points_cam[:, 2] + CAMERA.cy,
        ]
    )
    landmark_map.points_world[landmark_map.offsets[23] : landmark_map.offsets[24]] = (
        points_cam + target.position_xyz
    )
    query = QueryFeatures(
        0, 0, CAMERA, Features(uv.astype(np.float32), target.features.descriptors.copy())
    )
    localizer = make_localizer(landmark_map, search={"radius_m": 0.6})
    localizer.prior_xyz = np.array([1.4, 1.1, 1.2])
    result = localizer.localize_features(query)
    assert result.status is Status.OK and result.stage is Stage.NEIGHBOURHOOD and result.rounds == 1
    assert result.best_landmark_id == 23 and result.inliers > 150
    assert result.landmarks_searched < len(landmark_map)
    np.testing.assert_allclose(result.world_from_cam[:3, 3], target.position_xyz, atol=1e-3)


def test_a_frame_without_features_is_a_status_not_an_exception():
    landmark_map = floor_map()
    localizer = make_localizer(landmark_map)
    from cloudvslam.types import Frame

    black = Frame(3, 100, np.zeros((480, 640, 3), np.uint8), CAMERA)
    result = localizer.localize(black)
    assert result.status is Status.NO_FEATURES and "features" in result.message
    broken = Frame(4, 200, np.zeros((0, 0), np.float32), CAMERA)
    assert localizer.localize(broken).status is Status.ERROR
