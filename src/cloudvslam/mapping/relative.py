"""The relative pose of an image against a keyframe's 3D points, with its information matrix.

One routine serves odometry, local edges, loop closure and relocalization: ORB matches by
the project's Hamming kernel and Lowe's ratio test, RANSAC PnP refined by Levenberg-Marquardt
(``matching.verify_pnp``), the inliers' coverage of the image, and the Gauss-Newton
information of the fit (the inverse covariance of the pose, from the reprojection Jacobian
and the residuals' variance at the solution; R. Hartley and A. Zisserman, "Multiple View
Geometry", 2nd ed., sec. 5.2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from cloudvslam.geometry import invert_pose
from cloudvslam.kernels import HammingKernel
from cloudvslam.mapping.depth_alignment import DepthMap, SurfaceCache, align_surfaces
from cloudvslam.mapping.settings import DepthAlignmentSettings, RelativePoseSettings
from cloudvslam.matching import Matches, covered_cells, ratio_test, verify_pnp
from cloudvslam.types import Camera, Features

logger = logging.getLogger(__name__)


@dataclass
class Observation:
    """What mapping keeps of one frame: its features and their 3D points in its own camera.

    Attributes:
        frame_index: Index of the frame in its dataset.
        timestamp_ns: Capture time.
        camera: Intrinsics of the image.
        features: ORB keypoints (N, 2) and descriptors (N, 32).
        points_cam: (N, 3) float32 camera coordinates of each keypoint from depth, metres;
            rows of NaN where the depth is invalid.
        depth: The subsampled depth image, for refining edges (None: not kept, as for the
            keyframes of an existing database).
    """

    frame_index: int
    timestamp_ns: int
    camera: Camera
    features: Features
    points_cam: np.ndarray
    depth: DepthMap | None = None

    @property
    def valid_points(self) -> int:
        return int(np.isfinite(self.points_cam[:, 0]).sum())


@dataclass
class RelativePose:
    """A verified pose of a query image relative to a reference keyframe.

    Attributes:
        reference_from_query: (4, 4) ``reference_from_cam`` of the query camera.
        information: (6, 6) inverse covariance of ``reference_from_query`` for a right
            perturbation ``T * Exp(xi)``, xi = (rotation rad, translation m) as in gtsam.
        inliers: PnP inliers.
        matches: Ratio-test matches.
        cells: Cells of an 8 x 8 grid over the query image holding an inlier.
        rms_px: Root-mean-square reprojection error of the inliers, pixels.
        depth_pairs: When the pose and information are a depth alignment's
            (``refine_by_depth``), its point pairs; 0 for the PnP fit.
    """

    reference_from_query: np.ndarray
    information: np.ndarray
    inliers: int
    matches: int
    cells: int
    rms_px: float
    depth_pairs: int = 0

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0


def match_descriptors(
    kernel: HammingKernel,
    query: Features,
    references: list[Features],
    settings: RelativePoseSettings,
) -> list[Matches]:
    """Ratio-test matches of the query against each reference, in one kernel call.

    Returns:
        One ``Matches`` per reference; ``landmark_indices`` index that reference's keypoints.
    """
    if not references or len(query) == 0:
        return [Matches(*(np.zeros(0, np.int32),) * 3) for _ in references]
    train = np.ascontiguousarray(np.concatenate([ref.descriptors for ref in references]))
    offsets = np.concatenate([[0], np.cumsum([len(ref) for ref in references])]).astype(np.int64)
    knn = kernel.knn2(query.descriptors, train, offsets)
    return [
        ratio_test(
            knn.best_index[segment],
            knn.best_distance[segment],
            knn.second_distance[segment],
            int(offsets[segment]),
            settings.ratio,
            settings.max_distance,
        )
        for segment in range(len(references))
    ]


def estimate_relative_pose(
    reference: Observation,
    query: Features,
    camera: Camera,
    matches: Matches,
    settings: RelativePoseSettings,
) -> RelativePose | None:
    """RANSAC PnP of the query camera against the reference's 3D points.

    Args:
        reference: The keyframe whose ``points_cam`` are the 3D side.
        query: Features of the image to place.
        camera: The query image's camera.
        matches: Ratio-test matches, query keypoints to reference keypoints.
        settings: PnP thresholds.

    Returns:
        The pose and its information, or None when PnP found no pose.
    """
    if len(matches) < settings.min_matches:
        return None
    points_cam = reference.points_cam
    with np.errstate(invalid="ignore"):
        far = points_cam[:, 2] > settings.max_depth_m
    if far.any():
        # Depth noise grows with the square of the range: far points only blur the pose.
        points_cam = points_cam.copy()
        points_cam[far] = np.nan
    verification = verify_pnp(
        query.keypoints_uv,
        points_cam,
        matches,
        camera,
        settings.reprojection_px,
        settings.iterations,
        settings.confidence,
        settings.min_matches,
        settings.pnp_solver,
    )
    if verification.cam_from_world is None or verification.count < 6:
        return None
    inliers = matches.subset(verification.inliers)
    points = points_cam[inliers.landmark_indices].astype(np.float64)
    uv = query.keypoints_uv[inliers.query_indices].astype(np.float64)
    query_from_reference = verification.cam_from_world
    information, rms_px = pnp_information(points, uv, query_from_reference, camera)
    return RelativePose(
        reference_from_query=invert_pose(query_from_reference),
        information=information,
        inliers=len(inliers),
        matches=len(matches),
        cells=covered_cells(uv, camera),
        rms_px=rms_px,
    )


def pnp_information(
    points_reference: np.ndarray,
    uv: np.ndarray,
    query_from_reference: np.ndarray,
    camera: Camera,
) -> tuple[np.ndarray, float]:
    """Gauss-Newton information of a PnP pose, for a right perturbation of its inverse.

    With ``reference_from_query * Exp(xi)`` the query sees a reference point ``X`` at
    ``p = Exp(-xi) p0`` (``p0 = query_from_reference X``), so dp/dxi = [[p0]x, -I]; the
    pinhole projection's Jacobian follows. Information = J^T J / sigma^2 with the
    residuals' variance sigma^2 = sum r^2 / (2N - 6).

    Args:
        points_reference: (N, 3) inlier points in the reference camera, metres.
        uv: (N, 2) their keypoints in the query image, pixels.
        query_from_reference: (4, 4) the refined PnP pose.
        camera: The query camera.

    Returns:
        The (6, 6) information (rotation first, then translation) and the RMS error in px.
    """
    p = points_reference @ query_from_reference[:3, :3].T + query_from_reference[:3, 3]
    x, y, z = p[:, 0], p[:, 1], np.maximum(p[:, 2], 1e-6)
    projected = np.stack([camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy], axis=1)
    residuals = projected - uv
    count = len(p)
    # d(u, v)/dp, (N, 2, 3)
    projection = np.zeros((count, 2, 3))
    projection[:, 0, 0] = camera.fx / z
    projection[:, 0, 2] = -camera.fx * x / z**2
    projection[:, 1, 1] = camera.fy / z
    projection[:, 1, 2] = -camera.fy * y / z**2
    # dp/dxi = [[p]x, -I], (N, 3, 6)
    skew = np.zeros((count, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = -p[:, 2], p[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = p[:, 2], -p[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = -p[:, 1], p[:, 0]
    motion = np.concatenate([skew, -np.broadcast_to(np.eye(3), (count, 3, 3))], axis=2)
    jacobian = np.einsum("nij,njk->nik", projection, motion).reshape(-1, 6)
    squared = float(np.sum(residuals**2))
    variance = max(squared / max(2 * count - 6, 1), 1e-4)
    information = jacobian.T @ jacobian / variance
    return 0.5 * (information + information.T), float(np.sqrt(squared / count))


def refine_by_depth(
    reference: Observation,
    query: Observation,
    pose: RelativePose,
    settings: DepthAlignmentSettings,
    surfaces: SurfaceCache,
) -> RelativePose:
    """The PnP pose refined by point-to-plane ICP on both depth images, when they are kept
    and the alignment is accepted (``depth_alignment.align_surfaces``); else ``pose`` itself.
    The images' surfaces come from ``surfaces`` (a keyframe's serves all its edges)."""
    if not settings.enabled or reference.depth is None or query.depth is None:
        return pose
    fit = align_surfaces(
        surfaces.surface(reference.depth, settings),
        surfaces.surface(query.depth, settings),
        pose.reference_from_query,
        settings,
    )
    if fit.reference_from_query is None or fit.information is None:
        logger.debug(
            "frame %d against %d: depth alignment refused (%s); PnP pose kept",
            query.frame_index,
            reference.frame_index,
            fit.problem,
        )
        return pose
    return replace(
        pose,
        reference_from_query=fit.reference_from_query,
        information=fit.information,
        depth_pairs=fit.correspondences,
    )
