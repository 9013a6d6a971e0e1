"""Descriptor matching, geometric verification and the PnP pose of a query against landmarks.

Ratio test: D. G. Lowe, "Distinctive Image Features from Scale-Invariant Keypoints", IJCV 2004.
RANSAC PnP and the fundamental matrix come from OpenCV; guided matching (project the map's
points with a first pose, match near the projections) follows ORB-SLAM's search by
projection (R. Mur-Artal et al., IEEE T-RO 2015).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from cloudvslam.geometry import invert_pose, pose_from_rt
from cloudvslam.types import Camera, Features, Landmark

PNP_SOLVERS = {
    "ap3p": cv2.SOLVEPNP_AP3P,
    "p3p": cv2.SOLVEPNP_P3P,
    "epnp": cv2.SOLVEPNP_EPNP,
    "sqpnp": cv2.SOLVEPNP_SQPNP,
    # OpenCV's USAC framework (Ivashechkin et al.), with local optimisation of the inlier set.
    "usac_fast": cv2.USAC_FAST,
    "usac_default": cv2.USAC_DEFAULT,
    "usac_magsac": cv2.USAC_MAGSAC,
}


@dataclass
class Matches:
    """Putative correspondences between query keypoints and one landmark's keypoints.

    Attributes:
        query_indices: (K,) int32.
        landmark_indices: (K,) int32, relative to the landmark's own keypoints.
        distances: (K,) int32 Hamming distances.
    """

    query_indices: np.ndarray
    landmark_indices: np.ndarray
    distances: np.ndarray

    def __len__(self) -> int:
        return len(self.query_indices)

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(self.query_indices[keep], self.landmark_indices[keep], self.distances[keep])


def ratio_test(
    best_index: np.ndarray,
    best_distance: np.ndarray,
    second_distance: np.ndarray,
    segment_start: int,
    ratio: float,
    max_distance: int,
) -> Matches:
    """Matches of one landmark segment that pass Lowe's ratio test, one per landmark keypoint.

    Args:
        best_index: (Q,) absolute train row of each query's nearest landmark descriptor.
        best_distance, second_distance: (Q,) distances to the nearest and second nearest.
        segment_start: First train row of the landmark, to make indices landmark-relative.
        ratio: Keep a match when best < ratio * second.
        max_distance: Keep a match when best <= max_distance.

    Returns:
        The surviving matches; where several queries chose the same landmark keypoint only the
        closest (then the lowest query index) is kept, so that each 3D point is used once.
    """
    keep = (best_index >= 0) & (best_distance <= max_distance)
    keep &= best_distance.astype(np.float64) < ratio * second_distance.astype(np.float64)
    query = np.nonzero(keep)[0].astype(np.int32)
    landmark = (best_index[query] - segment_start).astype(np.int32)
    distance = best_distance[query].astype(np.int32)
    order = np.lexsort((query, distance, landmark))
    first = np.ones(len(order), dtype=bool)
    first[1:] = landmark[order][1:] != landmark[order][:-1]
    chosen = np.sort(order[first])
    return Matches(query[chosen], landmark[chosen], distance[chosen])


def mutual_filter(matches: Matches, reverse_best_index: np.ndarray) -> Matches:
    """Keep matches whose landmark keypoint has the same query keypoint as its own nearest.

    Args:
        reverse_best_index: (N_landmark,) nearest query row of each landmark keypoint.
    """
    keep = reverse_best_index[matches.landmark_indices] == matches.query_indices
    return matches.subset(keep)


@dataclass
class Verification:
    """The outcome of verifying one landmark.

    Attributes:
        inliers: (K,) bool over the matches given.
        cam_from_world: (4, 4) PnP pose, or None for the fundamental-matrix check.
    """

    inliers: np.ndarray
    cam_from_world: np.ndarray | None

    @property
    def count(self) -> int:
        return int(self.inliers.sum())


def verify_pnp(
    query_uv: np.ndarray,
    points_world: np.ndarray,
    matches: Matches,
    camera: Camera,
    reprojection_px: float,
    iterations: int,
    confidence: float,
    min_matches: int,
    solver: str = "ap3p",
) -> Verification:
    """RANSAC PnP of the query camera against a landmark's 3D points.

    Inliers are recounted with the refined pose and must lie in front of the camera, so the
    score is the support of one physically possible pose.
    """
    inliers = np.zeros(len(matches), dtype=bool)
    points = points_world[matches.landmark_indices]
    usable = np.isfinite(points[:, 0])
    if usable.sum() < max(min_matches, 6):
        return Verification(inliers, None)
    object_points = points[usable].astype(np.float64)
    image_points = query_uv[matches.query_indices[usable]].astype(np.float64)
    cv2.setRNGSeed(0x5EED)
    found, rotation_vector, translation, ransac_inliers = cv2.solvePnPRansac(
        object_points,
        image_points,
        camera.matrix(),
        None,
        iterationsCount=iterations,
        reprojectionError=reprojection_px,
        confidence=confidence,
        flags=PNP_SOLVERS[solver],
    )
    if not found or ransac_inliers is None or len(ransac_inliers) < 6:
        return Verification(inliers, None)
    chosen = ransac_inliers[:, 0]
    rotation_vector, translation = cv2.solvePnPRefineLM(
        object_points[chosen],
        image_points[chosen],
        camera.matrix(),
        None,
        rotation_vector,
        translation,
    )
    cam_from_world = pose_from_rt(cv2.Rodrigues(rotation_vector)[0], translation)
    usable_inliers = reprojection_inliers(
        object_points, image_points, cam_from_world, camera, reprojection_px
    )
    inliers[np.nonzero(usable)[0][usable_inliers]] = True
    return Verification(inliers, cam_from_world)


def verify_fundamental(
    query_uv: np.ndarray,
    landmark_uv: np.ndarray,
    matches: Matches,
    reprojection_px: float,
    iterations: int,
    confidence: float,
    min_matches: int,
) -> Verification:
    """RANSAC fundamental matrix between the query and a landmark image (no depth needed)."""
    inliers = np.zeros(len(matches), dtype=bool)
    if len(matches) < max(min_matches, 8):
        return Verification(inliers, None)
    cv2.setRNGSeed(0x5EED)
    matrix, mask = cv2.findFundamentalMat(
        query_uv[matches.query_indices].astype(np.float64),
        landmark_uv[matches.landmark_indices].astype(np.float64),
        cv2.FM_RANSAC,
        reprojection_px,
        confidence,
        iterations,
    )
    if matrix is None or mask is None:
        return Verification(inliers, None)
    return Verification(mask[:, 0].astype(bool), None)


def reprojection_inliers(
    points_world: np.ndarray,
    image_uv: np.ndarray,
    cam_from_world: np.ndarray,
    camera: Camera,
    threshold_px: float,
) -> np.ndarray:
    """(N,) bool: points in front of the camera that project within ``threshold_px``."""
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
    error = np.linalg.norm(projected - image_uv, axis=1)
    return in_front & (error < threshold_px)


COVERAGE_GRID = 8


def covered_cells(keypoints_uv: np.ndarray, camera: Camera, grid: int = COVERAGE_GRID) -> int:
    """How many cells of a ``grid x grid`` partition of the image hold at least one keypoint.

    A measure of how much of the image supports a pose: inliers bunched on one small object
    (a poster that also hangs elsewhere) can give a consistent but wrong pose.
    """
    if not len(keypoints_uv):
        return 0
    columns = np.clip((keypoints_uv[:, 0] * grid / camera.width).astype(int), 0, grid - 1)
    rows = np.clip((keypoints_uv[:, 1] * grid / camera.height).astype(int), 0, grid - 1)
    return len(np.unique(rows * grid + columns))


@dataclass
class PoseEstimate:
    """A refined 6-DoF pose and the correspondences supporting it."""

    world_from_cam: np.ndarray
    inliers: int
    landmarks_used: int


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
    map_points, map_descriptors, contributing = _stack_landmark_points(landmarks)
    if len(query) == 0 or len(map_points) == 0:
        iterations = 0
    tree = cKDTree(query.keypoints_uv) if iterations else None
    query_words = query.descriptors.view(np.uint64)
    used = 1
    for _ in range(iterations):
        points, image_uv = _guided_correspondences(
            query_words,
            query.keypoints_uv,
            tree,
            camera,
            best,
            map_points,
            map_descriptors,
            radius_px,
            max_distance,
        )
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
        best, best_count, used = candidate, count, contributing
    return PoseEstimate(invert_pose(best), best_count, used)


def _stack_landmark_points(landmarks: Sequence[Landmark]) -> tuple[np.ndarray, np.ndarray, int]:
    """(P, 3) float64 valid 3D points and their (P, 4) uint64 descriptor words, of all landmarks."""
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


def _guided_correspondences(
    query_words: np.ndarray,
    query_uv: np.ndarray,
    tree: cKDTree,
    camera: Camera,
    cam_from_world: np.ndarray,
    points: np.ndarray,
    words: np.ndarray,
    radius_px: float,
    max_distance: int,
    neighbours: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Map points matched to the closest-descriptor query keypoint near their projection.

    Args:
        query_words, map ``words``: descriptors as (N, 4) uint64 words (popcount on 64 bits).
    """
    points_cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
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
    visible = in_front & (projected[:, 0] >= 0) & (projected[:, 0] < camera.width)
    visible &= (projected[:, 1] >= 0) & (projected[:, 1] < camera.height)
    rows = np.nonzero(visible)[0]
    if not len(rows):
        return np.zeros((0, 3)), np.zeros((0, 2))
    k = min(neighbours, len(query_uv))
    distances_px, nearest = tree.query(projected[rows], k=k, distance_upper_bound=radius_px)
    nearest = np.asarray(nearest).reshape(len(rows), k)
    found = np.isfinite(np.asarray(distances_px).reshape(len(rows), k))
    safe = np.where(found, nearest, 0)
    hamming = np.bitwise_count(np.bitwise_xor(query_words[safe], words[rows][:, None, :])).sum(
        axis=2, dtype=np.int32
    )
    hamming[~found] = 10_000
    choice = np.argmin(hamming, axis=1)
    best_hamming = hamming[np.arange(len(rows)), choice]
    query_index = safe[np.arange(len(rows)), choice]
    keep = best_hamming <= max_distance
    rows, best_hamming, query_index = rows[keep], best_hamming[keep], query_index[keep]
    # Each query keypoint is used once: the closest descriptor wins, then the lowest row.
    order = np.lexsort((rows, best_hamming, query_index))
    first = np.ones(len(order), dtype=bool)
    first[1:] = query_index[order][1:] != query_index[order][:-1]
    chosen = np.sort(order[first])
    return points[rows[chosen]], query_uv[query_index[chosen]].astype(np.float64)
