"""Phase 2 of the paper: localize one frame by the 9-part neighbourhood search.

For each frame: extract ORB, plan a round of tasks around the previous location, let the
backend run them, rank the candidates; on failure grow the neighbourhood, and after
``max_failures`` failed rounds search the whole database. The pose is the best landmark's
(the paper) or a 6-DoF PnP pose refined by guided matching.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import LocalizationConfig
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.geometry import invert_pose, pose_errors
from cloudvslam.matching import refine_pose
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.search.plane import GroundPlane
from cloudvslam.search.planner import SearchPlanner, split
from cloudvslam.types import (
    Candidate,
    Frame,
    LocalizationResult,
    PoseSource,
    QueryFeatures,
    SearchTask,
    Stage,
    Status,
)

logger = logging.getLogger(__name__)


def resolve_pose_mode(mode: str, landmark_map: LandmarkMap) -> PoseSource:
    """``auto`` is PnP where the landmarks have 3D points, else the landmark pose.

    Raises:
        ConfigError: If PnP is asked for but no landmark has 3D points.
    """
    has_points = bool(np.any(landmark_map.has_points))
    if mode == "auto":
        return PoseSource.PNP if has_points else PoseSource.LANDMARK
    if mode == "pnp" and not has_points:
        raise ConfigError("--pose pnp needs landmarks with 3D points; this database has no depth")
    return PoseSource(mode)


class Localizer:
    """Localizes frames one after another, keeping the last good location as the prior.

    Args:
        landmark_map: The map (the master needs poses, and points for pose refinement).
        backend: Where the search tasks run.
        extractor: ORB with the database's settings.
        config: Search, pose and matching settings.
        retriever: Bag-of-words retrieval over the map, used for rounds larger than
            ``config.retrieval.brute_force_limit`` (or always/never, as configured).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        backend: SearchBackend,
        extractor: FeatureExtractor,
        config: LocalizationConfig,
        retriever: Retriever | None = None,
    ) -> None:
        self.map = landmark_map
        self.retriever = retriever
        if config.retrieval.mode == "always" and retriever is None:
            raise ConfigError("retrieval mode 'always' needs a database with a vocabulary")
        self.backend = backend
        self.extractor = extractor
        self.config = config
        self.pose_mode = resolve_pose_mode(config.pose.mode, landmark_map)
        plane = GroundPlane.from_positions(landmark_map.positions_xyz, config.search.plane)
        self.planner = SearchPlanner(
            landmark_map.ids, landmark_map.positions_xyz, plane, config.search.grid
        )
        self.prior_xyz: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous location (the next frame searches the whole database)."""
        self.prior_xyz = None

    def localize(
        self, frame: Frame, deadline_s: float | None = None, use_prior: bool = True
    ) -> LocalizationResult:
        """Localize one frame; never raises for a bad frame (the result says what went wrong)."""
        started = time.perf_counter()
        try:
            features = self.extractor.extract(
                frame.color_bgr, source=frame.source or f"frame {frame.index}"
            )
        except FrameError as error:
            return LocalizationResult(
                frame.index, frame.timestamp_ns, Status.ERROR, message=str(error)
            )
        query = QueryFeatures(frame.index, frame.timestamp_ns, frame.camera, features)
        features_ms = (time.perf_counter() - started) * 1e3
        remaining = None if deadline_s is None else deadline_s - features_ms / 1e3
        result = self.localize_features(query, remaining, use_prior)
        result.timings_ms["features"] = features_ms
        result.timings_ms["total"] = (time.perf_counter() - started) * 1e3
        return result

    def localize_features(
        self, query: QueryFeatures, deadline_s: float | None = None, use_prior: bool = True
    ) -> LocalizationResult:
        """Localize from features extracted elsewhere (e.g. on the robot)."""
        started = time.perf_counter()
        result = LocalizationResult(
            query.frame_index, query.timestamp_ns, Status.LOST, num_features=len(query.features)
        )
        timings = dict.fromkeys(
            ("planning", "retrieval", "search", "matching", "verification", "pose"), 0.0
        )
        result.timings_ms = timings
        if len(query.features) < self.config.verify.min_matches:
            result.status = Status.NO_FEATURES
            result.message = (
                f"{len(query.features)} features, fewer than {self.config.verify.min_matches}"
            )
            return result

        deadline = None if deadline_s is None else started + deadline_s
        rounds = _FrameSearch(self, query, result, deadline)
        best, out_of_time = self._search(rounds, self.prior_xyz if use_prior else None)
        # A round not run for lack of time makes the answer partial, never silently lost.
        result.partial |= out_of_time
        result.workers = " ".join(rounds.assignments)
        candidates = rounds.candidates
        search = self.config.search

        if candidates:
            top = min(candidates, key=Candidate.rank_key)
            result.best_landmark_id, result.inliers, result.matches = (
                top.landmark_id,
                top.inliers,
                top.matches,
            )
        if best is None:
            result.status = Status.LOST
            if out_of_time:
                result.message = f"deadline passed after {result.rounds} search rounds"
            elif result.partial:
                result.message = "partial answer: some parts missed the deadline"
            else:
                result.message = f"best candidate below {search.min_inliers} inliers"
            return result

        rival = self._rival(best, candidates)
        if rival is not None:
            result.status = Status.LOST
            result.message = (
                f"ambiguous: landmark {rival.landmark_id} ({rival.inliers} inliers) disagrees "
                f"with landmark {best.landmark_id} ({best.inliers})"
            )
            return result

        pose_started = time.perf_counter()
        ranked = sorted(candidates, key=Candidate.rank_key)
        result.world_from_cam, result.pose_source = self._pose(query, ranked)
        timings["pose"] = (time.perf_counter() - pose_started) * 1e3
        result.status = Status.OK
        self.prior_xyz = result.world_from_cam[:3, 3].copy()
        return result

    def _search(
        self, rounds: _FrameSearch, prior: np.ndarray | None
    ) -> tuple[Candidate | None, bool]:
        """The paper's rounds: neighbourhoods around the prior, growing after each failure,
        then the whole database. Returns the accepted best candidate (or None) and whether a
        round was skipped because the deadline had passed."""
        search = self.config.search
        best, covered_all = None, False
        if prior is not None:
            radius = search.radius_m
            for attempt in range(search.max_failures):
                if attempt and rounds.past_deadline():
                    return None, True
                plan_started = time.perf_counter()
                tasks = self.planner.neighbourhood(prior, radius, exclude=rounds.searched)
                covered_all = self.planner.covers_all(prior, radius)
                rounds.add_time("planning", plan_started)
                stage = Stage.NEIGHBOURHOOD if attempt == 0 else Stage.EXPANDED
                best = rounds.run(tasks, stage)
                if best is not None or covered_all:
                    break
                radius *= search.growth
        if best is not None:
            return best, False
        if covered_all:
            rounds.result.stage = Stage.FULL  # the neighbourhood already held every landmark
            return None, False
        if prior is not None and rounds.past_deadline():
            return None, True
        plan_started = time.perf_counter()
        tasks = self.planner.whole(search.full_parts, exclude=rounds.searched)
        rounds.add_time("planning", plan_started)
        return rounds.run(tasks, Stage.FULL), False

    def _rival(self, best: Candidate, candidates: Sequence[Candidate]) -> Candidate | None:
        """The strongest candidate that scores at least ``ambiguity_ratio`` of the best but puts
        the camera elsewhere, or None."""
        search = self.config.search
        if search.ambiguity_ratio <= 0:
            return None
        best_pose = self._candidate_pose(best)
        for other in sorted(candidates, key=Candidate.rank_key):
            if other is best or other.inliers < search.ambiguity_ratio * best.inliers:
                continue
            distance, angle = pose_errors(self._candidate_pose(other), best_pose)
            if distance > search.ambiguity_distance_m or angle > search.ambiguity_angle_deg:
                return other
        return None

    def _candidate_pose(self, candidate: Candidate) -> np.ndarray:
        """``world_from_cam`` a candidate implies: its PnP pose, else its landmark's pose."""
        if candidate.cam_from_world is not None:
            return invert_pose(candidate.cam_from_world)
        return self.map.landmark(candidate.landmark_id).world_from_cam

    def _retrieve(
        self,
        query: QueryFeatures,
        tasks: list[SearchTask],
        stage: Stage,
        histogram: list[WordHistogram],
        timings: dict[str, float],
    ) -> list[SearchTask]:
        """Keep only the ``top_k`` landmarks of a large round that retrieval ranks highest.

        Neighbourhood rounds keep their 9-part split (a part may become empty); a full round is
        split again into as many parts as the backend runs in parallel.
        """
        settings = self.config.retrieval
        candidates = [landmark_id for task in tasks for landmark_id in task.landmark_ids]
        use = settings.mode == "always" or (
            settings.mode == "auto" and len(candidates) > settings.brute_force_limit
        )
        if self.retriever is None or not use:
            return tasks
        started = time.perf_counter()
        if not histogram:
            histogram.append(self.retriever.histogram(query.features.descriptors))
        top_k = settings.full_top_k if stage is Stage.FULL else settings.top_k
        kept = set(self.retriever.rank(histogram[0], top_k, candidates))
        if stage is Stage.FULL:
            selected = split(kept, self.config.search.full_parts)
        else:
            selected = [
                SearchTask(task.part, tuple(i for i in task.landmark_ids if i in kept))
                for task in tasks
            ]
            selected = [task for task in selected if task.landmark_ids]
        timings["retrieval"] += (time.perf_counter() - started) * 1e3
        return selected

    def _pose(
        self, query: QueryFeatures, ranked: Sequence[Candidate]
    ) -> tuple[np.ndarray, PoseSource]:
        best = ranked[0]
        landmark = self.map.landmark(best.landmark_id)
        if (
            self.pose_mode is PoseSource.LANDMARK
            or best.cam_from_world is None
            or landmark.points_world is None
        ):
            return landmark.world_from_cam.copy(), PoseSource.LANDMARK
        pose = self.config.pose
        helpers = [
            self.map.landmark(candidate.landmark_id)
            for candidate in ranked[: pose.refine_landmarks]
        ]
        estimate = refine_pose(
            query.features,
            query.camera,
            best.cam_from_world,
            landmark.points_world[best.landmark_indices].astype(np.float64),
            query.features.keypoints_uv[best.query_indices].astype(np.float64),
            [candidate for candidate in helpers if candidate.points_world is not None],
            self.config.verify.reprojection_px,
            pose.guided_radius_px,
            pose.guided_max_distance,
            pose.refine_iterations,
        )
        return estimate.world_from_cam, PoseSource.PNP


class _FrameSearch:
    """The search rounds of one frame: what was searched, what came back, where it ran."""

    def __init__(
        self,
        localizer: Localizer,
        query: QueryFeatures,
        result: LocalizationResult,
        deadline: float | None,
    ) -> None:
        self.localizer = localizer
        self.query = query
        self.result = result
        self.deadline = deadline
        self.searched: set[int] = set()
        self.candidates: list[Candidate] = []
        self.assignments: list[str] = []
        self.histogram: list[WordHistogram] = []  # computed once, when retrieval is needed

    def past_deadline(self) -> bool:
        return self.deadline is not None and time.perf_counter() >= self.deadline

    def add_time(self, stage: str, started: float) -> None:
        self.result.timings_ms[stage] += (time.perf_counter() - started) * 1e3

    def run(self, tasks: list[SearchTask], stage: Stage) -> Candidate | None:
        """One round on the backend; the best candidate so far if it has enough inliers."""
        localizer, result, timings = self.localizer, self.result, self.result.timings_ms
        tasks = localizer._retrieve(self.query, tasks, stage, self.histogram, timings)
        if not tasks:
            return None
        result.rounds += 1
        result.stage = stage
        remaining = None if self.deadline is None else max(0.0, self.deadline - time.perf_counter())
        round_result = localizer.backend.search(self.query, tasks, remaining)
        timings["search"] += round_result.elapsed_ms
        result.partial |= round_result.partial
        result.retries += round_result.retries
        for task in tasks:
            self.searched.update(task.landmark_ids)
        for task_result in sorted(round_result.results, key=lambda item: item.part):
            timings["matching"] += task_result.matching_ms
            timings["verification"] += task_result.verification_ms
            result.landmarks_searched += task_result.landmarks_searched
            self.candidates.extend(task_result.candidates)
            where = f"{task_result.worker}@{task_result.node}"
            self.assignments.append(f"{stage.value[0]}{task_result.part}:{where}")
            if task_result.error:
                logger.warning(
                    "frame %d part %d: %s",
                    self.query.frame_index,
                    task_result.part,
                    task_result.error,
                )
        best = min(self.candidates, key=Candidate.rank_key) if self.candidates else None
        enough = best is not None and best.inliers >= localizer.config.search.min_inliers
        return best if enough else None
