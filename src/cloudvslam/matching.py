"""Descriptor matching, geometric verification and the PnP pose of a query against landmarks.

Ratio test: D. G. Lowe, "Distinctive Image Features from Scale-Invariant Keypoints", IJCV 2004.
RANSAC PnP and the fundamental matrix come from OpenCV; guided matching (project the map's
points with a first pose, match near the projections) follows ORB-SLAM's search by
projection (R. Mur-Artal et al., IEEE T-RO 2015).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from cloudvslam.geometry import invert_pose, pose_from_rt
from cloudvslam.types import Camera, Features, Landmark

try:
    from cloudvslam import _pose_kernels  # type: ignore[attr-defined]  # C extension, no stub
except ImportError:  # optional: absent where it could not be compiled
    _pose_kernels = None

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
    best_count = int(_refinement_inliers(seed_points, seed_uv, best, camera, reprojection_px).sum())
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
        inliers = _refinement_inliers(points, image_uv, best, camera, reprojection_px)
        if inliers.sum() <= best_count:
            break
        rotation_vector = cv2.Rodrigues(best[:3, :3])[0]
        translation = best[:3, 3].reshape(3, 1).copy()
        rotation_vector, translation = cv2.solvePnPRefineLM(
            points[inliers], image_uv[inliers], matrix, None, rotation_vector, translation
        )
        candidate = pose_from_rt(cv2.Rodrigues(rotation_vector)[0], translation)
        count = int(_refinement_inliers(points, image_uv, candidate, camera, reprojection_px).sum())
        if count < best_count:
            break
        best, best_count = candidate, count
    return PoseEstimate(invert_pose(best), best_count)


def _project_native(
    points_world: np.ndarray, cam_from_world: np.ndarray, camera: Camera
) -> tuple[np.ndarray, np.ndarray]:
    """``project_points`` in C (the same operations; no BLAS call for a product this small)."""
    assert _pose_kernels is not None
    projected = np.empty((len(points_world), 2))
    in_front = np.empty(len(points_world), dtype=bool)
    _pose_kernels.project_points(
        np.ascontiguousarray(points_world, dtype=np.float64),
        np.ascontiguousarray(cam_from_world, dtype=np.float64),
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        projected,
        in_front,
    )
    return projected, in_front


def _refinement_inliers(
    points_world: np.ndarray,
    image_uv: np.ndarray,
    cam_from_world: np.ndarray,
    camera: Camera,
    threshold_px: float,
) -> np.ndarray:
    """``reprojection_inliers`` for ``refine_pose``: the projection in C where it is built,
    the error as ``np.linalg.norm`` computes it (``reprojection_inliers`` itself stays as it
    is: the search's verification uses it)."""
    if _pose_kernels is None:
        return reprojection_inliers(points_world, image_uv, cam_from_world, camera, threshold_px)
    projected, in_front = _project_native(points_world, cam_from_world, camera)
    offsets = projected - image_uv
    error = np.sqrt(offsets[:, 0] * offsets[:, 0] + offsets[:, 1] * offsets[:, 1])
    return in_front & (error < threshold_px)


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
    so the nearest-keypoint search runs once: it keeps each point's ``neighbours + spare``
    nearest keypoints within ``radius + margin`` of its projection, and their descriptor
    distances; a later round only re-projects those points and re-measures pixel distances
    to their candidates. When any projection moves by more than the margin, the search runs
    again.

    The search and the choice run in C (``pose_kernels.c``: a grid of the keypoints instead
    of the k-d tree) where the extension is built, else in numpy; both give the k-d tree's
    answer. Keypoints at the very same distance from a projection (ORB puts some keypoints
    at one position) are ordered by the k-d tree's traversal, so the rows where that happens
    are asked of the k-d tree itself.

    Args:
        query: The query's features (undistorted keypoints).
        camera: The query camera (its pinhole).
        points: (P, 3) float64 map points (world).
        words: (P, 4) uint64 their descriptor words (``stack_landmark_points``).
    """

    MARGIN_PX = 6.0
    SPARE = 4
    # The C search's code path: "auto" (AVX2 where the CPU has it), "avx2" or "portable".
    SEARCH_PATH = "auto"

    def __init__(
        self, query: Features, camera: Camera, points: np.ndarray, words: np.ndarray
    ) -> None:
        self.query = query
        self.camera = camera
        self.points = points
        self.words = np.ascontiguousarray(words)
        self._keypoints = _QueryKeypoints(query)
        self._cache: _Candidates | None = None

    def with_points(self, points: np.ndarray, words: np.ndarray) -> GuidedMatcher:
        """A matcher of other map points against the same query (sharing its keypoint
        index)."""
        matcher = copy.copy(self)
        matcher.points, matcher.words = points, np.ascontiguousarray(words)
        matcher._cache = None
        return matcher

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
        if not len(self._keypoints.uv) or not len(self.points):
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        cache = self._cache
        projected = None
        if cache is not None and cache.key == (radius_px, neighbours):
            projected, in_front = self._project(cache.points, cam_from_world)
            moved = np.abs(projected - cache.projected).max(initial=0.0)
            if not np.all(in_front) or moved > self.MARGIN_PX:
                projected = None
        if projected is None:
            projected_all, in_front_all = self._project(self.points, cam_from_world)
            cache = self._search(projected_all, in_front_all, radius_px, neighbours)
            self._cache = cache
            projected = cache.projected
        assert cache is not None
        if _pose_kernels is not None and max_distance < _NO_MATCH:
            return self._select_native(cache, projected, radius_px, max_distance)
        return self._select(cache, projected, radius_px, max_distance)

    def _project(
        self, points: np.ndarray, cam_from_world: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``project_points``, in C where it is built."""
        if _pose_kernels is None:
            return project_points(points, cam_from_world, self.camera)
        return _project_native(points, cam_from_world, self.camera)

    def _select(
        self, cache: _Candidates, projected: np.ndarray, radius_px: float, max_distance: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The choice among the candidates, in numpy."""
        rows, candidates, hamming = cache.rows, cache.candidates, cache.hamming
        camera = self.camera
        inside = (projected[:, 0] >= 0) & (projected[:, 0] < camera.width)
        inside &= (projected[:, 1] >= 0) & (projected[:, 1] < camera.height)
        # Pixel distances to the candidates now; those beyond the radius drop out. The best
        # descriptor wins, the nearer keypoint on a tie (distance / (2 radius) < 1).
        offsets = self._keypoints.uv[candidates] - projected[:, None, :]
        distance = np.hypot(offsets[..., 0], offsets[..., 1])
        usable = (candidates >= 0) & (distance <= radius_px) & inside[:, None]
        score = np.where(usable, hamming + distance / (2.0 * radius_px), np.inf)
        choice = np.argmin(score, axis=1)
        picked = np.arange(len(rows))
        finite = np.isfinite(score[picked, choice])
        best_hamming = np.where(finite, hamming[picked, choice], _NO_MATCH)
        # A row without a keypoint in reach (kept only when max_distance admits "none")
        # takes its nearest keypoint, as argmin over all-inf scores picks the first column
        # of candidates in distance order.
        query_index = np.where(finite, candidates[picked, choice], cache.nearest)
        keep = best_hamming <= max_distance
        point_rows, best_hamming, query_index = rows[keep], best_hamming[keep], query_index[keep]
        # Each query keypoint is used once: the closest descriptor wins, then the lowest row.
        order = np.lexsort((point_rows, best_hamming, query_index))
        first = np.ones(len(order), dtype=bool)
        first[1:] = query_index[order][1:] != query_index[order][:-1]
        chosen = np.sort(order[first])
        return point_rows[chosen].astype(np.int64), query_index[chosen].astype(np.int64)

    def _select_native(
        self, cache: _Candidates, projected: np.ndarray, radius_px: float, max_distance: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``_select`` in C (the same operations, in one pass)."""
        assert _pose_kernels is not None
        point_rows = np.empty(len(cache.rows), dtype=np.int64)
        query_rows = np.empty(len(cache.rows), dtype=np.int64)
        count = _pose_kernels.guided_select(
            np.ascontiguousarray(projected),
            cache.candidates,
            cache.hamming,
            cache.rows,
            self._keypoints.uv,
            float(radius_px),
            int(max_distance),
            float(self.camera.width),
            float(self.camera.height),
            point_rows,
            query_rows,
        )
        return point_rows[:count], query_rows[:count]

    def _search(
        self, projected: np.ndarray, in_front: np.ndarray, radius_px: float, neighbours: int
    ) -> _Candidates:
        """The nearest-keypoint search over all points: candidates (R, k) (-1: none) and
        their Hamming distances, of the points (R,) that project near the image and have a
        keypoint near them (the others cannot match in any later round either)."""
        k = min(neighbours + self.SPARE, len(self._keypoints.uv))
        bound = radius_px + self.MARGIN_PX
        if _pose_kernels is not None and k <= _MAX_NATIVE_NEIGHBOURS:
            rows, candidates, hamming, nearest = self._search_native(projected, in_front, bound, k)
        else:
            camera, margin = self.camera, self.MARGIN_PX
            near_image = in_front & (projected[:, 0] >= -margin)
            near_image &= projected[:, 0] < camera.width + margin
            near_image &= (projected[:, 1] >= -margin) & (projected[:, 1] < camera.height + margin)
            rows = np.nonzero(near_image)[0]
            candidates, hamming = self._tree_candidates(rows, projected[rows], bound, k)
            any_found = (candidates >= 0).any(axis=1)
            rows, candidates, hamming = rows[any_found], candidates[any_found], hamming[any_found]
            nearest = candidates[:, 0]
        points = np.ascontiguousarray(self.points[rows])
        return _Candidates(
            (radius_px, neighbours), rows, points, projected[rows], candidates, hamming, nearest
        )

    def _search_native(
        self, projected: np.ndarray, in_front: np.ndarray, bound: float, k: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The search in C, each row's candidates by Hamming distance (stably: the choice
        picks the same), and each row's nearest keypoint; rows where keypoints at equal
        distances make the k-d tree's order matter are asked of the k-d tree."""
        assert _pose_kernels is not None
        count = len(self.points)
        rows = np.empty(count, dtype=np.int64)
        candidates = np.empty((count, k), dtype=np.int64)
        hamming = np.empty((count, k), dtype=np.int32)
        nearest = np.empty(count, dtype=np.int64)
        tied = np.empty(count, dtype=bool)
        found = _pose_kernels.guided_search(
            np.ascontiguousarray(projected),
            np.ascontiguousarray(in_front),
            self._keypoints.uv,
            self._keypoints.words,
            self.words,
            float(self.camera.width),
            float(self.camera.height),
            self.MARGIN_PX,
            float(bound),
            k,
            rows,
            candidates,
            hamming,
            nearest,
            tied,
            self.SEARCH_PATH,
        )
        rows, candidates, hamming, nearest, tied = (
            rows[:found],
            candidates[:found],
            hamming[:found],
            nearest[:found],
            tied[:found],
        )
        if tied.any():
            tied_rows = rows[tied]
            tree_candidates = self._tree_nearest(projected[tied_rows], bound, k)
            nearest[tied] = tree_candidates[:, 0]
            tree_hamming = np.empty(tree_candidates.shape, dtype=np.int32)
            _pose_kernels.guided_rank(
                tree_candidates, tied_rows, self._keypoints.words, self.words, tree_hamming
            )
            candidates[tied], hamming[tied] = tree_candidates, tree_hamming
        return rows, candidates, hamming, nearest

    def _tree_nearest(self, projected: np.ndarray, bound: float, k: int) -> np.ndarray:
        """(R, k) int64 the k-d tree's k nearest keypoints closer than ``bound`` to (R, 2)
        projections, nearest first (-1: none)."""
        keypoints = self._keypoints
        _, nearest = keypoints.tree().query(projected, k=k, distance_upper_bound=bound)
        nearest = np.asarray(nearest, dtype=np.int64).reshape(len(projected), k)
        return np.where(nearest < len(keypoints.uv), nearest, -1)  # missing ones come as n

    def _tree_candidates(
        self, rows: np.ndarray, projected: np.ndarray, bound: float, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k-d tree's k nearest keypoints closer than ``bound`` to (R, 2) projections of
        the points ``rows``: (R, k) keypoints (-1: none) and their Hamming distances."""
        keypoints = self._keypoints
        candidates = self._tree_nearest(projected, bound, k)
        found = candidates >= 0
        hamming = np.full((len(rows), k), _NO_MATCH, dtype=np.int32)
        slot_rows, slot_columns = np.nonzero(found)
        hamming[slot_rows, slot_columns] = np.bitwise_count(
            np.bitwise_xor(
                keypoints.words[candidates[slot_rows, slot_columns]],
                self.words[rows[slot_rows]],
            )
        ).sum(axis=1, dtype=np.int32)
        return candidates, hamming


# The Hamming distance of "no candidate"; any real one is at most 256.
_NO_MATCH = 10_000
_MAX_NATIVE_NEIGHBOURS = 64


class _QueryKeypoints:
    """A query's keypoints as the guided matchers of its frame search them: float64 pixels,
    descriptor words, and a k-d tree built on first use."""

    def __init__(self, query: Features) -> None:
        self.uv = np.ascontiguousarray(query.keypoints_uv, dtype=np.float64)
        self.words = np.ascontiguousarray(query.descriptors).view(np.uint64)
        self._source = query.keypoints_uv
        self._tree: cKDTree | None = None

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self._source)
        return self._tree


@dataclass
class _Candidates:
    """What a guided matcher's search found, for its later rounds.

    Attributes:
        key: (radius, neighbours) the search ran with.
        rows: (R,) int64 points with a keypoint near their projection.
        points: (R, 3) those points.
        projected: (R, 2) where they projected at the search.
        candidates: (R, k) int64 their nearest keypoints (-1: none), nearest first, or (from
            the C search) by descriptor distance, stably: the choice is the same.
        hamming: (R, k) int32 the descriptor distances to those (10,000: none).
        nearest: (R,) int64 the nearest keypoint of each.
    """

    key: tuple[float, int]
    rows: np.ndarray
    points: np.ndarray
    projected: np.ndarray
    candidates: np.ndarray
    hamming: np.ndarray
    nearest: np.ndarray
