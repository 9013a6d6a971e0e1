"""A z-up map frame for maps made without ground truth (ROS REP 103/105: x/y on the floor).

Mapping (``map_sequence``) gives poses in the first keyframe's optical frame (z forward, y
down). The datasets have no IMU, so "up" must come from something the map itself measures:

- ``trajectory``: a ground robot's camera moves in a plane parallel to the floor. The normal
  of the least-squares plane through the keyframe centres (SVD) is up, its sign that of the
  cameras' mean image-up direction (-y of the optical frames). A straight line, a handful of
  keyframes or a path that climbs as much as it spreads leave that normal to the noise and
  are refused (``TrajectoryThresholds``).
- ``floor``: the dominant plane (seeded RANSAC, then a least-squares refit) among the map's
  3D points below the cameras, its normal pointing to the cameras. "Below" and the plane's
  admissible tilt are judged against the cameras' mean image-up, which is only trusted to
  ``max_tilt_deg``.
- ``none``: the first keyframe's frame is kept.

``auto`` tries ``trajectory``, then ``floor``, then keeps the frame, recording why each was
refused. The yaw is kept: x of the levelled frame is the first camera's viewing direction
projected on the floor, and the first camera sits above the origin (at its height over the
floor for ``floor``, at z = 0, the cameras' plane, for ``trajectory``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from cloudvslam.errors import ConfigError, LevellingError
from cloudvslam.geometry import transform_points
from cloudvslam.mapping.mapper import MapResult

logger = logging.getLogger(__name__)

LEVEL_METHODS = ("auto", "trajectory", "floor", "none")

# A viewing direction closer than this to up (its floor projection shorter) cannot give the
# yaw; the image-up direction (-y), which is then nearly horizontal, gives it instead.
_MIN_HEADING_NORM = 0.2


@dataclass(frozen=True)
class TrajectoryThresholds:
    """When a keyframe trajectory is too degenerate for ``trajectory`` levelling.

    Attributes:
        min_keyframes: Fewer keyframes give no plane worth the name.
        min_spread_m: RMS spread of the centres along the plane's second axis (second singular
            value / sqrt(K)); below it the path is a line (or a point) and the plane's roll
            about that line is unconstrained.
        max_flatness: Largest ratio of the smallest to the second singular value. Up to this
            ratio of off-plane to in-plane motion the path is "flat"; if the off-plane motion
            were systematic (a ramp) the normal would tilt by up to atan(ratio), 11 degrees at
            0.2, which is recorded as ``tilt_bound_deg``; a ground robot is at ~0.01.
        max_up_disagreement_deg: Largest angle between the plane's normal and the cameras'
            mean image-up: beyond it the cameras are not upright over that plane (a camera
            moved up and down a wall, not along a floor).
    """

    min_keyframes: int = 5
    min_spread_m: float = 0.3
    max_flatness: float = 0.2
    max_up_disagreement_deg: float = 45.0


@dataclass(frozen=True)
class FloorSettings:
    """RANSAC of the floor plane among the map's points (see ``level_by_floor``).

    Attributes:
        below_cameras_m: Points at least this far below the lowest camera (along the
            cameras' mean image-up) are floor candidates.
        inlier_m: Distance to the plane that counts as on it.
        max_tilt_deg: Largest angle between a candidate plane's normal and the cameras'
            mean image-up. That mean leans forward by the cameras' mean pitch (25 deg on
            7-Scenes redkitchen, a hand-held camera looking down at a counter), and walls
            are at 90 deg: 45 keeps the one and excludes the other.
        iterations: RANSAC samples.
        sample_radius_m: A sample's three points lie this close to the first.
        max_points: Candidates are subsampled to this many first.
        min_inliers: Fewer inliers and there is no floor.
        seed: Seed of the sampling.
    """

    below_cameras_m: float = 0.3
    inlier_m: float = 0.02
    max_tilt_deg: float = 45.0
    iterations: int = 300
    sample_radius_m: float = 0.5
    max_points: int = 20_000
    min_inliers: int = 300
    seed: int = 0


@dataclass(frozen=True)
class Levelling:
    """How a map was levelled.

    Attributes:
        method: ``trajectory``, ``floor`` or ``none`` (what was applied).
        levelled_from_mapped: (4, 4) rigid transform from the frame mapping produced (the
            first keyframe's optical frame) to the stored, levelled one.
        up_in_mapped: (3,) unit up vector in the frame mapping produced.
        residual_m: RMS distance of the fitted samples (keyframe centres, floor inliers) to
            the plane.
        quality: ``trajectory``: smallest over second singular value (flatness, lower is
            better); ``floor``: inlier share of the floor candidates.
        tilt_bound_deg: ``trajectory``: atan(flatness), the normal's tilt if the off-plane
            motion were systematic; 0 otherwise.
        requested: The method asked for (``auto`` may fall back).
        notes: Why methods tried before this one were refused.
    """

    method: str
    levelled_from_mapped: np.ndarray
    up_in_mapped: np.ndarray
    residual_m: float = 0.0
    quality: float = 0.0
    tilt_bound_deg: float = 0.0
    requested: str = "none"
    notes: tuple[str, ...] = field(default_factory=tuple)

    def metadata(self) -> dict:
        """The database's ``map_frame`` entry (JSON-ready)."""
        return {
            "frame": "first keyframe" if self.method == "none" else "levelled",
            "method": self.method,
            "requested": self.requested,
            "levelled_from_mapped": np.round(self.levelled_from_mapped, 9).tolist(),
            "up_in_mapped": np.round(self.up_in_mapped, 9).tolist(),
            "residual_m": round(self.residual_m, 6),
            "quality": round(self.quality, 6),
            "tilt_bound_deg": round(self.tilt_bound_deg, 4),
            "notes": list(self.notes),
        }


def mean_image_up(world_from_cam: np.ndarray) -> np.ndarray:
    """(3,) unit mean of the cameras' image-up directions (-y of optical frames), in world.

    Raises:
        LevellingError: If the directions cancel out (cameras upside down to each other).
    """
    summed = -world_from_cam[:, :3, 1].sum(axis=0)
    norm = float(np.linalg.norm(summed))
    if norm < 0.5 * len(world_from_cam):
        raise LevellingError(
            f"the {len(world_from_cam)} cameras' image-up directions disagree (mean length "
            f"{norm / max(len(world_from_cam), 1):.2f} < 0.5): no up to sign a plane by"
        )
    return summed / norm


def level_by_trajectory(
    world_from_cam: np.ndarray, thresholds: TrajectoryThresholds | None = None
) -> Levelling:
    """Level by the plane of the keyframe centres.

    Args:
        world_from_cam: (K, 4, 4) keyframe poses in the mapped frame.

    Raises:
        LevellingError: If the trajectory is degenerate by ``thresholds``.
    """
    limits = thresholds or TrajectoryThresholds()
    count = len(world_from_cam)
    if count < limits.min_keyframes:
        raise LevellingError(
            f"trajectory levelling needs at least {limits.min_keyframes} keyframes, has {count}"
        )
    centres = world_from_cam[:, :3, 3]
    _, singular, vt = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=False)
    spread_m = singular[1] / np.sqrt(count)
    if spread_m < limits.min_spread_m:
        raise LevellingError(
            f"the keyframe trajectory is a line: spread {spread_m:.3f} m across its main "
            f"direction < {limits.min_spread_m} m; its plane's roll is unconstrained"
        )
    flatness = float(singular[2] / singular[1])
    if flatness > limits.max_flatness:
        raise LevellingError(
            f"the keyframe trajectory is not flat: off-plane over in-plane spread "
            f"{flatness:.3f} > {limits.max_flatness}"
        )
    up = _signed_normal(vt[2], world_from_cam, limits.max_up_disagreement_deg)
    return Levelling(
        "trajectory",
        levelling_transform(world_from_cam[0], up, 0.0),
        up,
        residual_m=float(singular[2] / np.sqrt(count)),
        quality=flatness,
        tilt_bound_deg=float(np.degrees(np.arctan(flatness))),
        requested="trajectory",
    )


def _signed_normal(
    normal: np.ndarray, world_from_cam: np.ndarray, max_disagreement_deg: float
) -> np.ndarray:
    """``normal`` turned towards the cameras' mean image-up, which it must roughly follow."""
    image_up = mean_image_up(world_from_cam)
    signed = normal if float(normal @ image_up) >= 0 else -normal
    disagreement = float(np.degrees(np.arccos(np.clip(signed @ image_up, -1.0, 1.0))))
    if disagreement > max_disagreement_deg:
        raise LevellingError(
            f"the trajectory plane's normal is {disagreement:.1f} deg from the cameras' mean "
            f"image-up (> {max_disagreement_deg}): the cameras did not move along a floor"
        )
    return signed / np.linalg.norm(signed)


def level_by_floor(
    world_from_cam: np.ndarray, points_world: np.ndarray, settings: FloorSettings | None = None
) -> Levelling:
    """Level by the dominant plane among the map's points below the cameras.

    Args:
        world_from_cam: (K, 4, 4) keyframe poses in the mapped frame.
        points_world: (N, 3) the keyframes' 3D points in that frame (NaN rows are ignored).

    Raises:
        LevellingError: If too few points lie below the cameras or on one plane there.
    """
    settings = settings or FloorSettings()
    image_up = mean_image_up(world_from_cam)
    candidates = _floor_candidates(world_from_cam, points_world, image_up, settings)
    normal, offset = _ransac_floor(candidates, image_up, settings)
    inliers = candidates[np.abs(candidates @ normal + offset) <= settings.inlier_m]
    if len(inliers) < settings.min_inliers:
        raise LevellingError(
            f"no floor: no plane below the cameras holds {settings.min_inliers} of its "
            f"{len(candidates)} points"
        )
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][2]
    # Towards the cameras: they are above the floor.
    if float((world_from_cam[:, :3, 3].mean(axis=0) - centre) @ normal) < 0:
        normal = -normal
    residual = float(np.sqrt(np.mean(((inliers - centre) @ normal) ** 2)))
    height = float((world_from_cam[0, :3, 3] - centre) @ normal)
    return Levelling(
        "floor",
        levelling_transform(world_from_cam[0], normal, height),
        normal,
        residual_m=residual,
        quality=len(inliers) / len(candidates),
        requested="floor",
    )


def _floor_candidates(
    world_from_cam: np.ndarray,
    points_world: np.ndarray,
    image_up: np.ndarray,
    settings: FloorSettings,
) -> np.ndarray:
    """(M, 3) finite points at least ``below_cameras_m`` below the lowest camera, subsampled."""
    points = np.asarray(points_world, np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    lowest = float((world_from_cam[:, :3, 3] @ image_up).min())
    points = points[points @ image_up < lowest - settings.below_cameras_m]
    if len(points) < settings.min_inliers:
        raise LevellingError(
            f"no floor: {len(points)} map points lie {settings.below_cameras_m} m below the "
            f"cameras (< {settings.min_inliers})"
        )
    if len(points) > settings.max_points:
        rng = np.random.default_rng(settings.seed)
        points = points[rng.choice(len(points), settings.max_points, replace=False)]
    return points


def _local_sample(
    points: np.ndarray, rng: np.random.Generator, radius_m: float
) -> np.ndarray | None:
    """(3, 3) a random point and two random neighbours within ``radius_m``, or None.

    Sampling the whole cloud would almost never draw three floor points: a room's ORB points
    lie mostly on its walls and furniture, the floor holding a few percent of them."""
    seed = points[rng.integers(len(points))]
    near = np.flatnonzero(np.sum((points - seed) ** 2, axis=1) <= radius_m**2)
    if len(near) < 3:
        return None
    return points[rng.choice(near, 3, replace=False)]


def _ransac_floor(
    points: np.ndarray, image_up: np.ndarray, settings: FloorSettings
) -> tuple[np.ndarray, float]:
    """(normal, offset) of the floor ``x . normal + offset = 0``, normal within
    ``max_tilt_deg`` of ``image_up`` and on its side.

    The floor is the lowest surface: a plane scores its inliers minus the points well below
    it (3 inlier distances), so neither a table top nor a plane slanting from the floor up to
    the foot of a wall wins over it by holding a few more points."""
    rng = np.random.default_rng(settings.seed)
    min_cosine = np.cos(np.radians(settings.max_tilt_deg))
    best_normal, best_offset, best_score = image_up, -float(points[0] @ image_up), -np.inf
    for _ in range(settings.iterations):
        sample = _local_sample(points, rng, settings.sample_radius_m)
        if sample is None:
            continue
        a, b, c = sample
        normal = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(normal))
        if norm < 1e-9 or abs(float(normal @ image_up)) < min_cosine * norm:
            continue
        normal = normal / norm if float(normal @ image_up) > 0 else -normal / norm
        offset = -float(normal @ a)
        distances = points @ normal + offset
        score = int((np.abs(distances) <= settings.inlier_m).sum()) - int(
            (distances < -3.0 * settings.inlier_m).sum()
        )
        if score > best_score:
            best_normal, best_offset, best_score = normal, offset, score
    return best_normal, best_offset


def levelling_transform(
    first_world_from_cam: np.ndarray, up: np.ndarray, height_m: float
) -> np.ndarray:
    """(4, 4) ``levelled_from_mapped``: z along ``up``, x the first camera's viewing direction
    on the floor, the first camera at (0, 0, ``height_m``).

    Args:
        first_world_from_cam: (4, 4) the first keyframe's pose in the mapped frame.
        up: (3,) unit up vector in the mapped frame.
    """
    z_axis = up / np.linalg.norm(up)
    heading = _horizontal(first_world_from_cam[:3, 2], z_axis)
    if heading is None:  # looking straight down or up: the top of the image points ahead
        heading = _horizontal(-first_world_from_cam[:3, 1], z_axis)
    if heading is None:  # cannot happen for a rotation: its z and -y are orthogonal
        raise ValueError("the first camera's z and -y axes are both parallel to up")
    y_axis = np.cross(z_axis, heading)
    rotation = np.stack([heading, y_axis, z_axis])  # rows: levelled axes in mapped coordinates
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = np.array([0.0, 0.0, height_m]) - rotation @ first_world_from_cam[:3, 3]
    return transform


def _horizontal(direction: np.ndarray, up: np.ndarray) -> np.ndarray | None:
    """``direction`` projected on the plane normal to ``up``, normalized; None if too short."""
    projected = direction - float(direction @ up) * up
    norm = float(np.linalg.norm(projected))
    return None if norm < _MIN_HEADING_NORM else projected / norm


def keep_frame(requested: str = "none", notes: tuple[str, ...] = ()) -> Levelling:
    """The identity: the first keyframe's optical frame is kept."""
    return Levelling(
        "none", np.eye(4), np.array([0.0, -1.0, 0.0]), requested=requested, notes=notes
    )


def find_levelling(
    method: str,
    world_from_cam: np.ndarray,
    points_world: np.ndarray | None = None,
    trajectory: TrajectoryThresholds | None = None,
    floor: FloorSettings | None = None,
) -> Levelling:
    """The levelling of a map by ``method`` (one of ``LEVEL_METHODS``).

    ``auto`` tries ``trajectory``, then ``floor`` (when points are given), then keeps the
    frame, logging a warning and recording each refusal in ``notes``.

    Args:
        world_from_cam: (K, 4, 4) keyframe poses in the mapped frame.
        points_world: (N, 3) their 3D points, for ``floor``.

    Raises:
        ConfigError: If ``method`` is unknown.
        LevellingError: If the explicitly requested method cannot level this map.
    """
    if method not in LEVEL_METHODS:
        raise ConfigError(f"--level {method!r} is unknown; known: {', '.join(LEVEL_METHODS)}")
    points = np.zeros((0, 3)) if points_world is None else points_world
    methods = {
        "trajectory": lambda: level_by_trajectory(world_from_cam, trajectory),
        "floor": lambda: level_by_floor(world_from_cam, points, floor),
    }
    if method == "none":
        return keep_frame()
    if method in methods:
        return methods[method]()
    notes: list[str] = []
    for name, level in methods.items():
        try:
            return replace(level(), requested="auto", notes=tuple(notes))
        except LevellingError as error:
            notes.append(f"{name}: {error}")
            logger.warning("levelling by %s refused: %s", name, error)
    logger.warning("the map keeps the first keyframe's frame (not levelled)")
    return keep_frame("auto", tuple(notes))


def map_points_world(result: MapResult) -> np.ndarray:
    """(N, 3) every keyframe's finite 3D points in the mapped frame."""
    chunks = [
        transform_points(k.world_from_cam, k.observation.points_cam.astype(np.float64))
        for k in result.keyframes
    ]
    points = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    return points[np.isfinite(points).all(axis=1)]


def level_map(result: MapResult, levelled_from_mapped: np.ndarray) -> MapResult:
    """The mapping result moved into the levelled frame: optimized and odometry poses (and
    with them the landmarks' 3D points, which ``landmarks_of`` places by the pose).

    Only a new map is levelled: a result mapped into an existing map is already in its frame.

    Raises:
        ConfigError: If ``result`` was mapped against a prior map.
    """
    if result.prior is not None:
        raise ConfigError("a map added to an existing database is in its frame: not levelled")
    keyframes = [
        replace(k, world_from_cam=levelled_from_mapped @ k.world_from_cam) for k in result.keyframes
    ]
    odometry = np.einsum("ij,njk->nik", levelled_from_mapped, result.odometry_world_from_cam)
    return replace(result, keyframes=keyframes, odometry_world_from_cam=odometry)
