import numpy as np
import pytest

from cloudvslam.geometry import invert_pose, pose_errors, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.rgbd_pose import (
    back_project,
    depth_sigma_m,
    keypoint_depths,
    refine_rgbd,
    rigid_ransac,
)
from cloudvslam.types import Camera

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)


def scene(seed=0, count=300, outlier_share=0.3, pixel_noise=0.5, depth_noise=True):
    """Map points seen by a camera at a known pose; matched keypoints with depth, some wrong.

    Returns:
        cam_from_world, points_world (N, 3), keypoints_uv (N, 2), depth (N,), outlier mask.
    """
    rng = np.random.default_rng(seed)
    world_from_cam = pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.1, -0.2, 0.05, 1.0])), [0.4, -0.3, 1.2]
    )
    cam_from_world = invert_pose(world_from_cam)
    # Points in front of the camera, 0.8 to 4 m away, spread over the image.
    u = rng.uniform(10, 630, count)
    v = rng.uniform(10, 470, count)
    z = rng.uniform(0.8, 4.0, count)
    points_cam = back_project(np.column_stack([u, v]), z, CAMERA)
    points_world = points_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    keypoints_uv = np.column_stack([u, v]) + rng.normal(0, pixel_noise, (count, 2))
    depth = z + (rng.normal(0, 1, count) * depth_sigma_m(z) if depth_noise else 0.0)
    outliers = rng.random(count) < outlier_share
    # Wrong matches: a keypoint somewhere else with that place's depth.
    keypoints_uv[outliers] = np.column_stack(
        [rng.uniform(0, 640, outliers.sum()), rng.uniform(0, 480, outliers.sum())]
    )
    depth[outliers] = rng.uniform(0.8, 4.0, outliers.sum())
    # Some keypoints have no depth (holes of the registered depth map).
    depth[rng.random(count) < 0.1] = np.nan
    return cam_from_world, points_world, keypoints_uv, depth, outliers


def errors(estimate_cam_from_world, truth_cam_from_world):
    return pose_errors(invert_pose(estimate_cam_from_world), invert_pose(truth_cam_from_world))


def test_rigid_ransac_recovers_the_pose_despite_outliers():
    truth, points_world, keypoints_uv, depth, outliers = scene(outlier_share=0.4)
    points_cam = back_project(keypoints_uv, depth, CAMERA)
    estimate = rigid_ransac(points_cam, points_world, threshold_m=0.02, seed=1)
    assert estimate is not None
    translation, rotation = errors(estimate.cam_from_world, truth)
    assert translation < 0.01 and rotation < 0.5
    has_depth = np.isfinite(depth)
    # Nearly every good correspondence with depth is an inlier, nearly no outlier is.
    assert estimate.inliers[has_depth & ~outliers].mean() > 0.9
    assert estimate.inliers[outliers].mean() < 0.05
    assert not estimate.inliers[~has_depth].any()


def test_rigid_ransac_is_exact_without_noise_and_reproducible():
    truth, points_world, keypoints_uv, depth, outliers = scene(
        seed=2, pixel_noise=0.0, depth_noise=False
    )
    points_cam = back_project(keypoints_uv, depth, CAMERA)
    first = rigid_ransac(points_cam, points_world, seed=5)
    second = rigid_ransac(points_cam, points_world, seed=5)
    assert np.array_equal(first.cam_from_world, second.cam_from_world)
    assert np.allclose(first.cam_from_world, truth, atol=1e-9)
    assert np.array_equal(first.inliers, np.isfinite(depth) & ~outliers)


def test_rigid_ransac_needs_three_points():
    points = np.array([[0.0, 0, 1], [1, 0, 1], [np.nan, 0, 1]])
    assert rigid_ransac(points, points) is None


def test_joint_refinement_beats_reprojection_only_refinement():
    # A coarse start (2 cm, 1 degree off), many noisy matches, 30 % outliers.
    translation_errors = {"pnp": [], "joint": []}
    for seed in range(5):
        truth, points_world, keypoints_uv, depth, outliers = scene(seed=10 + seed, pixel_noise=1.0)
        start = (
            pose_from_rt(rotation_from_quat_xyzw(np.array([0.008, 0.0, 0.004, 1.0])), [0.02, 0, 0])
            @ truth
        )
        pnp = refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, depth_weight=0.0)
        joint = refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, depth_weight=1.0)
        translation_errors["pnp"].append(errors(pnp.cam_from_world, truth)[0])
        translation_errors["joint"].append(errors(joint.cam_from_world, truth)[0])
        translation, rotation = errors(joint.cam_from_world, truth)
        assert translation < 0.01 and rotation < 0.3
        # The inlier masks separate good matches from outliers.
        assert joint.reprojection_inliers[~outliers].mean() > 0.95
        assert joint.reprojection_inliers[outliers].mean() < 0.05
        assert joint.depth_inliers[outliers & np.isfinite(depth)].mean() < 0.2
    assert np.mean(translation_errors["joint"]) < np.mean(translation_errors["pnp"])


def test_refinement_converges_to_the_truth_without_noise():
    truth, points_world, keypoints_uv, depth, _ = scene(
        seed=3, outlier_share=0.0, pixel_noise=0.0, depth_noise=False
    )
    start = (
        pose_from_rt(rotation_from_quat_xyzw(np.array([0.0, 0.01, 0.0, 1.0])), [0, 0.03, 0]) @ truth
    )
    refined = refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, iterations=20)
    assert np.allclose(refined.cam_from_world, truth, atol=1e-8)
    assert refined.iterations >= 2


def test_refinement_keeps_the_start_with_too_few_points():
    truth, points_world, keypoints_uv, depth, _ = scene(count=5, outlier_share=0.0)
    refined = refine_rgbd(truth, points_world, keypoints_uv, depth, CAMERA)
    assert np.array_equal(refined.cam_from_world, truth) and refined.iterations == 0


def test_keypoint_depths_reads_the_nearest_pixel_and_rejects_invalid():
    depth = np.arange(48 * 64, dtype=np.float32).reshape(48, 64) / 100 + 0.5
    depth[10, 20] = np.nan
    depth[11, 21] = 0.0
    camera = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    uv = np.array([[5.2, 3.4], [20.0, 10.0], [21.0, 11.0], [-3.0, 5.0], [63.4, 47.4]])
    values = keypoint_depths(uv, depth, camera)
    assert values[0] == pytest.approx(depth[3, 5])
    assert np.isnan(values[1]) and np.isnan(values[2]) and np.isnan(values[3])
    assert values[4] == pytest.approx(depth[47, 63])
    # A half-resolution depth map is read at the scaled coordinates.
    half = depth[::2, ::2]
    assert keypoint_depths(np.array([[40.5, 20.5]]), half, camera)[0] == pytest.approx(half[10, 20])
