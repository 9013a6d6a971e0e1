"""Mapping without ground truth: track, close loops, optimize; keyframes become landmarks.

``map_sequence`` runs the three phases over the selected frames of a dataset and returns the
keyframes with optimized poses. It never asks the dataset for ground truth and ignores any
pose a frame carries. With a ``PriorMap`` (an existing database), the run is first
relocalized in that map, whose keyframes stay fixed, so both runs share one frame.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.geometry import invert_pose, transform_points
from cloudvslam.kernels import make_kernel
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe
from cloudvslam.mapping.loops import KeyframeIndex, detect_loops, train_keyframe_vocabulary
from cloudvslam.mapping.odometry import Tracker, TrackingStats
from cloudvslam.mapping.pose_graph import PoseGraphResult, optimize_pose_graph
from cloudvslam.mapping.relative import Observation
from cloudvslam.mapping.settings import MappingSettings
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import Landmark

logger = logging.getLogger(__name__)

MappingProgress = Callable[[str, int, int], None]
"""Called with (phase, done, total): phases ``tracking``, ``loop detection``, ``optimization``."""


@dataclass
class PriorMap:
    """An existing database's keyframes, as fixed nodes of a new run's pose graph.

    Attributes:
        keyframes: Session-0 keyframes, ``fixed``; ids 0..P-1 in database id order.
        landmark_ids: (P,) the database landmark id of each.
        vocabulary: The database's vocabulary, or None.
    """

    keyframes: list[Keyframe]
    landmark_ids: np.ndarray
    vocabulary: Vocabulary | None


def prior_map_of(landmarks: Iterable[Landmark], vocabulary: Vocabulary | None) -> PriorMap:
    """The keyframes of a map (its landmarks, as a database gives them), with their points
    back in each keyframe's camera."""
    keyframes: list[Keyframe] = []
    ids: list[int] = []
    for landmark in landmarks:
        if landmark.points_world is None:
            points_cam = np.full((len(landmark.features), 3), np.nan, np.float32)
        else:
            points_cam = transform_points(
                invert_pose(landmark.world_from_cam), landmark.points_world.astype(np.float64)
            ).astype(np.float32)
        observation = Observation(
            -1, landmark.timestamp_ns, landmark.camera, landmark.features, points_cam
        )
        keyframes.append(
            Keyframe(len(keyframes), observation, landmark.world_from_cam, session=0, fixed=True)
        )
        ids.append(landmark.id)
    return PriorMap(keyframes, np.array(ids, dtype=np.int64), vocabulary)


@dataclass
class MappingSummary:
    """What a mapping run did, for the CLI, the database metadata and the benchmark."""

    frames: int
    keyframes: int
    tracking: TrackingStats
    edges: dict[str, int]
    edges_refined_by_depth: int
    loops_verified: int
    loops_accepted: int
    loops_down_weighted: int
    information_scale: float
    optimization_iterations: int
    seconds: dict[str, float] = field(default_factory=dict)
    unreadable: list[str] = field(default_factory=list)


@dataclass
class MapResult:
    """Keyframes of the new run with optimized poses, and how they were obtained.

    Attributes:
        keyframes: The run's keyframes (session 1), ``world_from_cam`` optimized.
        odometry_world_from_cam: (K, 4, 4) their poses before loop closure and optimization.
        edges: Every edge of the graph (ids index ``prior.keyframes + keyframes``).
        prior: The existing map, or None.
        pose_graph: The optimizer's report.
        vocabulary: The vocabulary loop detection used (trained here for a new map).
        summary: Counts and timings.
    """

    keyframes: list[Keyframe]
    odometry_world_from_cam: np.ndarray
    edges: list[Edge]
    prior: PriorMap | None
    pose_graph: PoseGraphResult | None
    vocabulary: Vocabulary | None
    summary: MappingSummary

    @property
    def timestamps_ns(self) -> np.ndarray:
        return np.array([k.timestamp_ns for k in self.keyframes], dtype=np.int64)

    @property
    def world_from_cam(self) -> np.ndarray:
        return np.array([k.world_from_cam for k in self.keyframes]).reshape(-1, 4, 4)


def map_sequence(
    dataset: Dataset,
    selection: FrameSelection | None = None,
    settings: MappingSettings | None = None,
    features: FeatureSettings | None = None,
    keyframes: KeyframeSettings | None = None,
    vocabulary: VocabularySettings | None = None,
    prior: PriorMap | None = None,
    progress: MappingProgress | None = None,
) -> MapResult:
    """Map the selected frames of an RGB-D sequence from its images and depth alone.

    Args:
        dataset: The sequence; its ``ground_truth`` is never called.
        selection: Frames to use (all by default); every selected frame is tracked.
        settings: Mapping settings.
        features: ORB settings (the database's).
        keyframes: Keyframe rate and valid depth (the database's).
        vocabulary: How to train the loop-detection vocabulary when ``prior`` has none.
        prior: An existing map to relocalize in and close loops against.
        progress: Called with (phase, done, total).

    Raises:
        DatasetError: If the sequence has no depth, or no frame could be mapped.
    """
    settings = settings or MappingSettings()
    keyframe_settings = keyframes or KeyframeSettings()
    if not dataset.has_depth:
        raise DatasetError(f"{dataset.path}: mapping without ground truth needs depth images")
    kernel = make_kernel(settings.relative.kernel)
    extractor = FeatureExtractor.from_settings(features or FeatureSettings())
    rate_hz = settings.tracking.keyframe_rate_hz or keyframe_settings.rate_hz
    index = KeyframeIndex(kernel, settings.relative, prior.vocabulary if prior else None)
    for keyframe in prior.keyframes if prior else []:
        index.add(keyframe)
    tracker = Tracker(
        settings,
        extractor,
        kernel,
        rate_hz,
        keyframe_settings.min_depth_m,
        keyframe_settings.max_depth_m,
        index,
        prior.keyframes if prior else None,
    )
    seconds: dict[str, float] = {}
    unreadable: list[str] = []

    started = time.perf_counter()
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    for done, frame_index in enumerate(indices, start=1):
        try:
            frame = dataset.load_frame(frame_index, with_depth=True)
        except FrameError as error:
            unreadable.append(f"frame {frame_index}: {error}")
            logger.warning("skipping frame %d: %s", frame_index, error)
            continue
        frame.world_from_cam = None  # mapping never looks at a recorded pose
        tracker.track(frame)
        if progress:
            progress("tracking", done, len(indices))
    seconds["tracking"] = time.perf_counter() - started
    new = tracker.session_keyframes
    if not new:
        raise DatasetError(
            f"{dataset.path}: no frame of {selection or FrameSelection()} could be mapped"
            + (" (none relocalized in the existing map)" if prior else "")
        )
    odometry = np.array([k.world_from_cam.copy() for k in new])
    all_keyframes = tracker.keyframes
    edges = list(tracker.edges)

    started = time.perf_counter()
    loop_vocabulary = prior.vocabulary if prior and prior.vocabulary else None
    loops: list[Edge] = []
    verified = 0
    if settings.loops.enabled:
        if loop_vocabulary is None:
            loop_vocabulary = train_keyframe_vocabulary(new, vocabulary or VocabularySettings())
            index = KeyframeIndex(kernel, settings.relative, loop_vocabulary)
            for keyframe in all_keyframes:
                index.add(keyframe)
        loops, verified = detect_loops(
            all_keyframes,
            edges,
            index,
            settings.relative,
            settings.loops,
            settings.pose_graph,
            settings.depth,
            tracker.surfaces,
            progress=(lambda done, total: progress("loop detection", done, total))
            if progress
            else None,
        )
    edges += loops
    seconds["loop detection"] = time.perf_counter() - started

    started = time.perf_counter()
    used = _connected(all_keyframes, edges)
    result = optimize_pose_graph(
        used,
        edges,
        settings.pose_graph,
        progress=(lambda done, total: progress("optimization", done, total)) if progress else None,
    )
    for keyframe in new:
        keyframe.world_from_cam = result.world_from_cam[keyframe.id]
    seconds["optimization"] = time.perf_counter() - started

    counts: dict[str, int] = {}
    for edge in edges:
        counts[edge.kind.value] = counts.get(edge.kind.value, 0) + 1
    down_weighted = sum(
        1
        for edge, weight in zip(edges, result.edge_weights, strict=True)
        if edge.kind is EdgeKind.LOOP and weight < 0.5
    )
    summary = MappingSummary(
        frames=len(indices),
        keyframes=len(new),
        tracking=tracker.stats,
        edges=counts,
        edges_refined_by_depth=sum(1 for edge in edges if edge.depth_pairs),
        loops_verified=verified,
        loops_accepted=len(loops),
        loops_down_weighted=down_weighted,
        information_scale=result.information_scale,
        optimization_iterations=result.iterations,
        seconds=seconds,
        unreadable=unreadable,
    )
    logger.info(
        "mapped %d frames: %d keyframes, %d loops (%d down-weighted), %d lost",
        len(indices),
        len(new),
        len(loops),
        down_weighted,
        tracker.stats.lost,
    )
    return MapResult(new, odometry, edges, prior, result, loop_vocabulary, summary)


def _connected(keyframes: list[Keyframe], edges: list[Edge]) -> list[Keyframe]:
    """The new run's keyframes and the existing map's keyframes that an edge touches."""
    touched = {edge.source for edge in edges} | {edge.target for edge in edges}
    return [k for k in keyframes if k.session == 1 or k.id in touched]


def landmarks_of(result: MapResult, first_id: int) -> list[Landmark]:
    """The run's keyframes as database landmarks with consecutive ids from ``first_id``."""
    landmarks = []
    for offset, keyframe in enumerate(result.keyframes):
        observation = keyframe.observation
        points_world = transform_points(
            keyframe.world_from_cam, observation.points_cam.astype(np.float64)
        ).astype(np.float32)
        landmarks.append(
            Landmark(
                first_id + offset,
                observation.timestamp_ns,
                keyframe.world_from_cam.copy(),
                observation.camera,
                observation.features,
                points_world,
            )
        )
    return landmarks
