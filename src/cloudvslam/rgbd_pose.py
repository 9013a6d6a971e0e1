"""The pose of an RGB-D query against map points, using the query's own (registered) depth.

A colour-only query gives 2D-3D correspondences (PnP); with depth registered to the colour
image, each matched keypoint with a valid depth is also a 3D point in the query camera, so the
pose can be found from 3D-3D correspondences (three-point RANSAC with the closed-form rigid
fit of Umeyama / Kabsch) and refined on both kinds of residual at once: reprojection error in
pixels for every match, and depth error for the matches that have a depth, each divided by its
expected noise. The Kinect's depth noise grows with the square of the distance (K. Khoshelham
and S. O. Elberink, "Accuracy and Resolution of Kinect Depth Data for Indoor Mapping
Applications", Sensors 12(2), 2012: about 1.5 mm at 1 m, 4 cm at 5 m), so a far point's
depth counts less than a near one's. The refinement is Gauss-Newton with Huber weights
(iteratively reweighted least squares), the usual robust choice in RGB-D odometry (e.g.
C. Kerl et al., "Robust Odometry Estimation for RGB-D Cameras", ICRA 2013).

All functions are pure: arrays in, arrays out; poses are ``cam_from_world`` (4, 4) float64.
The refinement's iterations run in C (``pose_kernels.c``) where the extension is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cloudvslam.geometry import align_rigid, invert_pose, pose_from_rt
from cloudvslam.types import Camera

try:
    from cloudvslam import _pose_kernels  # type: ignore[attr-defined]  # C extension, no stub
except ImportError:  # optional: absent where it could not be compiled
    _pose_kernels = None

# Depth noise model sigma(z) = DEPTH_SIGMA_BASE_M + DEPTH_SIGMA_QUADRATIC * z**2 (metres):
# Khoshelham and Elberink (2012) for the Kinect v1, plus a floor for quantisation and for the
# registration of depth into the colour image.
DEPTH_SIGMA_BASE_M = 0.002
DEPTH_SIGMA_QUADRATIC = 0.0015


def depth_sigma_m(depth_m: np.ndarray) -> np.ndarray:
    """Expected standard deviation (m) of a depth measurement at ``depth_m`` (m)."""
    return DEPTH_SIGMA_BASE_M + DEPTH_SIGMA_QUADRATIC * np.square(depth_m)


def keypoint_depths(keypoints_uv: np.ndarray, depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """Depth at each keypoint's nearest pixel of a depth map registered to the colour image.

    Args:
        keypoints_uv: (N, 2) colour pixel coordinates.
        depth_m: (H, W) metres, NaN or <= 0 where invalid; if its size differs from the
            camera's, coordinates are scaled to it.
        camera: The colour camera.

    Returns:
        (N,) float64 metres, NaN where invalid.
    """
    height, width = depth_m.shape
    columns = np.round((keypoints_uv[:, 0] + 0.5) * width / camera.width - 0.5).astype(int)
    rows = np.round((keypoints_uv[:, 1] + 0.5) * height / camera.height - 0.5).astype(int)
    inside = (columns >= 0) & (columns < width) & (rows >= 0) & (rows < height)
    depth = np.full(len(keypoints_uv), np.nan)
    depth[inside] = depth_m[rows[inside], columns[inside]]
    with np.errstate(invalid="ignore"):
        depth[~(depth > 0)] = np.nan
    return depth


def back_project(keypoints_uv: np.ndarray, depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """(N, 3) camera-frame points of (N, 2) pixels at (N,) depths (NaN rows stay NaN)."""
    return np.column_stack(
        [
            (keypoints_uv[:, 0] - camera.cx) / camera.fx * depth_m,
            (keypoints_uv[:, 1] - camera.cy) / camera.fy * depth_m,
            depth_m,
        ]
    )


@dataclass
class RigidEstimate:
    """A pose from 3D-3D correspondences.

    Attributes:
        cam_from_world: (4, 4) pose.
        inliers: (N,) bool over the correspondences given.
    """

    cam_from_world: np.ndarray
    inliers: np.ndarray

    @property
    def count(self) -> int:
        return int(self.inliers.sum())


def rigid_ransac(
    points_cam: np.ndarray,
    points_world: np.ndarray,
    threshold_m: float = 0.02,
    sigmas: float = 3.0,
    iterations: int = 200,
    confidence: float = 0.999,
    seed: int = 0,
) -> RigidEstimate | None:
    """Three-point RANSAC for ``cam_from_world`` from 3D-3D correspondences, refit on inliers.

    A correspondence is an inlier when its residual is below ``threshold_m`` or ``sigmas``
    times the depth noise at its distance, whichever is larger, so far points (noisier) are
    not rejected for noise alone.

    Args:
        points_cam: (N, 3) query points in the camera frame (metres).
        points_world: (N, 3) map points in the world frame; rows with NaN are never used.
        threshold_m: Smallest inlier distance, metres.
        sigmas: Inlier distance in multiples of ``depth_sigma_m`` of the camera point's depth.
        iterations: At most this many minimal samples.
        confidence: Stop early once a sample without outliers was drawn with this probability.
        seed: Seed of the sampling.

    Returns:
        The estimate with most inliers (at least 3), or None.
    """
    count = len(points_cam)
    usable = np.isfinite(points_cam).all(axis=1) & np.isfinite(points_world).all(axis=1)
    rows = np.nonzero(usable)[0]
    if len(rows) < 3:
        return None
    cam, world = points_cam[rows], points_world[rows]
    limit = np.maximum(threshold_m, sigmas * depth_sigma_m(cam[:, 2]))
    rng = np.random.default_rng(seed)
    best_inliers = np.zeros(len(rows), dtype=bool)
    needed, drawn = iterations, 0
    while drawn < min(iterations, needed):
        drawn += 1
        sample = rng.choice(len(rows), 3, replace=False)
        # Degenerate (near-collinear) samples give no rotation.
        a, b, c = cam[sample]
        if np.linalg.norm(np.cross(b - a, c - a)) < 1e-6:
            continue
        cam_from_world = align_rigid(world[sample], cam[sample])
        residual = np.linalg.norm(
            world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3] - cam, axis=1
        )
        inliers = residual < limit
        if inliers.sum() > best_inliers.sum():
            best_inliers = inliers
            share = inliers.mean()
            if share >= 1.0:
                needed = drawn
            elif share > 0:
                needed = int(np.ceil(np.log(1 - confidence) / np.log(1 - share**3)))
    if best_inliers.sum() < 3:
        return None
    # Refit on the inliers, then recount once with the refined pose.
    cam_from_world = align_rigid(world[best_inliers], cam[best_inliers])
    residual = np.linalg.norm(
        world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3] - cam, axis=1
    )
    inliers = residual < limit
    if inliers.sum() >= 3:
        cam_from_world = align_rigid(world[inliers], cam[inliers])
    else:
        inliers = best_inliers
    mask = np.zeros(count, dtype=bool)
    mask[rows[inliers]] = True
    return RigidEstimate(cam_from_world, mask)


@dataclass
class RefinedPose:
    """The outcome of ``refine_rgbd``.

    Attributes:
        cam_from_world: (4, 4) refined pose.
        reprojection_inliers: (N,) bool: matches reprojecting within ``inlier_px``.
        depth_inliers: (N,) bool: matches with a depth whose depth error is within
            ``inlier_sigmas`` of the noise model.
        iterations: Gauss-Newton steps taken.
    """

    cam_from_world: np.ndarray
    reprojection_inliers: np.ndarray
    depth_inliers: np.ndarray
    iterations: int


@dataclass
class PosePrior:
    """A Gaussian prior on a pose, as a camera position and an orientation.

    Residuals: the camera centre (world, metres) minus ``centre_xyz`` over ``sigma_m``, and
    the rotation vector of ``R R_prior^T`` (radians) over ``sigma_rad``.

    Attributes:
        cam_from_world: (4, 4) the prior's pose.
        sigma_m: Standard deviation of the position, metres.
        sigma_rad: Standard deviation of the orientation, radians.
    """

    cam_from_world: np.ndarray
    sigma_m: float
    sigma_rad: float


def refine_rgbd(
    cam_from_world: np.ndarray,
    points_world: np.ndarray,
    keypoints_uv: np.ndarray,
    keypoint_depth_m: np.ndarray,
    camera: Camera,
    pixel_sigma: float = 1.0,
    depth_weight: float = 1.0,
    huber: float = 2.0,
    iterations: int = 10,
    inlier_px: float = 4.0,
    inlier_sigmas: float = 3.0,
    prior: PosePrior | None = None,
    tolerance: float = 1e-7,
    weights: np.ndarray | None = None,
) -> RefinedPose:
    """Refine a pose on reprojection and depth residuals jointly (robust Gauss-Newton).

    Residuals, each divided by its expected noise: ``(u, v)`` reprojection error over
    ``pixel_sigma`` for every correspondence, and ``z_predicted - z_measured`` over
    ``depth_sigma_m(z_measured)`` (times ``depth_weight``) where the keypoint has a depth.
    Huber weights (threshold ``huber`` in those units) keep outliers from pulling. An optional
    ``prior`` adds its six residuals (not robustified).

    Args:
        cam_from_world: (4, 4) initial pose.
        points_world: (N, 3) map points (world frame, metres).
        keypoints_uv: (N, 2) matched query keypoints (pixels).
        keypoint_depth_m: (N,) query depth at the keypoints (metres), NaN where there is none.
        camera: The query camera.
        pixel_sigma: Keypoint noise, pixels.
        depth_weight: Scale of the depth residuals' weight; 0 gives plain (robust) PnP
            refinement.
        huber: Huber threshold in standard deviations.
        iterations: At most this many Gauss-Newton steps.
        inlier_px: Reprojection error of an inlier (for the returned masks).
        inlier_sigmas: Depth error of a depth inlier, in standard deviations.
        prior: A prior on the pose (e.g. a motion model's prediction), or None.
        tolerance: Stop when a step turns by less than this (radians) and moves by less
            (metres).
        weights: (N,) weight of each correspondence's residuals (None: all 1).

    Returns:
        The refined pose and its inlier masks. The initial pose is returned unchanged when
        fewer than 6 correspondences lie in front of the camera.
    """
    points_world = np.ascontiguousarray(points_world, dtype=np.float64)
    keypoints_uv = np.ascontiguousarray(keypoints_uv, dtype=np.float64)
    measured = np.asarray(keypoint_depth_m, dtype=np.float64)
    measured_or_zero = np.nan_to_num(measured)
    usable = _finite_rows(points_world)
    has_depth = usable & np.isfinite(measured) & (depth_weight > 0)
    depth_scale = np.where(has_depth, depth_weight / depth_sigma_m(measured_or_zero), 0.0)
    row_weights = np.ones(len(points_world)) if weights is None else np.asarray(weights, float)
    system = _RgbdSystem(
        points_world,
        keypoints_uv,
        measured_or_zero,
        depth_scale,
        row_weights,
        usable,
        camera,
        pixel_sigma,
        huber,
    )
    pose, steps = system.refine(cam_from_world, iterations, tolerance, prior)
    points_cam = _camera_points(points_world, pose)
    front = usable & (points_cam[:, 2] > 1e-3)
    safe = np.where(front, points_cam[:, 2], 1.0)
    projected = np.column_stack(
        [
            camera.fx * points_cam[:, 0] / safe + camera.cx,
            camera.fy * points_cam[:, 1] / safe + camera.cy,
        ]
    )
    reprojection = front & (np.linalg.norm(projected - keypoints_uv, axis=1) < inlier_px)
    with np.errstate(invalid="ignore"):
        depth_ok = (
            front
            & np.isfinite(measured)
            & (np.abs(points_cam[:, 2] - measured) < inlier_sigmas * depth_sigma_m(measured))
        )
    return RefinedPose(pose, reprojection, depth_ok, steps)


def _finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) whether each row of (N, 3) points is finite (column by column: a reduction along
    the short axis is slow in numpy)."""
    return np.isfinite(points[:, 0]) & np.isfinite(points[:, 1]) & np.isfinite(points[:, 2])


def _camera_points(points_world: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """(N, 3) points in the camera; in C where it is built (a BLAS call would wake its
    threads for a product this small)."""
    if _pose_kernels is None:
        return points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    points_cam = np.empty((len(points_world), 3))
    _pose_kernels.transform_points(
        np.ascontiguousarray(points_world, dtype=np.float64),
        np.ascontiguousarray(cam_from_world, dtype=np.float64),
        points_cam,
    )
    return points_cam


class _RgbdSystem:
    """The Gauss-Newton system of ``refine_rgbd`` at a pose: what does not change between
    iterations is kept, each call forms the (6, 6) normal matrix and the (6,) gradient.

    The residuals of a correspondence are ``(u, v, z)``; their Jacobians with respect to a
    left perturbation ``exp([omega, t])`` of ``cam_from_world`` (``d point = omega x point +
    t``) are the projection's Jacobian times ``d point / d (omega, t) = [-[point]_x | I]``.
    Huber weights act on the reprojection error as a whole and on the depth error. In C
    (``pose_kernels.c``) where it is built, else one (3N, 6) system in numpy.
    """

    # The C code path: "auto" (AVX2 where the CPU has it), "avx2" or "portable".
    PATH = "auto"

    def __init__(
        self,
        points_world: np.ndarray,
        keypoints_uv: np.ndarray,
        measured_or_zero: np.ndarray,
        depth_scale: np.ndarray,
        weights: np.ndarray,
        usable: np.ndarray,
        camera: Camera,
        pixel_sigma: float,
        huber: float,
    ) -> None:
        self.camera, self.pixel_sigma, self.huber = camera, pixel_sigma, huber
        self.native = _pose_kernels is not None
        if self.native:
            self.points, self.keypoints_uv, self.usable = points_world, keypoints_uv, usable
            self.measured = np.ascontiguousarray(measured_or_zero)
            self.depth_scale = np.ascontiguousarray(depth_scale)
            self.weights = np.ascontiguousarray(weights, dtype=np.float64)
        else:  # the numpy path keeps only the rows with a finite point
            self.points, self.keypoints_uv = points_world[usable], keypoints_uv[usable]
            self.measured, self.depth_scale = measured_or_zero[usable], depth_scale[usable]
            self.weights = weights[usable]

    def refine(
        self,
        cam_from_world: np.ndarray,
        iterations: int,
        tolerance: float,
        prior: PosePrior | None,
    ) -> tuple[np.ndarray, int]:
        """At most ``iterations`` Gauss-Newton steps from ``cam_from_world``: the refined
        pose and the steps taken (all in C where it is built and there is no prior)."""
        pose = np.array(cam_from_world, dtype=np.float64, order="C")
        if self.native and prior is None:
            assert _pose_kernels is not None
            camera = self.camera
            steps = _pose_kernels.rgbd_refine(
                self.points,
                self.keypoints_uv,
                self.measured,
                self.depth_scale,
                self.weights,
                self.usable,
                camera.fx,
                camera.fy,
                camera.cx,
                camera.cy,
                float(self.pixel_sigma),
                float(self.huber),
                int(iterations),
                float(tolerance),
                pose,
                self.PATH,
            )
            return pose, steps
        damping = 1e-9 * np.eye(6)
        steps = 0
        for _ in range(iterations):
            terms = self.normal_equations(pose)
            if terms is None:
                break
            normal, gradient = terms
            if prior is not None:
                prior_normal, prior_gradient = _prior_terms(pose, prior)
                normal = normal + prior_normal
                gradient = gradient + prior_gradient
            try:
                step = -np.linalg.solve(normal + damping, gradient)
            except np.linalg.LinAlgError:
                break
            update = pose_from_rt(cv2.Rodrigues(step[:3].reshape(3, 1))[0], step[3:])
            pose = update @ pose
            steps += 1
            if np.linalg.norm(step[:3]) < tolerance and np.linalg.norm(step[3:]) < tolerance:
                break
        return pose, steps

    def normal_equations(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(6, 6) normal matrix and (6,) gradient at ``pose``; None when fewer than 6
        correspondences lie in front of the camera."""
        if self.native:
            return self._native(pose)
        return self._numpy(pose)

    def _native(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        assert _pose_kernels is not None
        camera = self.camera
        normal, gradient = np.empty((6, 6)), np.empty(6)
        front = _pose_kernels.rgbd_normal_equations(
            self.points,
            np.ascontiguousarray(pose),
            self.keypoints_uv,
            self.measured,
            self.depth_scale,
            self.weights,
            self.usable,
            camera.fx,
            camera.fy,
            camera.cx,
            camera.cy,
            float(self.pixel_sigma),
            float(self.huber),
            normal,
            gradient,
            self.PATH,
        )
        return None if front < 6 else (normal, gradient)

    def _numpy(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        terms = _weighted_rows(
            self.points,
            self.keypoints_uv,
            self.measured,
            self.depth_scale,
            self.weights,
            self.camera,
            self.pixel_sigma,
            self.huber,
            pose,
        )
        if terms is None:
            return None
        rows, weight, residual = terms
        weighted = rows * weight.reshape(-1, 1)
        return weighted.T @ rows, weighted.T @ residual.reshape(-1)


def _weighted_rows(
    points_world: np.ndarray,
    keypoints_uv: np.ndarray,
    measured_or_zero: np.ndarray,
    depth_scale: np.ndarray,
    weights: np.ndarray,
    camera: Camera,
    pixel_sigma: float,
    huber: float,
    pose: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The residual rows of ``_RgbdSystem`` at ``pose`` over finite points: Jacobians
    (3M, 6) of ``(u, v, z)`` with respect to the left perturbation ``(omega, t)``, their
    weights (M, 3) (Huber weight times row weight over the noise's variance; 0 for a row
    without depth) and the unscaled residuals (M, 3), M being the points in front of the
    camera; None when fewer than 6 are."""
    points_cam = points_world @ pose[:3, :3].T + pose[:3, 3]
    front = points_cam[:, 2] > 1e-3
    count = int(np.count_nonzero(front))
    if count < 6:
        return None
    x, y, z = points_cam[front].T
    inverse = 1.0 / z
    a, b = camera.fx * inverse, camera.fy * inverse
    c, e = -a * x * inverse, -b * y * inverse
    keypoints_uv = keypoints_uv[front]
    residual = np.empty((count, 3))  # unscaled: the weights hold both factors of 1 / sigma
    residual[:, 0] = camera.fx * x * inverse + camera.cx - keypoints_uv[:, 0]
    residual[:, 1] = camera.fy * y * inverse + camera.cy - keypoints_uv[:, 1]
    residual[:, 2] = z - measured_or_zero[front]
    scale_z = depth_scale[front]
    # d point / d (omega, t), then the rows of (u, v) by the chain rule; z is its own.
    jacobian = np.zeros((count, 3, 6))
    jacobian[:, :, 3:] = np.eye(3)
    jacobian[:, 0, 1], jacobian[:, 0, 2] = z, -y
    jacobian[:, 1, 0], jacobian[:, 1, 2] = -z, x
    jacobian[:, 2, 0], jacobian[:, 2, 1] = y, -x
    jacobian[:, 0] = a[:, None] * jacobian[:, 0] + c[:, None] * jacobian[:, 2]
    jacobian[:, 1] = b[:, None] * jacobian[:, 1] + e[:, None] * jacobian[:, 2]
    pixel_error = np.hypot(residual[:, 0] / pixel_sigma, residual[:, 1] / pixel_sigma)
    depth_error = np.abs(residual[:, 2] * scale_z)
    weight = np.empty((count, 3))
    weight[:, 0] = _huber_weights(pixel_error, huber) * weights[front] / pixel_sigma**2
    weight[:, 1] = weight[:, 0]
    weight[:, 2] = _huber_weights(depth_error, huber) * weights[front] * scale_z**2
    return jacobian.reshape(-1, 6), weight, residual


def _huber_weights(magnitude: np.ndarray, huber: float) -> np.ndarray:
    return np.where(magnitude <= huber, 1.0, huber / np.maximum(magnitude, 1e-12))


def _prior_terms(pose: np.ndarray, prior: PosePrior) -> tuple[np.ndarray, np.ndarray]:
    """Normal-equation terms (6, 6) and (6,) of a ``PosePrior`` at ``pose``.

    Under the left perturbation ``exp([omega, t]) pose``, the camera centre moves by
    ``-R^T t`` (to first order; a rotation about the camera's own centre leaves it), and the
    rotation vector of ``R R_prior^T`` by ``omega``.
    """
    rotation, translation = pose[:3, :3], pose[:3, 3]
    prior_rotation = prior.cam_from_world[:3, :3]
    centre = -rotation.T @ translation
    prior_centre = -prior_rotation.T @ prior.cam_from_world[:3, 3]
    residual_rotation = cv2.Rodrigues(rotation @ prior_rotation.T)[0][:, 0]
    jacobian = np.zeros((6, 6))
    jacobian[:3, :3] = np.eye(3) / prior.sigma_rad
    jacobian[3:, 3:] = -rotation.T / prior.sigma_m
    residual = np.concatenate(
        [residual_rotation / prior.sigma_rad, (centre - prior_centre) / prior.sigma_m]
    )
    return jacobian.T @ jacobian, jacobian.T @ residual


def world_from_cam_of(cam_from_world: np.ndarray) -> np.ndarray:
    """``world_from_cam`` of a ``cam_from_world`` pose (for callers that report the former)."""
    return invert_pose(cam_from_world)


def pose_covariance(
    cam_from_world: np.ndarray,
    points_world: np.ndarray,
    keypoints_uv: np.ndarray,
    keypoint_depth_m: np.ndarray,
    camera: Camera,
    pixel_sigma: float = 1.0,
    depth_weight: float = 1.0,
    huber: float = 2.0,
    prior: PosePrior | None = None,
    weights: np.ndarray | None = None,
) -> np.ndarray | None:
    """The covariance of a pose ``refine_rgbd`` converged to, from its own normal equations.

    The arguments are those of the last ``refine_rgbd`` call (depth all NaN or
    ``depth_weight`` 0, a large ``huber``: a plain PnP pose). The estimate solves
    ``sum_i g_i = 0`` with ``g_i = J_i^T W_i r_i`` the gradient of correspondence i's
    whitened, Huber-weighted residuals (``u, v`` and depth). Its covariance is the sandwich

        Sigma = A^-1 (sum_i g_i g_i^T + H_prior) A^-1,   A = sum_i J_i^T C_i J_i + H_prior,

    (Huber and White's robust covariance of an M-estimator) where ``C_i`` is the second
    derivative of the Huber cost in the residuals (the inverse noise variance inside the
    threshold; beyond it none along the residual, ``huber / |r|`` across it), and
    ``N / (N - 6)`` corrects for the six fitted parameters. The weights are not calibrated:
    ``pixel_sigma`` is a nominal 1 px, ``depth_weight`` (3 by default) is a tuning of the
    depth rows against the reprojection rows rather than a noise ratio, and an ORB keypoint's
    noise grows with its octave. So the spread is measured by the residuals themselves, point
    by point, instead of a single a-posteriori variance factor (with calibrated weights and
    no outliers, ``sum g g^T`` is ``A`` on average and Sigma is the inverse Gauss-Newton
    matrix ``H^-1``). The prior (a motion model's prediction) is part of the estimate's
    information; its sigmas are stated, so it enters with its own ``H_prior``.

    Returns:
        (6, 6) float64 in the ROS convention of ``world_covariance_from_solver`` (world
        frame, ``world_from_cam``), or None when fewer than 7 points lie in front of the
        camera or the information is singular.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    measured = np.asarray(keypoint_depth_m, dtype=np.float64)
    usable = _finite_rows(points_world)
    has_depth = usable & np.isfinite(measured) & (depth_weight > 0)
    measured_or_zero = np.nan_to_num(measured)
    depth_scale = np.where(has_depth, depth_weight / depth_sigma_m(measured_or_zero), 0.0)
    row_weights = np.ones(len(points_world)) if weights is None else np.asarray(weights, float)
    pose = np.asarray(cam_from_world, dtype=np.float64)
    prior_information = np.zeros((6, 6)) if prior is None else _prior_terms(pose, prior)[0]
    rows = _Correspondences(
        points_world,
        np.asarray(keypoints_uv, dtype=np.float64),
        measured_or_zero,
        depth_scale,
        row_weights,
        usable,
    )
    sums_of = _native_sums if _pose_kernels is not None else _numpy_sums
    sums = sums_of(rows, camera, pixel_sigma, huber, pose)
    if sums is None or sums[2] < 7:
        return None
    hessian, gradient_products, count = sums
    solver = _sandwich_covariance(hessian, gradient_products, count, prior_information)
    return None if solver is None else world_covariance_from_solver(pose, solver)


@dataclass(frozen=True)
class _Correspondences:
    """``pose_covariance``'s correspondences, all rows: map points (N, 3), keypoints (N, 2),
    measured depth (0 where none), the depth rows' scale, the rows' weights, and which rows
    have a finite point (``usable``)."""

    points_world: np.ndarray
    keypoints_uv: np.ndarray
    measured_or_zero: np.ndarray
    depth_scale: np.ndarray
    weights: np.ndarray
    usable: np.ndarray


# The covariance's sums at ``pose``: (Huber Hessian, sum of the gradients' outer products,
# correspondences in front), or None where too few are in front; in C
# (``rgbd_covariance_sums``) where it is built, else from ``_weighted_rows`` in numpy.
def _native_sums(
    rows: _Correspondences, camera: Camera, pixel_sigma: float, huber: float, pose: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int] | None:
    assert _pose_kernels is not None
    hessian, gradient_products = np.empty((6, 6)), np.empty((6, 6))
    front = _pose_kernels.rgbd_covariance_sums(
        np.ascontiguousarray(rows.points_world, dtype=np.float64),
        np.ascontiguousarray(pose, dtype=np.float64),
        np.ascontiguousarray(rows.keypoints_uv, dtype=np.float64),
        np.ascontiguousarray(rows.measured_or_zero, dtype=np.float64),
        np.ascontiguousarray(rows.depth_scale, dtype=np.float64),
        np.ascontiguousarray(rows.weights, dtype=np.float64),
        np.ascontiguousarray(rows.usable, dtype=np.bool_),
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        float(pixel_sigma),
        float(huber),
        hessian,
        gradient_products,
    )
    return hessian, gradient_products, int(front)


def _numpy_sums(
    rows: _Correspondences, camera: Camera, pixel_sigma: float, huber: float, pose: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int] | None:
    usable = rows.usable
    points_world = rows.points_world[usable]
    terms = _weighted_rows(
        points_world,
        rows.keypoints_uv[usable],
        rows.measured_or_zero[usable],
        rows.depth_scale[usable],
        rows.weights[usable],
        camera,
        pixel_sigma,
        huber,
        pose,
    )
    if terms is None:
        return None
    jacobian_rows, weight, residual = terms
    front = (points_world @ pose[:3, :3].T + pose[:3, 3])[:, 2] > 1e-3
    depth_scale = rows.depth_scale[usable][front]
    hessian = _huber_hessian(jacobian_rows, weight, residual, depth_scale, pixel_sigma, huber)
    jacobian = jacobian_rows.reshape(-1, 3, 6)
    gradients = (jacobian * (weight * residual)[:, :, None]).sum(axis=1)  # (M, 6)
    return hessian, gradients.T @ gradients, len(jacobian)


def _huber_hessian(
    rows: np.ndarray,
    weight: np.ndarray,
    residual: np.ndarray,
    depth_scale: np.ndarray,
    pixel_sigma: float,
    huber: float,
) -> np.ndarray:
    """(6, 6) Gauss-Newton Hessian of the Huber cost, ``sum_i J_i^T C_i J_i``, from
    ``_weighted_rows``' terms: inside the threshold ``C`` is the inverse variance (the
    weight); beyond it the weight already holds ``huber / |r|`` and the cost is flat along
    the residual, so that direction's term is taken out again."""
    jacobian = rows.reshape(-1, 3, 6)
    hessian = (rows * weight.reshape(-1, 1)).T @ rows
    length = np.hypot(residual[:, 0], residual[:, 1])
    beyond = length / pixel_sigma > huber
    if np.any(beyond):
        along = residual[beyond, :2] / length[beyond, None]  # unit (u, v) direction
        radial = along[:, 0, None] * jacobian[beyond, 0] + along[:, 1, None] * jacobian[beyond, 1]
        hessian -= (radial * weight[beyond, 0, None]).T @ radial
    beyond_depth = np.abs(residual[:, 2] * depth_scale) > huber
    if np.any(beyond_depth):
        depth_rows = jacobian[beyond_depth, 2]
        hessian -= (depth_rows * weight[beyond_depth, 2, None]).T @ depth_rows
    return hessian


def _sandwich_covariance(
    hessian: np.ndarray,
    gradient_products: np.ndarray,
    count: int,
    prior_information: np.ndarray,
) -> np.ndarray | None:
    """(6, 6) covariance of the left perturbation ``(omega, t)`` of ``cam_from_world`` from
    the sums of ``count`` correspondences (see ``pose_covariance``); None if the information
    is singular."""
    bread = hessian + prior_information
    meat = gradient_products * (count / (count - 6)) + prior_information
    if not np.all(np.isfinite(bread)) or np.linalg.cond(bread) > 1e12:
        return None
    inverse = np.linalg.inv(bread)
    covariance = inverse @ meat @ inverse
    covariance = 0.5 * (covariance + covariance.T)
    if not np.all(np.isfinite(covariance)) or np.linalg.eigvalsh(covariance).min() <= 0:
        return None
    return covariance


def world_covariance_from_solver(
    cam_from_world: np.ndarray, solver_covariance: np.ndarray
) -> np.ndarray:
    """A covariance of the solver's parametrisation in ROS's PoseWithCovariance convention.

    The solver perturbs ``cam_from_world`` on the left: ``Exp([omega, t]) cam_from_world``.
    ROS's convention perturbs ``world_from_cam`` (rotation R, camera centre c, world frame):
    ``R_true = Exp(d_theta) R``, ``c_true = c + d_c``, order ``(d_c, d_theta)``. Inverting
    the perturbed pose gives, to first order, ``d_theta = -R omega`` and ``d_c = -R t``.

    Args:
        cam_from_world: (4, 4) the pose.
        solver_covariance: (6, 6) covariance of ``(omega, t)``.

    Returns:
        (6, 6) covariance of ``(d_c, d_theta)``, metres and radians, symmetric.
    """
    rotation = cam_from_world[:3, :3].T  # world_from_cam's
    jacobian = np.zeros((6, 6))
    jacobian[:3, 3:] = -rotation
    jacobian[3:, :3] = -rotation
    covariance = jacobian @ solver_covariance @ jacobian.T
    return 0.5 * (covariance + covariance.T)


def world_pose_error(
    estimate_world_from_cam: np.ndarray, true_world_from_cam: np.ndarray
) -> np.ndarray:
    """The error of an estimate in the convention of ``world_covariance_from_solver``.

    Returns:
        (6,) ``(d_c, d_theta)`` with ``c_true = c + d_c`` (metres, world frame) and
        ``R_true = Exp(d_theta) R`` (radians): the vector whose covariance a pose's
        ``world_covariance`` predicts.
    """
    rotation = true_world_from_cam[:3, :3] @ estimate_world_from_cam[:3, :3].T
    # scipy's logarithm, not cv2.Rodrigues: that returns 0 below 1e-5 rad.
    turn = Rotation.from_matrix(rotation).as_rotvec()
    return np.concatenate([true_world_from_cam[:3, 3] - estimate_world_from_cam[:3, 3], turn])
