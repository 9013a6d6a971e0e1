"""The relative pose of an image against a keyframe's points, and its information matrix."""

from __future__ import annotations

import numpy as np

from cloudvslam.geometry import invert_pose, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.kernels import make_kernel
from cloudvslam.mapping.relative import (
    Observation,
    estimate_relative_pose,
    match_descriptors,
    pnp_information,
)
from cloudvslam.mapping.settings import RelativePoseSettings
from cloudvslam.types import Camera, Features

CAMERA = Camera(320, 240, 260.0, 255.0, 159.5, 119.5)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """gtsam's Pose3.Expmap for xi = (rotation, translation), by the closed form."""
    import gtsam

    return gtsam.Pose3.Expmap(xi).matrix()


def scene(seed: int, count: int = 400):
    """Points in the reference camera, a query pose, and the query's pixels of them."""
    rng = np.random.default_rng(seed)
    points = np.column_stack(
        [rng.uniform(-1.5, 1.5, count), rng.uniform(-1.0, 1.0, count), rng.uniform(1.5, 4.0, count)]
    )
    reference_from_query = pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.02, -0.05, 0.01, 1.0])), np.array([0.12, -0.03, 0.08])
    )
    query_from_reference = invert_pose(reference_from_query)
    in_query = points @ query_from_reference[:3, :3].T + query_from_reference[:3, 3]
    uv = np.column_stack(
        [
            CAMERA.fx * in_query[:, 0] / in_query[:, 2] + CAMERA.cx,
            CAMERA.fy * in_query[:, 1] / in_query[:, 2] + CAMERA.cy,
        ]
    )
    return points, reference_from_query, uv, rng


def test_information_matches_a_finite_difference_jacobian():
    points, reference_from_query, uv, rng = scene(0, 60)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    information, rms = pnp_information(points, uv, invert_pose(reference_from_query), CAMERA)

    def residuals(xi):
        query_from_reference = invert_pose(reference_from_query @ exp_se3(xi))
        p = points @ query_from_reference[:3, :3].T + query_from_reference[:3, 3]
        projected = np.column_stack(
            [CAMERA.fx * p[:, 0] / p[:, 2] + CAMERA.cx, CAMERA.fy * p[:, 1] / p[:, 2] + CAMERA.cy]
        )
        return (projected - uv).ravel()

    step = 1e-6
    jacobian = np.column_stack(
        [(residuals(step * e) - residuals(-step * e)) / (2 * step) for e in np.eye(6)]
    )
    r = residuals(np.zeros(6))
    variance = r @ r / (len(r) - 6)
    expected = jacobian.T @ jacobian / variance
    np.testing.assert_allclose(information, expected, rtol=1e-4, atol=1e-6 * expected.max())
    assert abs(rms - np.sqrt(r @ r / len(points))) < 1e-9


def test_relative_pose_recovers_the_true_motion_and_rejects_outliers():
    points, reference_from_query, uv, rng = scene(1)
    descriptors = rng.integers(0, 256, (len(points), 32), dtype=np.uint8)
    order = rng.permutation(len(points))  # the query lists its keypoints in another order
    query_uv = uv[order] + rng.normal(0, 0.3, uv.shape)
    query_uv[:40] = rng.uniform(0, 240, (40, 2))  # 10 % wrong pixels
    query = Features(query_uv.astype(np.float32), descriptors[order])
    reference = Observation(
        0,
        0,
        CAMERA,
        Features(np.zeros((len(points), 2), np.float32), descriptors),
        points.astype(np.float32),
    )
    settings = RelativePoseSettings()
    matches = match_descriptors(make_kernel("numpy"), query, [reference.features], settings)[0]
    assert len(matches) == len(points)
    pose = estimate_relative_pose(reference, query, CAMERA, matches, settings)
    assert pose is not None
    assert 330 <= pose.inliers <= 360
    np.testing.assert_allclose(pose.reference_from_query, reference_from_query, atol=3e-3)
    # The information is that of the 0.3 px noise: the position within a few sigma.
    covariance = np.linalg.inv(pose.information)
    assert np.all(np.sqrt(np.diag(covariance))[3:] < 5e-3)
