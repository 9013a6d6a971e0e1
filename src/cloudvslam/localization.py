"""Phase 2 of the paper: one frame in, one pose out.

For each frame: extract ORB, run the paper's search around the previous location
(``search.frame_search``), reject ambiguous places, and turn the best candidates into a pose
(``pose``). The last good location is the next frame's prior. A frame the search cannot place
is tracked against the local map around its last pose (``tracking``), when that is recent.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cloudvslam.config import (
    LocalizationConfig,
    PoseSettings,
    RetrievalSettings,
    SearchSettings,
)
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import FrameError
from cloudvslam.geometry import is_rigid
from cloudvslam.pose import PoseEstimator, resolve_pose_mode
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.rgbd_pose import keypoint_depths
from cloudvslam.search.frame_search import FrameSearch, RoundRunner, SearchOutcome
from cloudvslam.search.plane import GroundPlane
from cloudvslam.search.planner import SearchPlanner
from cloudvslam.search.ranking import AmbiguityTest
from cloudvslam.search.shortlist import Shortlist
from cloudvslam.tracking import LocalMapTracker
from cloudvslam.types import (
    Camera,
    Candidate,
    Features,
    Frame,
    LocalizationResult,
    PoseSource,
    QueryFeatures,
    Stage,
    Status,
)


@dataclass(frozen=True)
class PreparedQuery:
    """A frame's query features, ready for the search, and what extracting them took."""

    query: QueryFeatures
    features_ms: float


class FeatureExtraction(Protocol):
    """What extracts a frame's features: ``FeatureExtractor``, or one that ships the image to a
    cluster and gets the features back."""

    def extract(
        self, image: np.ndarray, source: str = "image", camera: Camera | None = None
    ) -> Features:
        """Features of the image, keypoints undistorted with ``camera``'s distortion."""
        ...


class Localizer:
    """Localizes frames one after another, keeping the last good location as the prior.

    Args:
        landmark_map: The map (the master needs poses, and points for pose refinement).
        rounds: Where the search rounds run (a backend).
        extractor: ORB with the database's settings (or one that ships images to a cluster).
        search: The paper's search: radius, growth, failures, inliers, ambiguity.
        retrieval: Retrieval in front of large rounds.
        pose: How the pose is made from the candidates.
        min_matches: Fewer query features than this cannot be localized.
        reprojection_px: Inlier threshold of the pose refinement.
        retriever: Bag-of-words retrieval over the map (None: rounds are never shortlisted).
        tracker: Tracks a frame the search could not place against the local map around its
            last pose (None: such a frame is lost).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        rounds: RoundRunner,
        extractor: FeatureExtraction,
        search: SearchSettings,
        retrieval: RetrievalSettings,
        pose: PoseSettings,
        min_matches: int,
        reprojection_px: float,
        retriever: Retriever | None = None,
        tracker: LocalMapTracker | None = None,
    ) -> None:
        self.map = landmark_map
        self.tracker = tracker
        self.extractor = extractor
        self.min_matches = min_matches
        plane = GroundPlane.from_positions(landmark_map.positions_xyz, search.plane)
        planner = SearchPlanner(landmark_map.ids, landmark_map.positions_xyz, plane, search.grid)
        shortlist = Shortlist(retriever, retrieval, search.full_parts)
        self.search = FrameSearch(planner, shortlist, rounds, search)
        self.ambiguity = AmbiguityTest(
            search.ambiguity_ratio, search.ambiguity_distance_m, search.ambiguity_angle_deg
        )
        self.pose = PoseEstimator(
            landmark_map, resolve_pose_mode(pose.mode, landmark_map), pose, reprojection_px
        )
        self.prior_xyz: np.ndarray | None = None
        # The last frame placed: (timestamp_ns, world_from_cam), where tracking starts from.
        self.last_pose: tuple[int, np.ndarray] | None = None
        # Whether a pose's covariance is wanted (about 1.5 ms a frame): always offline; a ROS
        # node asks for it only while its covariance topic has a subscriber.
        self.covariance_wanted: Callable[[], bool] = lambda: True

    @classmethod
    def from_config(
        cls,
        landmark_map: LandmarkMap,
        rounds: RoundRunner,
        extractor: FeatureExtraction,
        config: LocalizationConfig,
        retriever: Retriever | None = None,
    ) -> Localizer:
        """A localizer with the settings of a ``LocalizationConfig``."""
        return cls(
            landmark_map,
            rounds,
            extractor,
            config.search,
            config.retrieval,
            config.pose,
            config.verify.min_matches,
            config.verify.reprojection_px,
            retriever,
            LocalMapTracker(landmark_map, config.tracking, config.verify, config.match.max_distance)
            if config.tracking.enabled
            else None,
        )

    @property
    def pose_mode(self) -> PoseSource:
        return self.pose.mode

    @property
    def needs_depth(self) -> bool:
        """Whether frames should come with their depth (the RGB-D pose uses it)."""
        return self.pose.needs_depth

    def localize(
        self, frame: Frame, deadline_s: float | None = None, use_prior: bool = True
    ) -> LocalizationResult:
        """Localize one frame; never raises for a bad frame (the result says what went wrong)."""
        return self.localize_prepared(self.prepare(frame), deadline_s, use_prior)

    def prepare(self, frame: Frame) -> PreparedQuery | LocalizationResult:
        """The frame's features (and their depth, for the RGB-D pose): the part of a frame
        that does not depend on the frames before it, so it may run ahead of them. A frame
        whose image cannot be used gives its error result."""
        started = time.perf_counter()
        try:
            features = self.extractor.extract(
                frame.color_bgr, source=frame.source or f"frame {frame.index}", camera=frame.camera
            )
        except FrameError as error:
            return LocalizationResult(
                frame.index, frame.timestamp_ns, Status.ERROR, message=str(error)
            )
        depth = None
        if self.pose.needs_depth and frame.depth_m is not None:
            depth = keypoint_depths(features.keypoints_uv, frame.depth_m, frame.camera)
        query = QueryFeatures(frame.index, frame.timestamp_ns, frame.camera, features, depth)
        return PreparedQuery(query, (time.perf_counter() - started) * 1e3)

    def localize_prepared(
        self,
        prepared: PreparedQuery | LocalizationResult,
        deadline_s: float | None = None,
        use_prior: bool = True,
    ) -> LocalizationResult:
        """Search and pose a prepared frame (``prepare``), in frame order: each frame's pose is
        the next one's prior. ``deadline_s`` counts the feature time already spent."""
        if isinstance(prepared, LocalizationResult):
            return prepared
        features_ms = prepared.features_ms
        remaining = None if deadline_s is None else deadline_s - features_ms / 1e3
        started = time.perf_counter()
        result = self.localize_features(prepared.query, remaining, use_prior)
        result.timings_ms["features"] = features_ms
        result.timings_ms["total"] = features_ms + (time.perf_counter() - started) * 1e3
        return result

    def localize_features(
        self, query: QueryFeatures, deadline_s: float | None = None, use_prior: bool = True
    ) -> LocalizationResult:
        """Localize from features extracted elsewhere (e.g. on the robot)."""
        started = time.perf_counter()
        result = LocalizationResult(
            query.frame_index, query.timestamp_ns, Status.LOST, num_features=len(query.features)
        )
        result.timings_ms = {"planning": 0.0, "retrieval": 0.0, "search": 0.0, "pose": 0.0}
        if len(query.features) < self.min_matches:
            result.status = Status.NO_FEATURES
            result.message = f"{len(query.features)} features, fewer than {self.min_matches}"
            return result
        deadline = None if deadline_s is None else started + deadline_s
        outcome = self.search.run(query, self.prior_xyz if use_prior else None, deadline)
        _record_search(result, outcome)
        ranked = outcome.ranked
        if outcome.best is None:
            ranked = self._track(query, outcome, deadline, result) if use_prior else []
            if not ranked:
                result.message = _why_lost(outcome, self.search.settings.min_inliers)
                return result
            _record_tracking(result, ranked)
        else:
            rival = self.ambiguity.rival(ranked, self.pose.candidate_pose)
            if rival is not None:
                best = outcome.best
                result.message = (
                    f"ambiguous: landmark {rival.landmark_id} ({rival.inliers} inliers) "
                    f"disagrees with landmark {best.landmark_id} ({best.inliers})"
                )
                return result
        pose_started = time.perf_counter()
        estimated = self.pose.estimate(
            query, ranked, use_motion=use_prior, with_covariance=self.covariance_wanted()
        )
        world_from_cam, pose_source = estimated.world_from_cam, estimated.source
        result.timings_ms["pose"] = (time.perf_counter() - pose_started) * 1e3
        if not is_rigid(world_from_cam):  # a degenerate fit: never reported as a pose
            result.message = f"the {pose_source.value} pose is not a finite rigid transform"
            return result
        result.world_from_cam, result.pose_source = world_from_cam, pose_source
        result.world_covariance = estimated.world_covariance
        result.status = Status.OK
        self.prior_xyz = result.world_from_cam[:3, 3].copy()
        self.last_pose = (query.timestamp_ns, result.world_from_cam.copy())
        return result

    def _track(
        self,
        query: QueryFeatures,
        outcome: SearchOutcome,
        deadline: float | None,
        result: LocalizationResult,
    ) -> list[Candidate]:
        """The tracker's candidates for a frame the search could not place: none without a
        tracker, a recent last pose, or time left. Its time counts in the result's search
        time."""
        if self.tracker is None or self.last_pose is None or outcome.out_of_time:
            return []
        if outcome.partial or (deadline is not None and time.perf_counter() > deadline):
            return []
        timestamp_ns, world_from_cam = self.last_pose
        if not 0 <= query.timestamp_ns - timestamp_ns <= self.tracker.settings.max_gap_s * 1e9:
            return []
        started = time.perf_counter()
        candidates = self.tracker.track(query, world_from_cam)
        result.timings_ms["search"] += (time.perf_counter() - started) * 1e3
        return candidates


def _record_search(result: LocalizationResult, outcome: SearchOutcome) -> None:
    """Copy what the frame's search did into its result (log fields and timings)."""
    result.stage = outcome.stage
    result.rounds = outcome.rounds
    result.landmarks_searched = outcome.landmarks_searched
    result.descriptor_pairs = outcome.descriptor_pairs
    # A round not run for lack of time makes the answer partial, never silently lost.
    result.partial = outcome.partial or outcome.out_of_time
    result.retries = outcome.retries
    result.workers = " ".join(outcome.assignments)
    result.timings_ms.update(outcome.timings_ms)
    if outcome.ranked:
        top = outcome.ranked[0]
        result.best_landmark_id, result.inliers, result.matches = (
            top.landmark_id,
            top.inliers,
            top.matches,
        )


def _record_tracking(result: LocalizationResult, tracked: list[Candidate]) -> None:
    """What tracking found, in the frame's result: the best keyframe and the pooled inliers."""
    inliers = sum(candidate.inliers for candidate in tracked)
    result.stage = Stage.LOCAL_MAP
    result.best_landmark_id = tracked[0].landmark_id
    result.inliers = result.matches = inliers
    result.message = f"tracked on the local map: {inliers} inliers over {len(tracked)} keyframes"


def _why_lost(outcome: SearchOutcome, min_inliers: int) -> str:
    if outcome.out_of_time:
        return f"deadline passed after {outcome.rounds} search rounds"
    if outcome.partial:
        return "partial answer: some parts missed the deadline"
    return f"best candidate below {min_inliers} inliers"
