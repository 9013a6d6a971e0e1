"""From the ranked candidates of a frame to its pose: the 6-DoF PnP pose refined by guided
matching, that pose refined with the query's own depth (RGB-D queries), or the best
landmark's own pose (the paper's output).

The RGB-D pose (``rgbd``): the PnP pose (Levenberg-Marquardt on the RANSAC inliers, one round
of guided matching against the top candidates' points) seeds guided matching once more; each
matched query keypoint with a depth adds a depth residual to its reprojection residual, and
both are refined jointly (``rgbd_pose.refine_rgbd``, each residual over its noise, Huber
weights); a second round of guided matching with the refined pose and a second refinement
follow. A colour-only query (no depth at its keypoints) gets the PnP pose.

Two temporal terms tie consecutive frames of a sequence together (off for a frame localized
on its own, ``use_motion=False``, and when the previous frame is older than
``temporal_max_gap_s``):

- the previous frame's keypoints with depth, placed in the world with its pose, are matched
  to the query on their own and join the refinement with a small weight
  (``previous_frame_weight``, on by default): all of them carry the previous pose's error,
  so together they count for little against the map, but they make the motion from one frame
  to the next that of the images, not of two independent map fits;
- a constant-velocity prediction from the last two poses as a Gaussian prior
  (``motion_sigma_m``, off by default), left out when the measurement disagrees with it.

Each 6-DoF pose comes with its covariance (``EstimatedPose.world_covariance``), from the
normal equations of its last solve (``rgbd_pose.pose_covariance``), in ROS's
PoseWithCovariance convention: ``(x, y, z, rx, ry, rz)``, the camera centre in the world
frame (metres) and a rotation vector applied on the left in the world frame (radians),
``R_true = Exp(d_theta) R``. It holds what the solve knew: the map's points as exact, the
previous frame's points (small weight) and the motion prior (when it was applied) as
information of this frame, so a consumer that fuses consecutive poses counts those twice.
A landmark pose (the best keyframe's own pose) has no information: its covariance is None.
The map's own error, which no frame's solve sees, is added as a floor (``covariance_floor``,
``PoseSettings.rgbd_floor_m`` ..., chosen by ``bench.bench_covariance``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import fractional_matrix_power

from cloudvslam.config import PoseSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import (
    invert_pose,
    nearest_rotation,
    rotation_angle_deg,
    transform_points,
)
from cloudvslam.matching import (
    GuidedMatcher,
    refine_pose,
    reprojection_inliers,
    stack_landmark_points,
)
from cloudvslam.rgbd_pose import PosePrior, back_project, pose_covariance, refine_rgbd
from cloudvslam.types import Candidate, Landmark, PoseSource, QueryFeatures

# A round of guided matching that finds fewer correspondences than this share of the
# previous round's has lost track (a wrong refinement): its refinement is not taken.
_MIN_ROUND_SHARE = 0.8
_RGBD_ITERATIONS = 10
# Gauss-Newton with Huber weights converges linearly here (each step about a third of the
# last); stopping below 1e-5 rad and 1e-5 m leaves well under 0.1 mm and 0.01 degrees.
_RGBD_TOLERANCE = 1e-5
# The PnP pose is plain least squares (Levenberg-Marquardt on the inliers): no Huber
# weights in its covariance.
_NO_HUBER = 1e9


@dataclass(frozen=True)
class EstimatedPose:
    """A frame's pose and what it is known to.

    Attributes:
        world_from_cam: (4, 4) float64 colour camera pose.
        source: How it was made.
        world_covariance: (6, 6) float64 symmetric positive definite covariance in ROS's
            PoseWithCovariance convention (see the module docstring), or None (a landmark
            pose, or singular information).
    """

    world_from_cam: np.ndarray
    source: PoseSource
    world_covariance: np.ndarray | None = None


def covariance_floor(settings: PoseSettings, source: PoseSource) -> np.ndarray:
    """(6, 6) the map's error a ``source`` pose's own information cannot see
    (``PoseSettings.rgbd_floor_m`` ...), added to its covariance."""
    metres, degrees = (
        (settings.rgbd_floor_m, settings.rgbd_floor_deg)
        if source is PoseSource.RGBD
        else (settings.pnp_floor_m, settings.pnp_floor_deg)
    )
    return np.diag([metres**2] * 3 + [np.radians(degrees) ** 2] * 3)


@dataclass(frozen=True)
class _LastSolve:
    """The correspondences (and prior) of a pose's last refinement, for its covariance."""

    points_world: np.ndarray
    rows: np.ndarray
    weights: np.ndarray
    prior: PosePrior | None = None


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


def predict_constant_velocity(before: _Tracked, last: _Tracked, timestamp_ns: int) -> np.ndarray:
    """``world_from_cam`` at ``timestamp_ns`` if the motion from ``before`` to ``last`` goes
    on at the same speed: the motion's screw (its SE(3) logarithm) scaled by the time ratio,
    ``last @ motion ** (dt / dt_before)``."""
    motion = invert_pose(before.world_from_cam) @ last.world_from_cam
    scale = (timestamp_ns - last.timestamp_ns) / (last.timestamp_ns - before.timestamp_ns)
    step = np.real(fractional_matrix_power(motion, scale))
    step[3] = [0.0, 0.0, 0.0, 1.0]
    step[:3, :3] = nearest_rotation(step[:3, :3])
    return last.world_from_cam @ step


def resolve_pose_mode(mode: str, landmark_map: LandmarkMap) -> PoseSource:
    """The pose a localizer makes: ``auto`` is ``rgbd`` where the landmarks have 3D points
    (each RGB-only query then gets ``pnp``), else the landmark pose.

    Raises:
        ConfigError: If PnP or RGB-D is asked for but no landmark has 3D points.
    """
    has_points = bool(np.any(landmark_map.has_points))
    if mode == "auto":
        return PoseSource.RGBD if has_points else PoseSource.LANDMARK
    if mode in ("pnp", "rgbd") and not has_points:
        raise ConfigError(
            f"--pose {mode} needs landmarks with 3D points; this database has no depth"
        )
    return PoseSource(mode)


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
        # The helpers' stacked points of the last frame: consecutive frames often have the
        # same best landmarks (the map does not change under an estimator).
        self._stacked: tuple[tuple[int, ...], np.ndarray, np.ndarray] | None = None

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
        self,
        query: QueryFeatures,
        ranked: Sequence[Candidate],
        use_motion: bool = True,
        with_covariance: bool = True,
    ) -> EstimatedPose:
        """The pose of the query, with its covariance, from its accepted candidates (best
        first).

        Args:
            use_motion: Let the motion of the last localized frames inform the pose (the
                RGB-D pose's motion prior); False treats the frame on its own.
            with_covariance: Compute the covariance (about 1.5 ms a frame); False leaves it
                None (the same pose).
        """
        estimated = self._estimate(query, ranked, use_motion, with_covariance)
        if estimated.source is PoseSource.RGBD:
            self._remember(query, estimated.world_from_cam)
        if estimated.world_covariance is None:
            return estimated
        floor = covariance_floor(self.settings, estimated.source)
        return replace(estimated, world_covariance=estimated.world_covariance + floor)

    def _estimate(
        self,
        query: QueryFeatures,
        ranked: Sequence[Candidate],
        use_motion: bool,
        with_covariance: bool,
    ) -> EstimatedPose:
        best = ranked[0]
        landmark = self.map.landmark(best.landmark_id)
        if (
            self.mode is PoseSource.LANDMARK
            or best.cam_from_world is None
            or landmark.points_world is None
        ):
            return EstimatedPose(landmark.world_from_cam.copy(), PoseSource.LANDMARK)
        helpers = [
            helper
            for helper in (
                self.map.landmark(candidate.landmark_id)
                for candidate in ranked[: self.settings.refine_landmarks]
            )
            if helper.points_world is not None
        ]
        # One guided matcher over the helpers' points serves every refinement of the frame.
        matcher = GuidedMatcher(query.features, query.camera, *self._stacked_points(helpers))
        seed_points = landmark.points_world[best.landmark_indices].astype(np.float64)
        estimate = refine_pose(
            query.features,
            query.camera,
            best.cam_from_world,
            seed_points,
            query.features.keypoints_uv[best.query_indices].astype(np.float64),
            helpers,
            self.reprojection_px,
            self.settings.guided_radius_px,
            self.settings.guided_max_distance,
            self.settings.refine_iterations,
            matcher,
        )
        if self.mode is not PoseSource.RGBD or query.keypoint_depth_m is None:
            covariance = (
                self._pnp_covariance(query, estimate.world_from_cam, best, seed_points, matcher)
                if with_covariance
                else None
            )
            return EstimatedPose(estimate.world_from_cam, PoseSource.PNP, covariance)
        prediction = self._prediction(query.timestamp_ns) if use_motion else None
        previous = self._previous_frame(query.timestamp_ns) if use_motion else None
        cam_from_world, last_solve = self._refine_with_depth(
            query,
            invert_pose(estimate.world_from_cam),
            best,
            landmark,
            matcher,
            prediction,
            previous,
        )
        covariance = (
            self._rgbd_covariance(query, cam_from_world, last_solve) if with_covariance else None
        )
        return EstimatedPose(invert_pose(cam_from_world), PoseSource.RGBD, covariance)

    def _pnp_covariance(
        self,
        query: QueryFeatures,
        world_from_cam: np.ndarray,
        best: Candidate,
        seed_points: np.ndarray,
        matcher: GuidedMatcher,
    ) -> np.ndarray | None:
        """The PnP pose's covariance, on the correspondences its last solve used as far as
        they can be found again: guided matches at the final pose that reproject within the
        inlier threshold, else (fewer of those) the RANSAC inliers of the best candidate."""
        cam_from_world = invert_pose(world_from_cam)
        camera, keypoints_uv = query.camera, query.features.keypoints_uv
        point_rows, rows = matcher.match(
            cam_from_world, self.settings.guided_radius_px, self.settings.guided_max_distance
        )
        points = matcher.points[point_rows]
        inliers = reprojection_inliers(
            points,
            keypoints_uv[rows].astype(np.float64),
            cam_from_world,
            camera,
            self.reprojection_px,
        )
        points, rows = points[inliers], rows[inliers]
        if len(rows) < len(best.query_indices):
            points, rows = seed_points, best.query_indices
        return pose_covariance(
            cam_from_world,
            points,
            keypoints_uv[rows].astype(np.float64),
            np.full(len(rows), np.nan),
            camera,
            pixel_sigma=self.settings.pixel_sigma,
            depth_weight=0.0,
            huber=_NO_HUBER,
        )

    def _rgbd_covariance(
        self, query: QueryFeatures, cam_from_world: np.ndarray, last_solve: _LastSolve
    ) -> np.ndarray | None:
        """The RGB-D pose's covariance from the system of its last refinement."""
        assert query.keypoint_depth_m is not None
        settings = self.settings
        return pose_covariance(
            cam_from_world,
            last_solve.points_world,
            query.features.keypoints_uv[last_solve.rows].astype(np.float64),
            query.keypoint_depth_m[last_solve.rows],
            query.camera,
            pixel_sigma=settings.pixel_sigma,
            depth_weight=settings.depth_weight,
            huber=settings.huber,
            prior=last_solve.prior,
            weights=last_solve.weights,
        )

    def _stacked_points(self, helpers: Sequence[Landmark]) -> tuple[np.ndarray, np.ndarray]:
        """``stack_landmark_points`` of the helpers (points and descriptor words), kept for
        the next frame with the same helpers."""
        key = tuple(helper.id for helper in helpers)
        if self._stacked is None or self._stacked[0] != key:
            points, words, _ = stack_landmark_points(helpers)
            self._stacked = (key, points, words)
        return self._stacked[1], self._stacked[2]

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
    ) -> tuple[np.ndarray, _LastSolve]:
        """Rounds of guided matching against the helpers' points, each followed by the joint
        reprojection and depth refinement; then, with a motion ``prediction``
        (``world_from_cam``) that the result agrees with, a last refinement with it as a
        prior. With the ``previous`` frame, its points are matched too (on their own, so that
        they do not take query keypoints from the map) and join each refinement with the
        weight ``previous_frame_weight``. Returns the pose and its last solve's inputs."""
        assert query.keypoint_depth_m is not None and landmark.points_world is not None
        settings = self.settings
        radius, max_distance = settings.guided_radius_px, settings.guided_max_distance
        previous_matcher = (
            None if previous is None else matcher.with_points(previous.points_world, previous.words)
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
            last_round = _LastSolve(matched, rows, row_weights)
        assert last_round is not None  # rgbd_rounds >= 1, and round 0 always refines
        if prediction is None or settings.motion_sigma_m is None:
            return cam_from_world, last_round
        # The prior is quadratic: a prediction the measurement disagrees with (a bad previous
        # pose, a sudden jolt) is left out rather than pulled towards.
        world_from_cam = invert_pose(cam_from_world)
        moved = float(np.linalg.norm(world_from_cam[:3, 3] - prediction[:3, 3]))
        turned = rotation_angle_deg((invert_pose(prediction) @ world_from_cam)[:3, :3])
        if moved > settings.motion_gate_m or turned > settings.motion_gate_deg:
            return cam_from_world, last_round
        prior = PosePrior(
            invert_pose(prediction), settings.motion_sigma_m, np.radians(settings.motion_sigma_deg)
        )
        last_solve = _LastSolve(last_round.points_world, last_round.rows, last_round.weights, prior)
        refined = self._refine(
            query,
            cam_from_world,
            last_round.points_world,
            last_round.rows,
            last_round.weights,
            prior,
        )
        return refined, last_solve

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
