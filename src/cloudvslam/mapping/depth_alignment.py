"""Point-to-plane ICP between two depth images: the edge a PnP fit starts, refined on depth.

PnP places a camera from the few hundred keypoints that carry a depth; their errors (the
keypoint's pixel, the depth at that pixel) do not average out over a keyframe step. Depth ICP
uses every valid pixel of both depth images: each query point is projected into the
reference depth image (projective data association, as in R. Newcombe et al., "KinectFusion:
Real-Time Dense Surface Mapping and Tracking", ISMAR 2011), and the distance to the tangent
plane there is minimised (Y. Chen and G. Medioni, "Object modelling by registration of
multiple range images", 1992) by Gauss-Newton on a small motion (K.-L. Low, "Linear
least-squares optimization for point-to-plane ICP surface registration", UNC TR04-004, 2004),
with Huber weights on a robust (MAD) scale.

The information of the fit is J^T W J / sigma^2 at the solution, capped to an effective number
of correspondences (neighbouring pixels' errors are correlated; 10,000 pixels are not 10,000
independent looks). A fit that moves the PnP pose too far, finds too few correspondences or
leaves a direction unconstrained (a corridor's walls say nothing about motion along it) is
refused, and the PnP pose stands.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cloudvslam.geometry import pose_from_rt, rotation_angle_deg, se3_adjoint
from cloudvslam.mapping.settings import DepthAlignmentSettings
from cloudvslam.types import Camera

# An update smaller than this ends the iterations (0.1 mm, 0.006 deg: far below depth noise).
_CONVERGED_M = 1e-4
_CONVERGED_RAD = 1e-4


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


@dataclass(frozen=True)
class _Cloud:
    points: np.ndarray  # (N, 3) camera coordinates of the valid pixels
    normals: np.ndarray  # (N, 3) unit normals, facing the camera
    grid_points: np.ndarray  # (H, W, 3), for lookups by pixel
    grid_normals: np.ndarray  # (H, W, 3)
    grid_valid: np.ndarray  # (H, W) bool


def _cloud(depth: DepthMap, settings: DepthAlignmentSettings) -> _Cloud:
    """Points and normals (from the neighbouring pixels) of a depth grid."""
    camera = depth.camera
    z = depth.depth_m.astype(np.float64)
    rows, cols = np.mgrid[0 : z.shape[0], 0 : z.shape[1]]
    points = np.stack(
        [(cols - camera.cx) / camera.fx * z, (rows - camera.cy) / camera.fy * z, z], axis=-1
    )
    normals = np.full_like(points, np.nan)
    valid = np.zeros(z.shape, dtype=bool)
    if z.shape[0] >= 3 and z.shape[1] >= 3:
        across = points[1:-1, 2:] - points[1:-1, :-2]
        down = points[2:, 1:-1] - points[:-2, 1:-1]
        normal = np.cross(across, down)
        with np.errstate(invalid="ignore", divide="ignore"):
            normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
            centre = z[1:-1, 1:-1]
            # A depth edge between the neighbours gives no surface normal.
            jump = np.maximum(np.abs(across[..., 2]), np.abs(down[..., 2]))
            inner = (
                np.isfinite(normal).all(axis=-1)
                & (centre >= settings.min_depth_m)
                & (centre <= settings.max_depth_m)
                & (jump <= settings.max_depth_jump * centre)
            )
        # Normals face the camera (a point's normal and its ray point opposite ways).
        facing = np.sum(normal * points[1:-1, 1:-1], axis=-1) > 0
        normal[facing] *= -1
        normals[1:-1, 1:-1] = normal
        valid[1:-1, 1:-1] = inner
    return _Cloud(points[valid], normals[valid], points, normals, valid)


@dataclass(frozen=True)
class _Linearized:
    jacobian: np.ndarray  # (M, 6) d residual / d (omega, v), left perturbation in the reference
    residuals: np.ndarray  # (M,) point-to-plane distances, metres
    weights: np.ndarray  # (M,) Huber weights


def _linearize(
    reference: _Cloud,
    camera: Camera,
    query: _Cloud,
    reference_from_query: np.ndarray,
    settings: DepthAlignmentSettings,
) -> _Linearized:
    """Pairs by projecting the query points into the reference grid, and their Jacobian."""
    rotation, translation = reference_from_query[:3, :3], reference_from_query[:3, 3]
    moved = query.points @ rotation.T + translation
    turned = query.normals @ rotation.T
    with np.errstate(invalid="ignore", divide="ignore"):
        cols = np.round(camera.fx * moved[:, 0] / moved[:, 2] + camera.cx)
        rows = np.round(camera.fy * moved[:, 1] / moved[:, 2] + camera.cy)
    height, width = reference.grid_valid.shape
    inside = (moved[:, 2] > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    index = np.flatnonzero(inside)
    cols_i, rows_i = cols[index].astype(np.intp), rows[index].astype(np.intp)
    keep = reference.grid_valid[rows_i, cols_i]
    index, cols_i, rows_i = index[keep], cols_i[keep], rows_i[keep]
    target = reference.grid_points[rows_i, cols_i]
    target_normals = reference.grid_normals[rows_i, cols_i]
    source = moved[index]
    close = np.linalg.norm(source - target, axis=1) <= settings.max_distance_m
    alike = np.sum(turned[index] * target_normals, axis=1) >= settings.min_normal_cosine
    pair = close & alike
    source, target, target_normals = source[pair], target[pair], target_normals[pair]
    residuals = np.sum((source - target) * target_normals, axis=1)
    # d r / d(omega, v) for source <- Exp(omega, v) source: n . (omega x p + v).
    jacobian = np.concatenate([np.cross(source, target_normals), target_normals], axis=1)
    scale = 1.4826 * float(np.median(np.abs(residuals))) if len(residuals) else 0.0
    threshold = settings.huber_scale * max(scale, 1e-6)
    weights = np.minimum(1.0, threshold / np.maximum(np.abs(residuals), 1e-12))
    return _Linearized(jacobian, residuals, weights)


def align_depth(
    reference: DepthMap,
    query: DepthMap,
    reference_from_query: np.ndarray,
    settings: DepthAlignmentSettings,
) -> DepthFit:
    """Refine ``reference_from_query`` (the query camera in the reference camera) on depth.

    Args:
        reference: The reference keyframe's depth.
        query: The query image's depth.
        reference_from_query: (4, 4) starting pose, the PnP fit.
        settings: Association, iterations and acceptance.

    Returns:
        The refined pose and its information, or a refusal with its reason.
    """
    reference_cloud = _cloud(reference, settings)
    query_cloud = _cloud(query, settings)
    if len(query_cloud.points) < settings.min_correspondences:
        return DepthFit(None, None, 0, 0.0, f"{len(query_cloud.points)} valid query points")
    pose = np.array(reference_from_query, dtype=np.float64)
    for _ in range(settings.iterations):
        linear = _linearize(reference_cloud, reference.camera, query_cloud, pose, settings)
        if len(linear.residuals) < settings.min_correspondences:
            return DepthFit(None, None, len(linear.residuals), 0.0, "too few correspondences")
        weighted = linear.jacobian * linear.weights[:, None]
        hessian = weighted.T @ linear.jacobian
        gradient = weighted.T @ linear.residuals
        # A little damping keeps an unconstrained direction still instead of wild.
        damping = 1e-9 * float(np.trace(hessian)) * np.eye(6)
        step = -np.linalg.solve(hessian + damping, gradient)
        pose = pose_from_rt(cv2.Rodrigues(step[:3].reshape(3, 1))[0], step[3:]) @ pose
        if np.linalg.norm(step[:3]) < _CONVERGED_RAD and np.linalg.norm(step[3:]) < _CONVERGED_M:
            break
    linear = _linearize(reference_cloud, reference.camera, query_cloud, pose, settings)
    count = len(linear.residuals)
    if count < settings.min_correspondences:
        return DepthFit(None, None, count, 0.0, "too few correspondences")
    rms = float(np.sqrt(np.mean(linear.residuals**2)))
    correction = np.linalg.inv(reference_from_query) @ pose
    moved = float(np.linalg.norm(correction[:3, 3]))
    turned = rotation_angle_deg(correction[:3, :3])
    if moved > settings.max_correction_m or turned > settings.max_correction_deg:
        return DepthFit(
            None, None, count, rms, f"moved the PnP pose {moved * 100:.1f} cm, {turned:.1f} deg"
        )
    information = _right_information(linear, pose, settings)
    weakest = _weakest_constraint(information, float(np.median(query_cloud.points[:, 2])))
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
    images, with the alignment's own pairing: how well that pose explains both images."""
    linear = _linearize(
        _cloud(reference, settings),
        reference.camera,
        _cloud(query, settings),
        np.asarray(reference_from_query, dtype=np.float64),
        settings,
    )
    return linear.residuals


def _weakest_constraint(information: np.ndarray, depth_m: float) -> float:
    """The smallest eigenvalue of the information over its largest, with rotations turned
    into metres at the scene's depth (so that both kinds of motion compare); 0 when some
    motion changes no residual (a single plane, a corridor's walls)."""
    scale = np.diag([1.0 / depth_m] * 3 + [1.0] * 3)
    eigenvalues = np.linalg.eigvalsh(scale @ information @ scale)
    return float(max(eigenvalues[0], 0.0) / eigenvalues[-1]) if eigenvalues[-1] > 0 else 0.0


def _right_information(
    linear: _Linearized, pose: np.ndarray, settings: DepthAlignmentSettings
) -> np.ndarray:
    """J^T W J / sigma^2, capped, moved from the left perturbation to gtsam's right one."""
    weights = linear.weights
    variance = float(np.sum(weights * linear.residuals**2) / max(np.sum(weights), 1e-12))
    weighted = linear.jacobian * weights[:, None]
    left = weighted.T @ linear.jacobian / max(variance, settings.min_residual_m**2)
    left *= min(1.0, settings.effective_points / len(linear.residuals))
    # Exp(xi_left) T = T Exp(xi_right) with xi_left = Ad_T xi_right.
    adjoint = se3_adjoint(pose)
    right = adjoint.T @ left @ adjoint
    return 0.5 * (right + right.T)
