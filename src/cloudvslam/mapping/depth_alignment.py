"""ICP between two depth images: the edge a PnP fit starts, refined on depth.

PnP places a camera from the few hundred keypoints that carry a depth; their errors (the
keypoint's pixel, the depth at that pixel) do not average out over a keyframe step. Depth ICP
uses the whole surface both depth images see: the valid pixels of each become a point cloud,
thinned on a voxel grid, and small_gicp (K. Koide, "small_gicp: Efficient and parallel
algorithms for point cloud registration", JOSS 2024) aligns them, pairing every query point
with its nearest reference point (a k-d tree). The pose is Generalized-ICP's (A. Segal et al.,
"Generalized-ICP", RSS 2009: each point's local surface from its neighbours, on both sides),
in two passes: pairs up to a coarse correspondence distance from the PnP start, then up to a
fine one from there. Dropping the pairs farther apart is the robustness small_gicp offers;
the fine pass keeps the flying pixels of depth edges and the parts one image sees and the
other does not out of the final fit.

The information is point-to-plane's (Y. Chen and G. Medioni, "Object modelling by
registration of multiple range images", 1992) at that pose, with the coarse distance:
small_gicp's Hessian J^T J for a right perturbation ``T * Exp(xi)``, xi = (rotation,
translation), as in gtsam, over the residuals' variance, in metres (GICP's own is in units of
its normalised covariances), capped to an effective number of correspondences (neighbouring
pixels' errors are correlated; 10,000 points are not 10,000 independent looks). A fit that
moves the PnP pose too far, finds too few correspondences or leaves a direction
unconstrained (a corridor's walls say nothing about motion along it) is refused, and the PnP
pose stands.

The schedule was chosen on 7-Scenes 0:500 (keyframe ATE after the pose graph, ``--poses
slam``), which docs/mapping.md reports, so that figure is not held out: the projective numpy
ICP this replaces 2.27 cm; small_gicp point-to-plane in one pass 4.84 cm, in three passes
3.35 cm; GICP in one pass 3.21 cm, in two passes 2.02 cm. Checked on 500:1000 mapped alone
(not used to choose): numpy 3.61 cm, GICP in one pass 5.80 cm, in two passes 3.76 cm
(odometry before the pose graph 3.86, 5.44 and 2.96 cm). bench/bench_icp.py times them.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import small_gicp

from cloudvslam.errors import ConfigError
from cloudvslam.geometry import rotation_angle_deg
from cloudvslam.mapping.settings import DepthAlignmentSettings
from cloudvslam.types import Camera

# An update smaller than this ends the iterations (0.5 mm, 0.03 deg: below depth noise; on the
# synthetic corridor, where the walls leave the motion along it weak and the steps creep,
# point-to-plane took 45 % less time than at 0.1 mm, for the same error against the truth).
_CONVERGED_M = 5e-4
_CONVERGED_RAD = 5e-4
# Neighbours that fit a point's local surface (small_gicp's default; on the
# default voxel grid they span about 15 cm of surface).
_NEIGHBOURS = 20


@dataclass(frozen=True)
class DepthMap:
    """A depth image subsampled for alignment.

    Attributes:
        depth_m: (H, W) float32 metres, NaN where invalid.
        camera: The pinhole camera of this grid (the image's, scaled by the step).
    """

    depth_m: np.ndarray
    camera: Camera


def subsample_depth(depth_m: np.ndarray, camera: Camera, step: int) -> DepthMap:
    """Every ``step``-th pixel of a depth image registered to the (undistorted) ``camera``."""
    grid = np.ascontiguousarray(depth_m[::step, ::step], dtype=np.float32)
    height, width = grid.shape
    # Pixel (u, v) of the grid is pixel (step u, step v) of the image.
    scaled = Camera(
        width, height, camera.fx / step, camera.fy / step, camera.cx / step, camera.cy / step
    )
    return DepthMap(grid, scaled)


@dataclass(frozen=True)
class DepthFit:
    """The outcome of one alignment.

    Attributes:
        reference_from_query: (4, 4) refined pose, or None when the fit was refused.
        information: (6, 6) inverse covariance for a right perturbation ``T * Exp(xi)``,
            xi = (rotation rad, translation m) as in gtsam, already capped; None if refused.
        correspondences: Point pairs used at the solution.
        rms_m: Root-mean-square point-to-plane distance of those pairs.
        problem: Why the fit was refused, or "" when it was accepted.
    """

    reference_from_query: np.ndarray | None
    information: np.ndarray | None
    correspondences: int
    rms_m: float
    problem: str = ""


def camera_points(depth: DepthMap, settings: DepthAlignmentSettings) -> np.ndarray:
    """(N, 3) camera coordinates (metres) of the grid's pixels with a depth in range."""
    camera = depth.camera
    z = depth.depth_m.astype(np.float64)
    rows, cols = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z >= settings.min_depth_m) & (z <= settings.max_depth_m)
    z, rows, cols = z[valid], rows[valid], cols[valid]
    return np.stack([(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z], 1)


@dataclass(frozen=True)
class SurfaceKey:
    """The settings a prepared surface depends on: two alignments whose settings agree on
    these can share it (the rest, pairing, iterations and acceptance, act on the pair)."""

    min_depth_m: float
    max_depth_m: float
    voxel_m: float

    @classmethod
    def of(cls, settings: DepthAlignmentSettings) -> SurfaceKey:
        return cls(settings.min_depth_m, settings.max_depth_m, settings.voxel_m)


@dataclass(frozen=True)
class DepthSurface:
    """One depth image ready for GICP, on either side of a pair: its points thinned on the
    voxel grid, with the normals and covariances of their neighbourhoods and their k-d tree
    (the reference side pairs through it). A keyframe's depth never changes, so its
    surface serves every pair it takes part in (``SurfaceCache``).

    Attributes:
        key: The settings it was prepared with.
        valid_points: Pixels with a depth in range, before thinning.
        median_depth_m: Their median depth, metres (NaN without any).
        cloud: The thinned points, normals and covariances (a 7-Scenes image at every 2nd
            pixel on the 3 cm grid: 4,900 to 10,000 points, 1.7 MB with the tree).
        tree: The k-d tree over ``cloud``.
    """

    key: SurfaceKey
    valid_points: int
    median_depth_m: float
    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree


def prepare_surface(depth: DepthMap, settings: DepthAlignmentSettings) -> DepthSurface:
    """The surface of a depth image for ``align_surfaces``, with the given settings."""
    points = camera_points(depth, settings)
    cloud = small_gicp.voxelgrid_sampling(points, settings.voxel_m)
    tree = small_gicp.KdTree(cloud)
    small_gicp.estimate_normals_covariances(cloud, tree, num_neighbors=_NEIGHBOURS)
    median_depth_m = float(np.median(points[:, 2])) if len(points) else float("nan")
    return DepthSurface(SurfaceKey.of(settings), len(points), median_depth_m, cloud, tree)


class SurfaceCache:
    """The prepared surfaces of the depth images aligned most recently, so that a keyframe's
    is built once for all its edges while memory stays bounded: at most ``capacity``, the
    least recently used dropped first.

    Args:
        capacity: Surfaces kept (``DepthAlignmentSettings.cached_surfaces``); 0 keeps none.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.prepared = 0  # surfaces built (a test counts them)
        # id(depth) -> (depth, surface): the depth is held so that its id is not reused.
        self._entries: OrderedDict[tuple[int, SurfaceKey], tuple[DepthMap, DepthSurface]] = (
            OrderedDict()
        )

    def __len__(self) -> int:
        return len(self._entries)

    def surface(self, depth: DepthMap, settings: DepthAlignmentSettings) -> DepthSurface:
        """``depth`` prepared with ``settings``: kept from an earlier call, or built now."""
        key = (id(depth), SurfaceKey.of(settings))
        entry = self._entries.get(key)
        if entry is not None and entry[0] is depth:
            self._entries.move_to_end(key)
            return entry[1]
        surface = prepare_surface(depth, settings)
        self.prepared += 1
        if self.capacity > 0:
            self._entries[key] = (depth, surface)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        return surface


def _register(
    reference: DepthSurface,
    query: DepthSurface,
    start: np.ndarray,
    kind: str,
    distance_m: float,
    iterations: int,
) -> small_gicp.RegistrationResult:
    return small_gicp.align(
        reference.cloud,
        query.cloud,
        reference.tree,
        init_T_target_source=start,
        registration_type=kind,
        max_correspondence_distance=distance_m,
        max_iterations=iterations,
        rotation_epsilon=_CONVERGED_RAD,
        translation_epsilon=_CONVERGED_M,
    )


def align_depth(
    reference: DepthMap,
    query: DepthMap,
    reference_from_query: np.ndarray,
    settings: DepthAlignmentSettings,
) -> DepthFit:
    """Refine ``reference_from_query`` (the query camera in the reference camera) on depth.

    Prepares both surfaces for this one pair; ``align_surfaces`` takes surfaces prepared
    once, for images that take part in several pairs.

    Args:
        reference: The reference keyframe's depth.
        query: The query image's depth.
        reference_from_query: (4, 4) starting pose, the PnP fit.
        settings: Sampling, pairing, iterations and acceptance.

    Returns:
        The refined pose and its information, or a refusal with its reason.
    """
    return align_surfaces(
        prepare_surface(reference, settings),
        prepare_surface(query, settings),
        reference_from_query,
        settings,
    )


def align_surfaces(
    reference: DepthSurface,
    query: DepthSurface,
    reference_from_query: np.ndarray,
    settings: DepthAlignmentSettings,
) -> DepthFit:
    """``align_depth`` on surfaces already prepared (``prepare_surface``) with ``settings``.

    Raises:
        ConfigError: If a surface was prepared with other sampling settings.
    """
    for side, surface in (("reference", reference), ("query", query)):
        if surface.key != SurfaceKey.of(settings):
            raise ConfigError(
                f"depth alignment: the {side} surface was prepared with {surface.key}, "
                f"not with the alignment's {SurfaceKey.of(settings)}"
            )
    if query.valid_points < settings.min_correspondences:
        return DepthFit(None, None, 0, 0.0, f"{query.valid_points} valid query points")
    pose = np.asarray(reference_from_query, dtype=np.float64)
    for distance_m in (settings.max_distance_m, settings.fine_distance_m):
        fitted = _register(reference, query, pose, "GICP", distance_m, settings.iterations)
        pose = np.array(fitted.T_target_source, dtype=np.float64)
    # One linearisation at the pose (its step is not taken): the point-to-plane Hessian there.
    plane = _register(reference, query, pose, "PLANE_ICP", settings.max_distance_m, 1)
    count = int(plane.num_inliers)
    if count < settings.min_correspondences:
        return DepthFit(None, None, count, 0.0, "too few correspondences")
    # small_gicp's error is half the sum of the squared point-to-plane distances.
    variance = 2.0 * float(plane.error) / count
    rms = float(np.sqrt(variance))
    correction = np.linalg.inv(reference_from_query) @ pose
    moved = float(np.linalg.norm(correction[:3, 3]))
    turned = rotation_angle_deg(correction[:3, :3])
    if moved > settings.max_correction_m or turned > settings.max_correction_deg:
        return DepthFit(
            None, None, count, rms, f"moved the PnP pose {moved * 100:.1f} cm, {turned:.1f} deg"
        )
    information = _capped_information(np.asarray(plane.H), variance, count, settings)
    weakest = _weakest_constraint(information, query.median_depth_m)
    if weakest < settings.min_constraint:
        return DepthFit(
            None, None, count, rms, f"weakly constrained (weakest direction {weakest:.2g})"
        )
    return DepthFit(pose, information, count, rms)


def alignment_residuals(
    reference: DepthMap,
    query: DepthMap,
    reference_from_query: np.ndarray,
    settings: DepthAlignmentSettings,
) -> np.ndarray:
    """The point-to-plane distances (metres) that a given pose leaves between two depth
    images, with the alignment's own sampling and pairing: how well that pose explains both
    images."""
    surface = prepare_surface(reference, settings)
    source = small_gicp.voxelgrid_sampling(camera_points(query, settings), settings.voxel_m)
    pose = np.asarray(reference_from_query, dtype=np.float64)
    moved = source.points()[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    found, squared_m2 = surface.tree.batch_nearest_neighbor_search(moved)
    nearest = np.asarray(found, dtype=np.int64)
    paired = (nearest >= 0) & (np.asarray(squared_m2) <= settings.max_distance_m**2)
    targets = surface.cloud.points()[nearest[paired], :3]
    normals = surface.cloud.normals()[nearest[paired], :3]
    return np.sum((moved[paired] - targets) * normals, axis=1)


def _weakest_constraint(information: np.ndarray, depth_m: float) -> float:
    """The smallest eigenvalue of the information over its largest, with rotations turned
    into metres at the scene's depth (so that both kinds of motion compare); 0 when some
    motion changes no residual (a single plane, a corridor's walls)."""
    scale = np.diag([1.0 / depth_m] * 3 + [1.0] * 3)
    eigenvalues = np.linalg.eigvalsh(scale @ information @ scale)
    return float(max(eigenvalues[0], 0.0) / eigenvalues[-1]) if eigenvalues[-1] > 0 else 0.0


def _capped_information(
    hessian: np.ndarray, variance: float, count: int, settings: DepthAlignmentSettings
) -> np.ndarray:
    """J^T J / sigma^2 (already for gtsam's right perturbation), capped to the effective
    number of correspondences."""
    information = hessian / max(variance, settings.min_residual_m**2)
    information *= min(1.0, settings.effective_points / count)
    return 0.5 * (information + information.T)
