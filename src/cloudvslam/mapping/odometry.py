"""Visual odometry: every frame tracked against the current keyframe's 3D points.

Each frame's ORB keypoints are matched to the reference keyframe and placed by RANSAC PnP
(``relative.estimate_relative_pose``). A frame becomes a keyframe at the database's rate,
when the camera moved or turned far enough since the reference, or when tracking gets weak.
A new keyframe is tied to its reference (an odometry edge) and to a few earlier keyframes
(local edges). A frame whose colour or depth image repeats the previous frame's (a recorder
filling a dropped frame with a copy) is tracked but never made a keyframe: its image is of an
earlier instant than its stamp. When a frame cannot be tracked, the last tracked frame is
promoted to a keyframe and tried as the reference; if that fails too, the frame is relocalized
against every keyframe so far (and an existing map's); a frame that still fails is reported
lost, and after many lost frames a new keyframe starts from the last pose with a weak edge.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from cloudvslam.features import FeatureExtractor, points_from_depth
from cloudvslam.geometry import rotation_angle_deg
from cloudvslam.kernels import HammingKernel
from cloudvslam.mapping.depth_alignment import SurfaceCache, subsample_depth
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe, edge_from_pose
from cloudvslam.mapping.loops import KeyframeIndex
from cloudvslam.mapping.relative import (
    Observation,
    RelativePose,
    estimate_relative_pose,
    match_descriptors,
    refine_by_depth,
)
from cloudvslam.mapping.settings import MappingSettings
from cloudvslam.types import Frame

logger = logging.getLogger(__name__)

# A keyframe is due this close to its period, as in building.build.select_keyframes, so that
# 30 Hz data gives every 15th frame at 2 Hz despite timestamps rounded to the nanosecond.
PERIOD_TOLERANCE_NS = 1_000_000
# The weak edge across a tracking gap: the camera is assumed to be near its last pose.
GAP_SIGMA_M = 1.0
GAP_SIGMA_RAD = np.pi / 2


class TrackStatus(StrEnum):
    """What happened to one frame."""

    TRACKED = "tracked"
    KEYFRAME = "keyframe"
    RELOCALIZED = "relocalized"
    LOST = "lost"
    NOT_RELOCALIZED = "not_relocalized"  # multi-session: the run is not yet in the map
    NO_FEATURES = "no_features"


@dataclass
class TrackingStats:
    """Counts over a run, for the summary."""

    frames: int = 0
    tracked: int = 0
    keyframes: int = 0
    failures: int = 0
    recovered_by_promotion: int = 0
    relocalized: int = 0
    lost: int = 0
    gaps: int = 0
    not_relocalized: int = 0
    repeated_images: int = 0
    lost_frames: list[int] = field(default_factory=list)


@dataclass
class _Tracked:
    """The last frame tracked but not made a keyframe: the candidate for promotion."""

    observation: Observation
    reference_pose: RelativePose
    world_from_cam: np.ndarray


class Tracker:
    """Frame-to-keyframe tracking that grows a list of keyframes and edges.

    Args:
        settings: Mapping settings.
        extractor: ORB with the database's settings.
        kernel: Hamming kernel.
        rate_hz: Keyframe rate (the database's).
        min_depth_m, max_depth_m: Valid depth of the keyframes' 3D points (the database's).
        index: Ranks keyframes for relocalization; it may already hold an existing map's.
        prior: Keyframes of an existing map (session 0, fixed), relocalized against first.
    """

    def __init__(
        self,
        settings: MappingSettings,
        extractor: FeatureExtractor,
        kernel: HammingKernel,
        rate_hz: float,
        min_depth_m: float,
        max_depth_m: float,
        index: KeyframeIndex,
        prior: list[Keyframe] | None = None,
    ) -> None:
        self.settings = settings
        self.extractor = extractor
        self.kernel = kernel
        self.period_ns = round(1e9 / rate_hz)
        self.min_depth_m, self.max_depth_m = min_depth_m, max_depth_m
        self.index = index
        self.keyframes: list[Keyframe] = list(prior or [])
        self.edges: list[Edge] = []
        self.stats = TrackingStats()
        self._reference: Keyframe | None = None
        self._last_tracked: _Tracked | None = None
        self._lost_in_a_row = 0
        self._previous_frame: Frame | None = None
        # The keyframes' depth surfaces, for their edges here and then the loops'.
        self.surfaces = SurfaceCache(settings.depth.cached_surfaces)

    @property
    def session_keyframes(self) -> list[Keyframe]:
        return [keyframe for keyframe in self.keyframes if keyframe.session == 1]

    def observe(self, frame: Frame) -> Observation:
        """Features of a frame and their camera-frame points (its ground truth is never read)."""
        features = self.extractor.extract(frame.color_bgr, source=frame.source, camera=frame.camera)
        depth = None
        if frame.depth_m is None:
            points = np.full((len(features), 3), np.nan, np.float32)
        else:
            points = points_from_depth(
                features.keypoints_uv,
                frame.depth_m,
                frame.camera,
                np.eye(4),
                self.min_depth_m,
                self.max_depth_m,
            )
            if self.settings.depth.enabled:
                depth = subsample_depth(frame.depth_m, frame.camera, self.settings.depth.step)
        return Observation(frame.index, frame.timestamp_ns, frame.camera, features, points, depth)

    def track(self, frame: Frame) -> TrackStatus:
        """Track one frame; it may become a keyframe, be relocalized, or be lost."""
        self.stats.frames += 1
        repeated = self._repeats_previous(frame)
        observation = self.observe(frame)
        if len(observation.features) == 0:
            self.stats.lost += 1
            self.stats.lost_frames.append(frame.index)
            return TrackStatus.NO_FEATURES
        if self._reference is None:
            return self._start(observation)
        pose = self._track_against(self._reference, observation)
        if pose is None and self._last_tracked is not None:
            self.stats.failures += 1
            promoted = self._promote(self._last_tracked)
            pose = self._track_against(promoted, observation)
            if pose is not None:
                self.stats.recovered_by_promotion += 1
        elif pose is None:
            self.stats.failures += 1
        if pose is None:
            return self._recover(observation)
        self._lost_in_a_row = 0
        self.stats.tracked += 1
        reference = self._reference
        world_from_cam = reference.world_from_cam @ pose.reference_from_query
        if repeated and not self.settings.tracking.keyframes_from_repeated_images:
            return TrackStatus.TRACKED  # neither a keyframe nor the candidate for promotion
        if self._keyframe_due(reference, observation, pose):
            self._add_keyframe(observation, world_from_cam, reference, pose)
            return TrackStatus.KEYFRAME
        self._last_tracked = _Tracked(observation, pose, world_from_cam)
        return TrackStatus.TRACKED

    # Decisions.

    def _repeats_previous(self, frame: Frame) -> bool:
        """Whether the frame's colour or depth image is an exact copy of the previous frame's
        (the frame before it in this run); counted in the statistics."""
        previous, self._previous_frame = self._previous_frame, frame
        if previous is None:
            return False
        repeated = np.array_equal(frame.color_bgr, previous.color_bgr) or (
            frame.depth_m is not None
            and previous.depth_m is not None
            and np.array_equal(frame.depth_m, previous.depth_m, equal_nan=True)
        )
        self.stats.repeated_images += int(repeated)
        return repeated

    def _keyframe_due(
        self, reference: Keyframe, observation: Observation, pose: RelativePose
    ) -> bool:
        tracking = self.settings.tracking
        last = self.session_keyframes[-1]
        if observation.timestamp_ns - last.timestamp_ns >= self.period_ns - PERIOD_TOLERANCE_NS:
            return True
        moved = float(np.linalg.norm(pose.reference_from_query[:3, 3]))
        turned = rotation_angle_deg(pose.reference_from_query[:3, :3])
        if moved >= tracking.keyframe_distance_m or turned >= tracking.keyframe_angle_deg:
            return True
        return pose.inliers < tracking.weak_inliers and observation.valid_points >= 6

    def _accepted(self, pose: RelativePose | None) -> bool:
        tracking = self.settings.tracking
        return (
            pose is not None
            and pose.inliers >= tracking.min_inliers
            and pose.cells >= tracking.min_inlier_cells
        )

    # Steps.

    def _start(self, observation: Observation) -> TrackStatus:
        """The first keyframe of the run: at the origin, or relocalized in an existing map."""
        prior = [keyframe for keyframe in self.keyframes if keyframe.session == 0]
        if not prior:
            self._add_keyframe(observation, np.eye(4), None, None)
            return TrackStatus.KEYFRAME
        found = self._relocalize(observation, prior)
        if found is None:
            self.stats.not_relocalized += 1
            return TrackStatus.NOT_RELOCALIZED
        keyframe, pose = found
        self.stats.relocalized += 1
        world_from_cam = keyframe.world_from_cam @ pose.reference_from_query
        self._add_keyframe(observation, world_from_cam, keyframe, pose, EdgeKind.RELOCALIZATION)
        return TrackStatus.RELOCALIZED

    def _track_against(self, reference: Keyframe, observation: Observation) -> RelativePose | None:
        matches = match_descriptors(
            self.kernel,
            observation.features,
            [reference.observation.features],
            self.settings.relative,
        )[0]
        pose = estimate_relative_pose(
            reference.observation,
            observation.features,
            observation.camera,
            matches,
            self.settings.relative,
        )
        return pose if self._accepted(pose) else None

    def _promote(self, tracked: _Tracked) -> Keyframe:
        assert self._reference is not None
        self._last_tracked = None
        return self._add_keyframe(
            tracked.observation, tracked.world_from_cam, self._reference, tracked.reference_pose
        )

    def _recover(self, observation: Observation) -> TrackStatus:
        found = self._relocalize(observation, self.keyframes)
        if found is not None:
            keyframe, pose = found
            self.stats.relocalized += 1
            self._lost_in_a_row = 0
            world_from_cam = keyframe.world_from_cam @ pose.reference_from_query
            self._add_keyframe(observation, world_from_cam, keyframe, pose, EdgeKind.RELOCALIZATION)
            logger.info(
                "frame %d relocalized against keyframe %d", observation.frame_index, keyframe.id
            )
            return TrackStatus.RELOCALIZED
        self.stats.lost += 1
        self.stats.lost_frames.append(observation.frame_index)
        self._lost_in_a_row += 1
        logger.warning("frame %d: tracking lost", observation.frame_index)
        if (
            self._lost_in_a_row >= self.settings.tracking.max_lost_frames
            and observation.valid_points >= 6
        ):
            # Start again from the last pose; loop closure can correct the weak link later.
            previous = self._reference
            assert previous is not None
            self.stats.gaps += 1
            self._lost_in_a_row = 0
            information = np.diag([1 / GAP_SIGMA_RAD**2] * 3 + [1 / GAP_SIGMA_M**2] * 3)
            keyframe = self._add_keyframe(observation, previous.world_from_cam.copy(), None, None)
            self.edges.append(Edge(EdgeKind.GAP, previous.id, keyframe.id, np.eye(4), information))
        return TrackStatus.LOST

    def _relocalize(
        self, observation: Observation, candidates: list[Keyframe]
    ) -> tuple[Keyframe, RelativePose] | None:
        """The best verified pose against the most similar keyframes, or None."""
        probe = Keyframe(-1, observation, np.eye(4))
        best: tuple[Keyframe, RelativePose] | None = None
        for keyframe in self.index.rank(
            probe, candidates, self.settings.tracking.relocalization_candidates
        ):
            pose = self._track_against(keyframe, observation)
            if pose is not None and (best is None or pose.inliers > best[1].inliers):
                best = (keyframe, pose)
        return best

    def _add_keyframe(
        self,
        observation: Observation,
        world_from_cam: np.ndarray,
        reference: Keyframe | None,
        pose: RelativePose | None,
        kind: EdgeKind = EdgeKind.ODOMETRY,
    ) -> Keyframe:
        keyframe = Keyframe(len(self.keyframes), observation, world_from_cam)
        if reference is not None and pose is not None:
            # The keyframe is placed by its edge: the PnP pose, refined on depth if it can be.
            pose = refine_by_depth(
                reference.observation, observation, pose, self.settings.depth, self.surfaces
            )
            keyframe.world_from_cam = reference.world_from_cam @ pose.reference_from_query
            self.edges.append(
                edge_from_pose(kind, reference.id, keyframe.id, pose, self.settings.pose_graph)
            )
        self._add_local_edges(keyframe, reference)
        self.keyframes.append(keyframe)
        self.index.add(keyframe)
        self.stats.keyframes += 1
        self._reference = keyframe
        self._last_tracked = None
        return keyframe

    def _add_local_edges(self, keyframe: Keyframe, reference: Keyframe | None) -> None:
        """Edges from the few keyframes before the new one (besides its reference)."""
        window = self.settings.tracking.local_window
        earlier = (
            [
                k
                for k in self.session_keyframes[-(window + 1) :]
                if reference is None or k.id != reference.id
            ][-window:]
            if window
            else []
        )
        if not earlier:
            return
        matches = match_descriptors(
            self.kernel,
            keyframe.observation.features,
            [k.observation.features for k in earlier],
            self.settings.relative,
        )
        for older, older_matches in zip(earlier, matches, strict=True):
            pose = estimate_relative_pose(
                older.observation,
                keyframe.observation.features,
                keyframe.observation.camera,
                older_matches,
                self.settings.relative,
            )
            if self._accepted(pose):
                assert pose is not None
                pose = refine_by_depth(
                    older.observation,
                    keyframe.observation,
                    pose,
                    self.settings.depth,
                    self.surfaces,
                )
                self.edges.append(
                    edge_from_pose(
                        EdgeKind.LOCAL, older.id, keyframe.id, pose, self.settings.pose_graph
                    )
                )
