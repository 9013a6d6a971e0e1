"""The pose code as it was before it was made fast, kept verbatim as the expectation.

The guided matcher, the PnP refinement by guided matching, the joint RGB-D refinement, the
pose estimator that chains them, and the depth registration (z-buffer), copied unchanged
from ``src/cloudvslam/{matching,rgbd_pose,pose,registration}.py`` at commit 38da601 (the
pre-optimization code). The tests check the optimized code against these on synthetic
problems and real 7-Scenes frames; ``bench/bench_pose.py`` times the two in one run. Do not
"improve" this file: its job is to stay what the old code computed.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from cloudvslam.config import PoseSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.geometry import (
    invert_pose,
    pose_from_rt,
    rotation_angle_deg,
    transform_points,
)
from cloudvslam.matching import PoseEstimate
from cloudvslam.pose import predict_constant_velocity
from cloudvslam.rgbd_pose import PosePrior, RefinedPose, back_project, depth_sigma_m
from cloudvslam.types import Camera, Candidate, Features, Landmark, PoseSource, QueryFeatures

_MIN_ROUND_SHARE = 0.8
_RGBD_ITERATIONS = 10
_RGBD_TOLERANCE = 1e-5


def project_points(
    points_world: np.ndarray, cam_from_world: np.ndarray, camera: Camera
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pinhole pixels of (N, 3) world points, and (N,) whether each is in front."""
    points_cam = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    depth = points_cam[:, 2]
    in_front = depth > 1e-6
    safe_depth = np.where(in_front, depth, 1.0)
    projected = np.stack(
        [
            camera.fx * points_cam[:, 0] / safe_depth + camera.cx,
            camera.fy * points_cam[:, 1] / safe_depth + camera.cy,
        ],
        axis=1,
    )
    return projected, in_front


def reprojection_inliers(
    points_world: np.ndarray,
    image_uv: np.ndarray,
    cam_from_world: np.ndarray,
    camera: Camera,
    threshold_px: float,
) -> np.ndarray:
    """(N,) bool: points in front of the camera that project within ``threshold_px``."""
    projected, in_front = project_points(points_world, cam_from_world, camera)
    error = np.linalg.norm(projected - image_uv, axis=1)
    return in_front & (error < threshold_px)


def refine_pose(
    query: Features,
    camera: Camera,
    cam_from_world: np.ndarray,
    seed_points: np.ndarray,
    seed_uv: np.ndarray,
    landmarks: Sequence[Landmark],
    reprojection_px: float,
    radius_px: float,
    max_distance: int,
    iterations: int,
    matcher: GuidedMatcher | None = None,
) -> PoseEstimate:
    """Refine a PnP pose on its inliers, then by guided matching against nearby landmarks.

    Each round projects the landmarks' 3D points with the current pose, matches each to the
    closest-descriptor query keypoint within ``radius_px``, and re-runs Levenberg-Marquardt
    on the correspondences that reproject within ``reprojection_px``. A round that would
    leave fewer inliers than the seed is not taken.

    Args:
        query: The query features.
        camera: The query camera.
        cam_from_world: Initial pose (from RANSAC PnP).
        seed_points, seed_uv: (K, 3) / (K, 2) inlier correspondences of the initial pose.
        landmarks: Landmarks with 3D points whose points may join (the best one first).
        matcher: A guided matcher over those landmarks' points (``stack_landmark_points``),
            to share with later refinements of the same frame; None makes one.
    """
    matrix = camera.matrix()
    rotation_vector = cv2.Rodrigues(cam_from_world[:3, :3])[0]
    translation = cam_from_world[:3, 3].reshape(3, 1).copy()
    rotation_vector, translation = cv2.solvePnPRefineLM(
        seed_points.astype(np.float64),
        seed_uv.astype(np.float64),
        matrix,
        None,
        rotation_vector,
        translation,
    )
    best = pose_from_rt(cv2.Rodrigues(rotation_vector)[0], translation)
    best_count = int(
        reprojection_inliers(seed_points, seed_uv, best, camera, reprojection_px).sum()
    )
    if matcher is None:
        map_points, map_descriptors, _ = stack_landmark_points(landmarks)
        matcher = GuidedMatcher(query, camera, map_points, map_descriptors)
    if len(query) == 0 or len(matcher.points) == 0:
        iterations = 0
    for _ in range(iterations):
        point_rows, query_rows = matcher.match(best, radius_px, max_distance)
        points = matcher.points[point_rows]
        image_uv = query.keypoints_uv[query_rows].astype(np.float64)
        if len(points) < 6:
            break
        inliers = reprojection_inliers(points, image_uv, best, camera, reprojection_px)
        if inliers.sum() <= best_count:
            break
        rotation_vector = cv2.Rodrigues(best[:3, :3])[0]
        translation = best[:3, 3].reshape(3, 1).copy()
        rotation_vector, translation = cv2.solvePnPRefineLM(
            points[inliers], image_uv[inliers], matrix, None, rotation_vector, translation
        )
        candidate = pose_from_rt(cv2.Rodrigues(rotation_vector)[0], translation)
        count = int(
            reprojection_inliers(points, image_uv, candidate, camera, reprojection_px).sum()
        )
        if count < best_count:
            break
        best, best_count = candidate, count
    return PoseEstimate(invert_pose(best), best_count)


def stack_landmark_points(landmarks: Sequence[Landmark]) -> tuple[np.ndarray, np.ndarray, int]:
    """(P, 3) float64 valid 3D points and their (P, 4) uint64 descriptor words, of all
    landmarks, and how many landmarks contributed."""
    points_all, descriptors_all = [], []
    for landmark in landmarks:
        if landmark.points_world is None:
            continue
        valid = np.isfinite(landmark.points_world[:, 0])
        if valid.any():
            points_all.append(landmark.points_world[valid].astype(np.float64))
            descriptors_all.append(landmark.features.descriptors[valid])
    if not points_all:
        return np.zeros((0, 3)), np.zeros((0, 4), dtype=np.uint64), 0
    descriptors = np.ascontiguousarray(np.concatenate(descriptors_all))
    return np.concatenate(points_all), descriptors.view(np.uint64), len(points_all)


class GuidedMatcher:
    """Matches map points to a query by projection (ORB-SLAM's search by projection): each
    visible point takes the closest-descriptor query keypoint among the keypoints within a
    radius of where it projects (the nearer on a tie; at most ``neighbours + spare`` of the
    nearest are considered); each query keypoint is used once, by the point closest to it in
    descriptor space (then the lowest point row).

    A frame's pose is refined in several rounds that move the projections by a pixel or two,
    so the nearest-keypoint search (a k-d tree) runs once: it keeps each point's
    ``neighbours + spare`` nearest keypoints within ``radius + margin`` of its projection,
    and their descriptor distances; a later round only re-measures pixel distances to those
    candidates. When any projection moves by more than the margin, the search runs again.

    Args:
        query: The query's features (undistorted keypoints).
        camera: The query camera (its pinhole).
        points: (P, 3) float64 map points (world).
        words: (P, 4) uint64 their descriptor words (``stack_landmark_points``).
    """

    MARGIN_PX = 6.0
    SPARE = 4

    def __init__(
        self, query: Features, camera: Camera, points: np.ndarray, words: np.ndarray
    ) -> None:
        self.query = query
        self.camera = camera
        self.points = points
        self.words = words
        self._tree = cKDTree(query.keypoints_uv) if len(query) else None
        self._query_uv = np.asarray(query.keypoints_uv, dtype=np.float64)
        self._query_words = query.descriptors.view(np.uint64)
        self._cache: tuple | None = None  # radius, rows, projected, candidates, hamming

    def match(
        self,
        cam_from_world: np.ndarray,
        radius_px: float,
        max_distance: int,
        neighbours: int = 4,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(K,) int64 rows of the matched map points and (K,) int64 the query keypoint of
        each, for the map seen from ``cam_from_world``.

        Args:
            cam_from_world: Pose to project with.
            radius_px: Search radius around each projection.
            max_distance: Largest Hamming distance of a match.
            neighbours: Query keypoints considered per point (the nearest within the radius).
        """
        empty = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        if self._tree is None or not len(self.points):
            return empty
        projected, in_front = self._project(cam_from_world)
        cache = self._cache
        if cache is not None and cache[0] == (radius_px, neighbours):
            rows = cache[1]
            moved = np.abs(projected[rows] - cache[2]).max(initial=0.0)
            if not np.all(in_front[rows]) or moved > self.MARGIN_PX:
                cache = None
        else:
            cache = None
        if cache is None:
            cache = self._search(projected, in_front, radius_px, neighbours)
            self._cache = cache
        _, rows, _, candidates, hamming = cache
        camera = self.camera
        inside = (projected[rows, 0] >= 0) & (projected[rows, 0] < camera.width)
        inside &= (projected[rows, 1] >= 0) & (projected[rows, 1] < camera.height)
        # Pixel distances to the candidates now; those beyond the radius drop out. The best
        # descriptor wins, the nearer keypoint on a tie (distance / (2 radius) < 1).
        offsets = self._query_uv[candidates] - projected[rows][:, None, :]
        distance = np.hypot(offsets[..., 0], offsets[..., 1])
        usable = (candidates >= 0) & (distance <= radius_px) & inside[:, None]
        score = np.where(usable, hamming + distance / (2.0 * radius_px), np.inf)
        choice = np.argmin(score, axis=1)
        picked = np.arange(len(rows))
        best_hamming = np.where(np.isfinite(score[picked, choice]), hamming[picked, choice], 10_000)
        query_index = candidates[picked, choice]
        keep = best_hamming <= max_distance
        point_rows, best_hamming, query_index = rows[keep], best_hamming[keep], query_index[keep]
        # Each query keypoint is used once: the closest descriptor wins, then the lowest row.
        order = np.lexsort((point_rows, best_hamming, query_index))
        first = np.ones(len(order), dtype=bool)
        first[1:] = query_index[order][1:] != query_index[order][:-1]
        chosen = np.sort(order[first])
        return point_rows[chosen].astype(np.int64), query_index[chosen].astype(np.int64)

    def _project(self, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return project_points(self.points, cam_from_world, self.camera)

    def _search(
        self, projected: np.ndarray, in_front: np.ndarray, radius_px: float, neighbours: int
    ) -> tuple:
        """The k-d tree search: candidates (R, k) (-1: none) and their Hamming distances of
        the points (R,) that project near the image."""
        assert self._tree is not None
        camera, margin = self.camera, self.MARGIN_PX
        near_image = in_front & (projected[:, 0] >= -margin)
        near_image &= projected[:, 0] < camera.width + margin
        near_image &= (projected[:, 1] >= -margin) & (projected[:, 1] < camera.height + margin)
        rows = np.nonzero(near_image)[0]
        k = min(neighbours + self.SPARE, len(self._query_words))
        _, nearest = self._tree.query(projected[rows], k=k, distance_upper_bound=radius_px + margin)
        nearest = np.asarray(nearest).reshape(len(rows), k)
        found = nearest < len(self._query_words)  # missing neighbours come as n
        # Points without a keypoint near them cannot match in any later round either.
        any_found = found.any(axis=1)
        rows, nearest, found = rows[any_found], nearest[any_found], found[any_found]
        candidates = np.where(found, nearest, -1)
        hamming = np.full((len(rows), k), 10_000, dtype=np.int32)
        slot_rows, slot_columns = np.nonzero(found)
        hamming[slot_rows, slot_columns] = np.bitwise_count(
            np.bitwise_xor(
                self._query_words[candidates[slot_rows, slot_columns]],
                self.words[rows[slot_rows]],
            )
        ).sum(axis=1, dtype=np.int32)
        return (radius_px, neighbours), rows, projected[rows].copy(), candidates, hamming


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
    points_world = np.asarray(points_world, dtype=np.float64)
    keypoints_uv = np.asarray(keypoints_uv, dtype=np.float64)
    measured = np.asarray(keypoint_depth_m, dtype=np.float64)
    usable = np.isfinite(points_world).all(axis=1)
    has_depth = usable & np.isfinite(measured) & (depth_weight > 0)
    depth_scale = np.where(has_depth, depth_weight / depth_sigma_m(np.nan_to_num(measured)), 0.0)
    measured_or_zero = np.nan_to_num(measured)
    row_weights = np.ones(len(points_world)) if weights is None else np.asarray(weights, float)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    pose = np.array(cam_from_world, dtype=np.float64)
    steps = 0
    for _ in range(iterations):
        points_cam = points_world @ pose[:3, :3].T + pose[:3, 3]
        front = usable & (points_cam[:, 2] > 1e-3)
        if front.sum() < 6:
            break
        x, y, z = points_cam[front].T
        inverse = 1.0 / z
        a, b = fx * inverse, fy * inverse
        c, e = -a * x * inverse, -b * y * inverse
        rows_uv = keypoints_uv[front]
        residual_u = (fx * x * inverse + cx - rows_uv[:, 0]) / pixel_sigma
        residual_v = (fy * y * inverse + cy - rows_uv[:, 1]) / pixel_sigma
        scale_z = depth_scale[front]
        residual_z = (z - measured_or_zero[front]) * scale_z
        # Jacobians of (u, v, z) with respect to a left perturbation exp([omega, t]) of
        # cam_from_world (d point = omega x point + t): d/d omega = point x (d/d point).
        count = len(z)
        jacobian_u = np.empty((count, 6))
        jacobian_u[:, 0], jacobian_u[:, 1], jacobian_u[:, 2] = y * c, z * a - x * c, -y * a
        jacobian_u[:, 3], jacobian_u[:, 4], jacobian_u[:, 5] = a, 0.0, c
        jacobian_v = np.empty((count, 6))
        jacobian_v[:, 0], jacobian_v[:, 1], jacobian_v[:, 2] = y * e - z * b, -x * e, x * b
        jacobian_v[:, 3], jacobian_v[:, 4], jacobian_v[:, 5] = 0.0, b, e
        jacobian_z = np.zeros((count, 6))
        jacobian_z[:, 0], jacobian_z[:, 1], jacobian_z[:, 5] = y, -x, 1.0
        # Huber weights: a match is downweighted by its reprojection error as a whole.
        pixel_error = np.hypot(residual_u, residual_v)
        weight_uv = np.where(pixel_error <= huber, 1.0, huber / np.maximum(pixel_error, 1e-12))
        magnitude_z = np.abs(residual_z)
        weight_z = np.where(magnitude_z <= huber, 1.0, huber / np.maximum(magnitude_z, 1e-12))
        weight_uv = weight_uv * row_weights[front] / pixel_sigma**2
        weight_z = weight_z * row_weights[front] * scale_z**2
        weighted_u = jacobian_u * weight_uv[:, None]
        weighted_v = jacobian_v * weight_uv[:, None]
        weighted_z = jacobian_z * weight_z[:, None]
        normal = weighted_u.T @ jacobian_u + weighted_v.T @ jacobian_v + weighted_z.T @ jacobian_z
        # The weights hold both factors of 1 / sigma: the residuals enter unscaled.
        gradient = (
            weighted_u.T @ (residual_u * pixel_sigma)
            + weighted_v.T @ (residual_v * pixel_sigma)
            + weighted_z.T @ (z - measured_or_zero[front])
        )
        if prior is not None:
            prior_normal, prior_gradient = _prior_terms(pose, prior)
            normal = normal + prior_normal
            gradient = gradient + prior_gradient
        try:
            step = -np.linalg.solve(normal + 1e-9 * np.eye(6), gradient)
        except np.linalg.LinAlgError:
            break
        update = pose_from_rt(cv2.Rodrigues(step[:3].reshape(3, 1))[0], step[3:])
        pose = update @ pose
        steps += 1
        if np.linalg.norm(step[:3]) < tolerance and np.linalg.norm(step[3:]) < tolerance:
            break
    points_cam = points_world @ pose[:3, :3].T + pose[:3, 3]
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


class DepthRegistration:
    """Registers depth maps of one fixed rig; the depth camera's rays are computed once.

    Args:
        depth_camera: Intrinsics of the depth image (its width and height must match the
            depth maps given to ``register``).
        color_camera: Intrinsics of the colour image the depth is registered to.
        color_from_depth: (4, 4) rigid transform mapping depth-camera coordinates (metres) to
            colour-camera coordinates.

    Raises:
        ValueError: If ``color_from_depth`` is not a finite (4, 4) matrix.
    """

    def __init__(
        self, depth_camera: Camera, color_camera: Camera, color_from_depth: np.ndarray
    ) -> None:
        transform = np.asarray(color_from_depth, dtype=np.float64)
        if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
            raise ValueError(f"color_from_depth must be a finite (4, 4) matrix, got {transform}")
        self.depth_camera = depth_camera
        self.color_camera = color_camera
        self.color_from_depth = transform
        ray_x, ray_y = _pixel_rays(depth_camera)
        # A depth pixel's colour-camera point is R @ (ray_x z, ray_y z, z) + t = direction z + t
        # with a per-pixel direction R @ (ray_x, ray_y, 1), computed once. float32 keeps the
        # per-frame work small (its 1e-7 relative error is far below the sensor's).
        rotation = transform[:3, :3]
        self._direction = [
            (rotation[i, 0] * ray_x + rotation[i, 1] * ray_y + rotation[i, 2]).astype(np.float32)
            for i in range(3)
        ]
        self._translation = transform[:3, 3].astype(np.float32)

    def register(self, depth_m: np.ndarray) -> np.ndarray:
        """The depth map as the colour camera sees it.

        Args:
            depth_m: (H_d, W_d) depth in metres along the depth camera's optical axis; NaN,
                0, negative or infinite values are invalid.

        Returns:
            (H_c, W_c) float32 depth in metres along the colour camera's optical axis, NaN
            where no depth pixel lands (holes, and parts of the colour view the depth camera
            does not see).

        Raises:
            ValueError: If the depth map's size is not the depth camera's.
        """
        depth_camera, color_camera = self.depth_camera, self.color_camera
        if depth_m.shape != (depth_camera.height, depth_camera.width):
            raise ValueError(
                f"depth map is {depth_m.shape[1]}x{depth_m.shape[0]}, the depth camera "
                f"{depth_camera.width}x{depth_camera.height}"
            )
        z = np.asarray(depth_m, dtype=np.float32)
        with np.errstate(invalid="ignore"):
            z = np.where(np.isfinite(z) & (z > 0), z, np.float32(np.nan))
        direction, translation = self._direction, self._translation
        depth = direction[2] * z + translation[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            inverse = np.float32(1.0) / depth
            columns = np.rint(
                (direction[0] * z + translation[0]) * inverse * np.float32(color_camera.fx)
                + np.float32(color_camera.cx)
            )
            rows = np.rint(
                (direction[1] * z + translation[1]) * inverse * np.float32(color_camera.fy)
                + np.float32(color_camera.cy)
            )
            # NaN (invalid depth) fails every comparison, so it is dropped here too.
            inside = (depth > 1e-6) & (columns >= 0) & (columns < color_camera.width)
            inside &= (rows >= 0) & (rows < color_camera.height)
        pixel = rows[inside].astype(np.int64) * color_camera.width + columns[inside].astype(
            np.int64
        )
        registered = np.full(color_camera.width * color_camera.height, np.inf, dtype=np.float32)
        # The z-buffer: the nearest surface that lands on a pixel wins.
        np.minimum.at(registered, pixel, depth[inside])
        registered[np.isinf(registered)] = np.nan
        return registered.reshape(color_camera.height, color_camera.width)


def _pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) normalised x and y of every pixel centre of a camera (undistorted)."""
    columns = (np.arange(camera.width) - camera.cx) / camera.fx
    rows = (np.arange(camera.height) - camera.cy) / camera.fy
    ray_x, ray_y = np.meshgrid(columns, rows)
    if not camera.has_distortion:
        return ray_x, ray_y
    grid = np.stack(np.meshgrid(np.arange(camera.width), np.arange(camera.height)), axis=-1)
    normalised = cv2.undistortPoints(
        grid.reshape(-1, 1, 2).astype(np.float64), camera.matrix(), camera.distortion
    ).reshape(camera.height, camera.width, 2)
    return normalised[..., 0], normalised[..., 1]


@dataclass(frozen=True)
class _Tracked:
    timestamp_ns: int
    world_from_cam: np.ndarray


@dataclass(frozen=True)
class _PreviousFrame:
    """The last RGB-D frame as a small map: its keypoints with depth, placed with its pose."""

    timestamp_ns: int
    points_world: np.ndarray  # (M, 3) float64
    words: np.ndarray  # (M, 4) uint64 descriptor words


class PoseEstimator:
    """Turns a frame's ranked candidates into ``world_from_cam``.

    Args:
        landmark_map: The map (poses and 3D points of the landmarks).
        mode: ``rgbd``, ``pnp`` or ``landmark`` (see ``resolve_pose_mode``).
        settings: Guided-matching and RGB-D refinement.
        reprojection_px: Inlier threshold of the refinement (the verification's).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        mode: PoseSource,
        settings: PoseSettings,
        reprojection_px: float,
    ) -> None:
        self.map = landmark_map
        self.mode = mode
        self.settings = settings
        self.reprojection_px = reprojection_px
        self._track: deque[_Tracked] = deque(maxlen=2)
        self._last_frame: _PreviousFrame | None = None

    @property
    def needs_depth(self) -> bool:
        """Whether queries should come with the depth at their keypoints."""
        return self.mode is PoseSource.RGBD

    def candidate_pose(self, candidate: Candidate) -> np.ndarray:
        """``world_from_cam`` a candidate implies: its PnP pose, else its landmark's pose."""
        if candidate.cam_from_world is not None:
            return invert_pose(candidate.cam_from_world)
        return self.map.landmark(candidate.landmark_id).world_from_cam

    def estimate(
        self, query: QueryFeatures, ranked: Sequence[Candidate], use_motion: bool = True
    ) -> tuple[np.ndarray, PoseSource]:
        """The pose of the query from its accepted candidates (best first).

        Args:
            use_motion: Let the motion of the last localized frames inform the pose (the
                RGB-D pose's motion prior); False treats the frame on its own.
        """
        world_from_cam, source = self._estimate(query, ranked, use_motion)
        if source is PoseSource.RGBD:
            self._remember(query, world_from_cam)
        return world_from_cam, source

    def _estimate(
        self, query: QueryFeatures, ranked: Sequence[Candidate], use_motion: bool
    ) -> tuple[np.ndarray, PoseSource]:
        best = ranked[0]
        landmark = self.map.landmark(best.landmark_id)
        if (
            self.mode is PoseSource.LANDMARK
            or best.cam_from_world is None
            or landmark.points_world is None
        ):
            return landmark.world_from_cam.copy(), PoseSource.LANDMARK
        helpers = [
            helper
            for helper in (
                self.map.landmark(candidate.landmark_id)
                for candidate in ranked[: self.settings.refine_landmarks]
            )
            if helper.points_world is not None
        ]
        # One guided matcher over the helpers' points serves every refinement of the frame.
        matcher = GuidedMatcher(query.features, query.camera, *stack_landmark_points(helpers)[:2])
        estimate = refine_pose(
            query.features,
            query.camera,
            best.cam_from_world,
            landmark.points_world[best.landmark_indices].astype(np.float64),
            query.features.keypoints_uv[best.query_indices].astype(np.float64),
            helpers,
            self.reprojection_px,
            self.settings.guided_radius_px,
            self.settings.guided_max_distance,
            self.settings.refine_iterations,
            matcher,
        )
        if self.mode is not PoseSource.RGBD or query.keypoint_depth_m is None:
            return estimate.world_from_cam, PoseSource.PNP
        prediction = self._prediction(query.timestamp_ns) if use_motion else None
        previous = self._previous_frame(query.timestamp_ns) if use_motion else None
        cam_from_world = self._refine_with_depth(
            query,
            invert_pose(estimate.world_from_cam),
            best,
            landmark,
            matcher,
            prediction,
            previous,
        )
        return invert_pose(cam_from_world), PoseSource.RGBD

    def _prediction(self, timestamp_ns: int) -> np.ndarray | None:
        """The constant-velocity prediction of ``world_from_cam`` from the last two RGB-D
        poses, when the motion prior is on and they are recent enough."""
        settings = self.settings
        if settings.motion_sigma_m is None or len(self._track) < 2:
            return None
        before, last = self._track
        limit = settings.temporal_max_gap_s * 1e9
        if not (0 < timestamp_ns - last.timestamp_ns <= limit):
            return None
        if not (0 < last.timestamp_ns - before.timestamp_ns <= limit):
            return None
        return predict_constant_velocity(before, last, timestamp_ns)

    def _refine_with_depth(
        self,
        query: QueryFeatures,
        cam_from_world: np.ndarray,
        best: Candidate,
        landmark: Landmark,
        matcher: GuidedMatcher,
        prediction: np.ndarray | None = None,
        previous: _PreviousFrame | None = None,
    ) -> np.ndarray:
        """Rounds of guided matching against the helpers' points, each followed by the joint
        reprojection and depth refinement; then, with a motion ``prediction``
        (``world_from_cam``) that the result agrees with, a last refinement with it as a
        prior. With the ``previous`` frame, its points are matched too (on their own, so that
        they do not take query keypoints from the map) and join each refinement with the
        weight ``previous_frame_weight``."""
        assert query.keypoint_depth_m is not None and landmark.points_world is not None
        settings = self.settings
        radius, max_distance = settings.guided_radius_px, settings.guided_max_distance
        previous_matcher = (
            None
            if previous is None
            else GuidedMatcher(query.features, query.camera, previous.points_world, previous.words)
        )
        matched_before = 0
        last_round = None
        for round_number in range(settings.rgbd_rounds):
            point_rows, rows = matcher.match(cam_from_world, radius, max_distance)
            matched = matcher.points[point_rows]
            if round_number == 0 and len(matched) < len(best.query_indices):
                # Guided matching found less than RANSAC did: refine on RANSAC's inliers.
                matched = landmark.points_world[best.landmark_indices].astype(np.float64)
                rows = best.query_indices.astype(np.int64)
            elif round_number > 0 and len(matched) < _MIN_ROUND_SHARE * matched_before:
                break
            matched_before = len(matched)
            row_weights = np.ones(len(rows))
            if previous_matcher is not None:
                previous_rows, previous_query = previous_matcher.match(
                    cam_from_world, radius, max_distance
                )
                matched = np.concatenate([matched, previous_matcher.points[previous_rows]])
                rows = np.concatenate([rows, previous_query])
                row_weights = np.concatenate(
                    [row_weights, np.full(len(previous_rows), settings.previous_frame_weight)]
                )
            cam_from_world = self._refine(query, cam_from_world, matched, rows, row_weights)
            last_round = (matched, rows, row_weights)
        if prediction is None or settings.motion_sigma_m is None or last_round is None:
            return cam_from_world
        # The prior is quadratic: a prediction the measurement disagrees with (a bad previous
        # pose, a sudden jolt) is left out rather than pulled towards.
        world_from_cam = invert_pose(cam_from_world)
        moved = float(np.linalg.norm(world_from_cam[:3, 3] - prediction[:3, 3]))
        turned = rotation_angle_deg((invert_pose(prediction) @ world_from_cam)[:3, :3])
        if moved > settings.motion_gate_m or turned > settings.motion_gate_deg:
            return cam_from_world
        prior = PosePrior(
            invert_pose(prediction), settings.motion_sigma_m, np.radians(settings.motion_sigma_deg)
        )
        return self._refine(query, cam_from_world, *last_round, prior=prior)

    def _refine(
        self,
        query: QueryFeatures,
        cam_from_world: np.ndarray,
        points_world: np.ndarray,
        rows: np.ndarray,
        weights: np.ndarray,
        prior: PosePrior | None = None,
    ) -> np.ndarray:
        assert query.keypoint_depth_m is not None
        settings = self.settings
        return refine_rgbd(
            cam_from_world,
            points_world,
            query.features.keypoints_uv[rows].astype(np.float64),
            query.keypoint_depth_m[rows],
            query.camera,
            pixel_sigma=settings.pixel_sigma,
            depth_weight=settings.depth_weight,
            huber=settings.huber,
            iterations=_RGBD_ITERATIONS,
            tolerance=_RGBD_TOLERANCE,
            prior=prior,
            weights=weights,
        ).cam_from_world

    def _previous_frame(self, timestamp_ns: int) -> _PreviousFrame | None:
        previous = self._last_frame
        if self.settings.previous_frame_weight <= 0 or previous is None:
            return None
        gap = timestamp_ns - previous.timestamp_ns
        return previous if 0 < gap <= self.settings.temporal_max_gap_s * 1e9 else None

    def _remember(self, query: QueryFeatures, world_from_cam: np.ndarray) -> None:
        """Keep this frame's pose (for the motion prior) and its points from its own depth,
        placed with that pose (for the next frame's refinement)."""
        self._track.append(_Tracked(query.timestamp_ns, world_from_cam.copy()))
        if self.settings.previous_frame_weight <= 0 or query.keypoint_depth_m is None:
            return
        depth = query.keypoint_depth_m
        valid = np.isfinite(depth) & (depth > 0)
        points_cam = back_project(
            query.features.keypoints_uv[valid].astype(np.float64), depth[valid], query.camera
        )
        descriptors = np.ascontiguousarray(query.features.descriptors[valid])
        self._last_frame = _PreviousFrame(
            query.timestamp_ns,
            transform_points(world_from_cam, points_cam),
            descriptors.view(np.uint64),
        )
