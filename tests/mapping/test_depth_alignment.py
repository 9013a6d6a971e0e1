"""Point-to-plane ICP on depth images rendered from planes with a known camera motion."""

from __future__ import annotations

import gtsam
import numpy as np

from cloudvslam.geometry import pose_errors, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.mapping.depth_alignment import (
    align_depth,
    alignment_residuals,
    subsample_depth,
)
from cloudvslam.mapping.settings import DepthAlignmentSettings
from cloudvslam.types import Camera

CAMERA = Camera(320, 240, 262.5, 262.5, 159.5, 119.5)
# The inside of a room, seen from near its middle: back wall, floor, ceiling and side walls
# (n . X = d, world frame); together they pin all six degrees of freedom.
ROOM = [
    (np.array([0.0, 0.0, 1.0]), 2.2),
    (np.array([0.0, 1.0, 0.0]), 0.6),
    (np.array([0.0, 1.0, 0.0]), -0.7),
    (np.array([1.0, 0.0, 0.0]), -0.8),
    (np.array([1.0, 0.0, 0.0]), 0.9),
]
WALL = ROOM[:1]  # one plane: motion within it is not observable


def render(world_from_cam: np.ndarray, planes) -> np.ndarray:
    """Depth (z along the optical axis) of the nearest plane hit by each pixel's ray."""
    rows, cols = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width]
    rays = np.stack(
        [(cols - CAMERA.cx) / CAMERA.fx, (rows - CAMERA.cy) / CAMERA.fy, np.ones(cols.shape)],
        axis=-1,
    )
    rotation, centre = world_from_cam[:3, :3], world_from_cam[:3, 3]
    directions = rays @ rotation.T  # world direction of a ray point at depth z = 1
    depth = np.full(cols.shape, np.inf)
    for normal, offset in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (offset - normal @ centre) / (directions @ normal)
        depth = np.where((z > 0) & (z < depth), z, depth)
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)


def motion() -> np.ndarray:
    """The query camera in the reference camera: 12 cm and about 4 degrees."""
    return pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.01, -0.03, 0.015, 1.0])), np.array([0.08, -0.03, 0.09])
    )


def pair(planes, step: int = 2, noise_m: float = 0.001):
    """Depth images of the reference and the query camera, with sensor-like noise."""
    rng = np.random.default_rng(7)
    reference_pose = pose_from_rt(np.eye(3), np.array([0.1, -0.2, 0.0]))
    query_pose = reference_pose @ motion()
    images = []
    for pose in (reference_pose, query_pose):
        depth = render(pose, planes)
        depth += rng.normal(0.0, noise_m, depth.shape).astype(np.float32)
        images.append(subsample_depth(depth, CAMERA, step))
    return images


def perturbed(pose: np.ndarray) -> np.ndarray:
    """The motion as a PnP fit might give it: 2.2 cm and 1.1 degrees off."""
    return pose @ pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.006, 0.004, -0.005, 1.0])),
        np.array([0.015, -0.01, 0.012]),
    )


def test_the_known_motion_is_recovered_from_a_pnp_like_start():
    reference, query = pair(ROOM)
    start = perturbed(motion())
    assert pose_errors(start, motion())[0] > 0.02
    fit = align_depth(reference, query, start, DepthAlignmentSettings())
    assert fit.problem == "" and fit.reference_from_query is not None
    translation_m, rotation_deg = pose_errors(fit.reference_from_query, motion())
    assert translation_m < 1e-3 and rotation_deg < 0.05
    assert fit.rms_m < 2e-3 and fit.correspondences > 5000


def test_the_residuals_of_the_true_motion_are_the_depth_noise_and_a_wrong_one_larger():
    reference, query = pair(ROOM, noise_m=0.001)
    settings = DepthAlignmentSettings()
    true = np.abs(alignment_residuals(reference, query, motion(), settings))
    wrong = np.abs(alignment_residuals(reference, query, perturbed(motion()), settings))
    # Two images' 1 mm noise along the rays: |N(0, sqrt(2) mm)| has median 0.95 mm, and
    # less along a plane's normal where the plane is seen obliquely.
    assert 0.3e-3 < np.median(true) < 0.95e-3
    assert len(true) > 5000
    assert np.median(wrong) > 10 * np.median(true)


def test_one_plane_leaves_directions_free_and_is_refused():
    reference, query = pair(WALL)
    fit = align_depth(reference, query, perturbed(motion()), DepthAlignmentSettings())
    assert fit.reference_from_query is None and fit.information is None
    assert "weakly constrained" in fit.problem


def test_a_fit_that_moves_the_start_too_far_is_refused():
    reference, query = pair(ROOM)
    settings = DepthAlignmentSettings(max_correction_m=0.005)
    fit = align_depth(reference, query, perturbed(motion()), settings)
    assert fit.reference_from_query is None and "moved the PnP pose" in fit.problem


def test_too_little_valid_depth_is_refused():
    reference, _ = pair(ROOM)
    empty = subsample_depth(np.full((240, 320), np.nan, np.float32), CAMERA, 2)
    fit = align_depth(reference, empty, motion(), DepthAlignmentSettings())
    assert fit.reference_from_query is None and "valid query points" in fit.problem


def test_the_information_is_the_curvature_of_the_error_for_a_right_perturbation():
    """xi^T I xi against the point-to-plane error at T * Exp(+-xi), computed afresh."""
    # Exact depth: the residuals' floor and the pairs' cap set the scale. A voxel finer than
    # the grid's spacing keeps every pixel: on the default 3 cm voxels a 1e-3 step (2 mm at
    # the walls) re-pairs points across voxels and the measured curvature carries that
    # sampling (up to 15 % about the optical axis), which is not the Hessian's to match.
    settings = DepthAlignmentSettings(voxel_m=0.01)
    reference, query = pair(ROOM, noise_m=0.0)
    fit = align_depth(reference, query, motion(), settings)
    assert fit.information is not None and fit.reference_from_query is not None
    scale = min(1.0, settings.effective_points / fit.correspondences) / settings.min_residual_m**2

    def error(pose: np.ndarray) -> float:
        # The pairs are found afresh at each pose, as the alignment pairs them.
        residuals = alignment_residuals(reference, query, pose, settings)
        return float(np.sum(residuals**2)) * scale

    at_solution = error(fit.reference_from_query)
    for axis in range(6):  # rotations about x, y, z, then translations along them
        xi = np.zeros(6)
        xi[axis] = 1e-3
        # The mean of +xi and -xi cancels the (small) gradient left at the solution.
        measured = (
            error(fit.reference_from_query @ gtsam.Pose3.Expmap(xi).matrix())
            + error(fit.reference_from_query @ gtsam.Pose3.Expmap(-xi).matrix())
        ) / 2 - at_solution
        predicted = float(xi @ fit.information @ xi)
        assert abs(measured - predicted) < 0.1 * predicted, (axis, measured, predicted)
