"""Phase 1 of the paper: keyframes of the first pass become the landmark database."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cloudvslam.config import BuildConfig, KeyframeSettings
from cloudvslam.database.interrupts import Interrupted
from cloudvslam.database.store import LandmarkDatabase, read_metadata_json
from cloudvslam.database.writer import DatabaseAppender, DatabaseWriter
from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.datasets.rig import rig_fields
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.features import FeatureExtractor, points_from_depth
from cloudvslam.geometry import invert_pose, rotation_angle_deg
from cloudvslam.types import Frame, Landmark, PhaseProgress

if TYPE_CHECKING:
    from cloudvslam.mapping import MappingSettings, MapResult
    from cloudvslam.mapping.level import Levelling
    from cloudvslam.mapping.mapper import PriorMap

logger = logging.getLogger(__name__)

# Where keyframe poses come from: the dataset's ground truth, the robot's own RGB-D mapping
# (cloudvslam.mapping), or a bag's /tf chain; ``auto`` is ground truth where the dataset has
# it and mapping otherwise.
POSE_SOURCES = ("auto", "gt", "slam", "tf")

# A keyframe is due when this close to its period, so that 30 Hz data gives every 15th frame
# at 2 Hz despite timestamps rounded to the nanosecond.
_PERIOD_TOLERANCE_NS = 1_000_000


def select_keyframes(timestamps_ns: Sequence[int], rate_hz: float) -> list[int]:
    """Positions in ``timestamps_ns`` of keyframes taken at ``rate_hz``: the first frame, then
    each first frame at least one period after the previous keyframe."""
    period = round(1e9 / rate_hz)
    chosen: list[int] = []
    last = None
    for position, stamp in enumerate(timestamps_ns):
        if last is None or stamp - last >= period - _PERIOD_TOLERANCE_NS:
            chosen.append(position)
            last = stamp
    return chosen


def select_keyframes_by_motion(
    world_from_cam: Sequence[np.ndarray | None],
    min_distance_m: float | None,
    min_angle_deg: float | None,
) -> list[int]:
    """Positions of keyframes chosen by motion: the first frame with a pose, then each frame
    that moved at least ``min_distance_m`` from the previous keyframe or turned at least
    ``min_angle_deg`` from it (either threshold may be None: not used). Frames without a
    pose are never chosen."""
    chosen: list[int] = []
    last: np.ndarray | None = None
    for position, pose in enumerate(world_from_cam):
        if pose is None:
            continue
        if last is None:
            chosen.append(position)
            last = pose
            continue
        moved = float(np.linalg.norm(pose[:3, 3] - last[:3, 3]))
        turned = rotation_angle_deg((invert_pose(last) @ pose)[:3, :3])
        if (min_distance_m is not None and moved >= min_distance_m) or (
            min_angle_deg is not None and turned >= min_angle_deg
        ):
            chosen.append(position)
            last = pose
    return chosen


@dataclass
class BuildSummary:
    path: Path
    landmarks: int
    frames_considered: int
    keyframes: int
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    vocabulary_words: int = 0
    pose_source: str = "gt"
    mapping: MapResult | None = None
    pose_source_reason: str = ""
    levelling: Levelling | None = None  # how a slam map's frame was levelled


AUTO_PROBES = 500


@dataclass(frozen=True)
class PoseSourceChoice:
    """The pose source a build uses, and, when ``auto`` chose it, why (for the console)."""

    source: str
    reason: str = ""


def resolve_pose_source(
    dataset: Dataset, selection: FrameSelection | None, requested: str
) -> PoseSourceChoice:
    """The pose source to use: ``requested``, with ``auto`` decided by the ground truth of
    the selection.

    ``auto`` asks the dataset for the ground truth of every selected frame (of ``AUTO_PROBES``
    evenly spaced ones in a longer selection) and chooses ``gt`` if most have one, ``slam``
    otherwise (a recording whose motion capture starts a few frames late is still ``gt``);
    ``slam`` never asks.

    Raises:
        ConfigError: If the source is unknown, or ``tf`` is asked of a dataset that is not a bag.
    """
    if requested not in POSE_SOURCES:
        raise ConfigError(f"--poses {requested!r} is unknown; known: {', '.join(POSE_SOURCES)}")
    if requested == "tf":
        from cloudvslam.datasets.bag import BagDataset

        if not isinstance(dataset, BagDataset):
            raise ConfigError(
                f"--poses tf reads a ROS bag's /tf chain; {dataset.path} is a "
                f"{dataset.format_name} dataset"
            )
    if requested != "auto":
        return PoseSourceChoice(requested)
    indices = (selection or FrameSelection()).indices(len(dataset))
    if not len(indices):
        return PoseSourceChoice("gt")  # nothing to probe; the build refuses an empty selection
    with_truth, probed = ground_truth_coverage(dataset, indices)
    source = "gt" if 2 * with_truth > probed else "slam"
    sampled = "" if probed == len(indices) else f" (sampled evenly from {len(indices)})"
    return PoseSourceChoice(
        source,
        f"chosen by auto: {with_truth} of {probed} selected frames{sampled} have ground truth",
    )


def ground_truth_coverage(dataset: Dataset, indices: range) -> tuple[int, int]:
    """(frames with ground truth, frames asked): all of ``indices``, or ``AUTO_PROBES``
    evenly spaced ones of a longer selection."""
    probed = list(indices)
    if len(probed) > AUTO_PROBES:
        positions = np.linspace(0, len(probed) - 1, AUTO_PROBES).round().astype(int)
        probed = [probed[position] for position in positions]
    return sum(dataset.ground_truth(index) is not None for index in probed), len(probed)


def _prior_map(path: Path) -> PriorMap:
    """The keyframes of the database at ``path``, for mapping a new session against them.

    Raises:
        DatabaseError: If the file is not a database of this version.
    """
    from cloudvslam.mapping import prior_map_of

    with LandmarkDatabase(path) as database:
        return prior_map_of(database.iter_landmarks(), database.vocabulary())


def _new_summary(path: Path, frames: int, keyframes: int, choice: PoseSourceChoice) -> BuildSummary:
    """The summary of a build or an addition before its first landmark is written."""
    return BuildSummary(
        path, 0, frames, keyframes, pose_source=choice.source, pose_source_reason=choice.reason
    )


@contextlib.contextmanager
def _reported_interrupt(
    summary: BuildSummary, writer: DatabaseWriter | DatabaseAppender
) -> Iterator[None]:
    """Ctrl-C or SIGTERM in a writer's block becomes an ``Interrupted`` that says how far the
    build got and what the file holds: nothing of it, or all of it when the interrupt came
    while the writer was publishing (it waits for that to end)."""
    try:
        yield
    except Interrupted:
        raise
    except KeyboardInterrupt as interrupt:
        report = f"interrupted after {summary.landmarks} of {summary.keyframes} keyframes; "
        raise Interrupted(report + _kept(summary.path, writer), interrupt) from None


def _kept(path: Path, writer: DatabaseWriter | DatabaseAppender) -> str:
    if isinstance(writer, DatabaseWriter):
        if writer.published:
            return f"{path} holds all of them (the database was published before it stopped)"
        return f"no database written ({path} is as it was: a build is published whole)"
    if writer.committed:
        return f"{path} holds all of them (the addition was committed before it stopped)"
    return f"{path} holds none of them (the addition is one transaction, rolled back)"


def _posed_dataset(
    dataset: Dataset, selection: FrameSelection | None, poses: str
) -> tuple[PoseSourceChoice, Dataset]:
    """The pose source a build uses and the dataset to read (a bag reopened for ``tf``).

    Raises:
        ConfigError: If the selection holds no frame, or as ``resolve_pose_source``.
        DatasetError: If ``tf`` finds no /tf chain.
    """
    if not len((selection or FrameSelection()).indices(len(dataset))):
        raise ConfigError(
            f"{dataset.path}: the selection {selection} holds no frame of its {len(dataset)}"
        )
    choice = resolve_pose_source(dataset, selection, poses)
    if choice.source != "tf":
        return choice, dataset
    from cloudvslam.datasets.bag import BagDataset

    assert isinstance(dataset, BagDataset)  # resolve_pose_source checked it
    return choice, dataset.with_pose_source("tf")


def build_database(
    dataset: Dataset,
    out: Path,
    config: BuildConfig | None = None,
    selection: FrameSelection | None = None,
    overwrite: bool = False,
    progress: PhaseProgress | None = None,
    poses: str = "gt",
    mapping: MappingSettings | None = None,
    level: str = "auto",
) -> BuildSummary:
    """Build a landmark database from the selected frames of a dataset.

    With ``poses="gt"`` keyframes are chosen by timestamp at ``config.keyframes.rate_hz`` and
    each needs a ground-truth (or recorded) pose; frames without one, with an unreadable
    image, or without features are skipped and listed in the summary. ``"tf"`` takes the
    poses from a bag's /tf chain; ``"slam"`` maps the sequence from its own images and depth
    (``cloudvslam.mapping``: odometry at the same keyframe rate plus keyframes on motion, loop
    closure, pose-graph optimization) before the database is opened, so an interrupted build
    leaves nothing behind; ``"auto"`` is ``gt`` where the dataset has ground truth, else
    ``slam`` (the summary's ``pose_source`` says which). Then, unless disabled, a vocabulary
    is trained on the landmarks' descriptors and every landmark is indexed for retrieval.

    Args:
        progress: Called with (phase, done, total).
        poses: auto, gt, slam or tf.
        mapping: Settings of the ``slam`` (and ``tf``) pose sources.
        level: How a ``slam`` map is made z-up (``cloudvslam.mapping.level``): ``auto``
            (trajectory, else floor, else none), ``trajectory``, ``floor`` or ``none``. Maps
            from ``gt`` or ``tf`` keep the dataset's world. The choice is recorded in the
            metadata entry ``map_frame``.

    Raises:
        DatabaseError: If ``out`` exists and ``overwrite`` is false.
        ConfigError: If ``poses`` or ``level`` is unknown, ``tf`` is asked of a dataset that is
            no bag, the selection holds no frame, or a levelling method is asked of a map
            that keeps the dataset's world.
        LevellingError: If the requested levelling method finds no up in the map.
        DatasetError: If ``slam`` finds no depth, or ``tf`` no /tf chain.
    """
    config = config or BuildConfig()
    started = time.perf_counter()
    choice, dataset = _posed_dataset(dataset, selection, poses)
    source = choice.source
    _check_level(level, source)
    metadata = {
        "source": json.dumps(
            {
                "dataset": str(Path(dataset.path).resolve()),
                "format": dataset.format_name,
                "frames": str(selection or FrameSelection()),
                "poses": source,
            }
        ),
        "created_unix": str(int(time.time())),
        "map_frame": json.dumps({"frame": "dataset", "method": "none", "poses": source}),
    }
    if source == "slam":
        from cloudvslam.mapping import landmarks_of

        # All mapping happens before the writer opens: an interrupted run writes nothing.
        result, levelling = _mapped_and_levelled(
            dataset, selection, mapping, config, level, progress
        )
        metadata["map_frame"] = json.dumps(levelling.metadata())
        summary = _new_summary(Path(out), result.summary.frames, result.summary.keyframes, choice)
        summary.mapping = result
        summary.levelling = levelling
        summary.skipped = list(result.summary.unreadable)
        landmarks = landmarks_of(result, 0)
        writer = DatabaseWriter(
            out, config.features, config.keyframes, metadata, overwrite, rig=dataset.rig
        )
        with _reported_interrupt(summary, writer), writer:
            for done, landmark in enumerate(landmarks, start=1):
                writer.add(landmark, _slam_source(dataset, result, done - 1))
                summary.landmarks += 1
                if progress:
                    progress("keyframes", done, len(landmarks))
            if config.vocabulary.enabled and summary.landmarks:
                summary.vocabulary_words = writer.index(config.vocabulary, progress).num_words
        summary.seconds = time.perf_counter() - started
        return summary
    keyframes, considered = _keyframes(dataset, selection, config.keyframes)
    extractor = FeatureExtractor.from_settings(config.features)
    summary = _new_summary(Path(out), considered, len(keyframes), choice)
    writer = DatabaseWriter(
        out, config.features, config.keyframes, metadata, overwrite, rig=dataset.rig
    )
    with _reported_interrupt(summary, writer), writer:
        _add_keyframes(dataset, keyframes, 0, extractor, config, writer.add, summary, progress)
        if config.vocabulary.enabled and summary.landmarks:
            summary.vocabulary_words = writer.index(config.vocabulary, progress).num_words
    summary.seconds = time.perf_counter() - started
    return summary


def _check_level(level: str, source: str) -> None:
    """Refuse an unknown ``level``, or a levelling method for a map in the dataset's world,
    before any work.

    Raises:
        ConfigError: As said.
    """
    if level == "auto":
        return  # the default: slam maps are levelled, the others keep the dataset's world
    from cloudvslam.mapping.level import LEVEL_METHODS

    if level not in LEVEL_METHODS:
        raise ConfigError(f"--level {level!r} is unknown; known: {', '.join(LEVEL_METHODS)}")
    if source != "slam" and level != "none":
        raise ConfigError(
            f"--level {level} levels maps from --poses slam; a map from {source} poses keeps "
            "the dataset's world"
        )


def _mapped_and_levelled(
    dataset: Dataset,
    selection: FrameSelection | None,
    mapping: MappingSettings | None,
    config: BuildConfig,
    level: str,
    progress: PhaseProgress | None,
) -> tuple[MapResult, Levelling]:
    """The sequence mapped from its images and depth, moved into the levelled frame.

    Raises:
        DatasetError: As ``map_sequence``.
        LevellingError: If the requested levelling method finds no up in the map.
    """
    from cloudvslam.mapping import map_sequence
    from cloudvslam.mapping.level import find_levelling, level_map, map_points_world

    result = map_sequence(
        dataset,
        selection,
        mapping,
        config.features,
        config.keyframes,
        config.vocabulary,
        progress=progress,
    )
    levelling = find_levelling(level, result.world_from_cam, map_points_world(result))
    return level_map(result, levelling.levelled_from_mapped), levelling


def _slam_source(dataset: Dataset, result: MapResult, position: int) -> str:
    return f"{Path(dataset.path).name} frame {result.keyframes[position].observation.frame_index}"


def add_to_database(
    dataset: Dataset,
    path: Path,
    selection: FrameSelection | None = None,
    rate_hz: float | None = None,
    progress: PhaseProgress | None = None,
    poses: str = "gt",
    mapping: MappingSettings | None = None,
) -> BuildSummary:
    """Add the keyframes of another pass to an existing database, in one transaction.

    Features are extracted with the database's own settings and indexed with its stored
    vocabulary (no retraining), so retrieval covers the new landmarks at once. ``poses`` is
    as for ``build_database``; with ``slam`` the pass is first relocalized in the existing
    map (whose poses stay as they are), then tracked, with loops closed against the old and
    the new keyframes, so both passes share one frame. The mapping runs before the
    transaction opens; an interrupted run leaves the database as it was.

    Raises:
        DatabaseError: If the file is not a database of this version.
        ConfigError, DatasetError: As for ``build_database``.
    """
    started = time.perf_counter()
    appender = DatabaseAppender(path, dataset.rig)
    with LandmarkDatabase(path) as database:
        keyframe_settings = database.keyframe_settings
    if rate_hz:
        keyframe_settings = keyframe_settings.model_copy(update={"rate_hz": rate_hz})
    config = BuildConfig(features=appender.feature_settings, keyframes=keyframe_settings)
    choice, dataset = _posed_dataset(dataset, selection, poses)
    source = choice.source
    if source == "slam":
        from cloudvslam.mapping import landmarks_of, map_sequence

        result = map_sequence(
            dataset,
            selection,
            mapping,
            config.features,
            config.keyframes,
            config.vocabulary,
            prior=_prior_map(path),
            progress=progress,
        )
        summary = _new_summary(Path(path), result.summary.frames, result.summary.keyframes, choice)
        summary.mapping = result
        summary.skipped = list(result.summary.unreadable)
        with _reported_interrupt(summary, appender), appender:
            landmarks = landmarks_of(result, appender.next_id)
            for done, landmark in enumerate(landmarks, start=1):
                appender.add(landmark, _slam_source(dataset, result, done - 1))
                summary.landmarks += 1
                if progress:
                    progress("keyframes", done, len(landmarks))
        summary.seconds = time.perf_counter() - started
        return summary
    keyframes, considered = _keyframes(dataset, selection, keyframe_settings)
    extractor = FeatureExtractor.from_settings(appender.feature_settings)
    summary = _new_summary(Path(path), considered, len(keyframes), choice)
    with _reported_interrupt(summary, appender), appender:
        first_id = appender.next_id
        _add_keyframes(
            dataset, keyframes, first_id, extractor, config, appender.add, summary, progress
        )
    summary.seconds = time.perf_counter() - started
    return summary


def _add_keyframes(
    dataset: Dataset,
    keyframes: list[int],
    first_id: int,
    extractor: FeatureExtractor,
    config: BuildConfig,
    add: Callable[[Landmark, str], None],
    summary: BuildSummary,
    progress: PhaseProgress | None,
) -> None:
    """Turn keyframes into landmarks with consecutive ids from ``first_id`` and ``add`` them."""
    for done, index in enumerate(keyframes, start=1):
        landmark_id = first_id + summary.landmarks
        landmark = _make_landmark(dataset, index, landmark_id, extractor, config, summary.skipped)
        if landmark is not None:
            add(landmark, f"{Path(dataset.path).name} frame {index}")
            summary.landmarks += 1
        if progress:
            progress("keyframes", done, len(keyframes))


def _keyframes(
    dataset: Dataset, selection: FrameSelection | None, settings: KeyframeSettings
) -> tuple[list[int], int]:
    """Frame indices of the keyframes (by time, or by motion when the settings ask), and the
    number of frames considered."""
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    if settings.by_motion:
        poses = [dataset.ground_truth(index) for index in indices]
        chosen = select_keyframes_by_motion(
            [None if pose is None else dataset.rig.color_pose(pose) for pose in poses],
            settings.min_distance_m,
            settings.min_angle_deg,
        )
    else:
        stamps = [dataset.timestamp_ns(index) for index in indices]
        chosen = select_keyframes(stamps, settings.rate_hz)
    return [indices[position] for position in chosen], len(indices)


def _make_landmark(
    dataset: Dataset,
    index: int,
    landmark_id: int,
    extractor: FeatureExtractor,
    config: BuildConfig,
    skipped: list[str],
) -> Landmark | None:
    """The landmark of frame ``index``, or None (with the reason in ``skipped``)."""
    if dataset.ground_truth(index) is None:
        skipped.append(f"frame {index}: no pose")
        return None
    try:
        frame = dataset.load_frame(index, with_depth=True)
        landmark = landmark_from_frame(frame, landmark_id, extractor, config.keyframes)
    except FrameError as error:
        skipped.append(f"frame {index}: {error}")
        logger.warning("skipping frame %d: %s", index, error)
        return None
    if landmark is None:
        skipped.append(f"frame {index}: no features")
    return landmark


def landmark_from_frame(
    frame: Frame, landmark_id: int, extractor: FeatureExtractor, keyframes: KeyframeSettings
) -> Landmark | None:
    """A keyframe's landmark: its pose, ORB features and their 3D points from depth.

    Returns:
        None when the frame has no features.

    Raises:
        FrameError: If the frame has no pose or its image is unusable.
    """
    if frame.world_from_cam is None:
        raise FrameError(f"{frame.source or f'frame {frame.index}'}: no pose")
    features = extractor.extract(frame.color_bgr, source=frame.source, camera=frame.camera)
    if len(features) == 0:
        return None
    points = None
    if frame.depth_m is not None:
        points = points_from_depth(
            features.keypoints_uv,
            frame.depth_m,
            frame.camera,
            frame.world_from_cam,
            keyframes.min_depth_m,
            keyframes.max_depth_m,
        )
    return Landmark(
        landmark_id, frame.timestamp_ns, frame.world_from_cam, frame.camera, features, points
    )


@dataclass
class DatabaseInfo:
    path: Path
    schema_version: str
    landmarks: int
    keypoints_total: int
    keypoints_mean: float
    with_depth_share: float
    points_share: float
    extent_min_xyz: list[float]
    extent_max_xyz: list[float]
    time_span_s: float
    cameras: list[dict]
    features: dict
    keyframes: dict
    source: dict
    file_bytes: int
    vocabulary_words: int = 0
    vocabulary_shape: str = ""
    indexed_landmarks: int = 0
    rig: dict | None = None  # as in rig.json (datasets.rig); poses_of: the stored convention
    # How the stored frame relates to the mapped one (``mapping.level``); {} in older maps.
    map_frame: dict = field(default_factory=dict)


def describe_database(path: Path) -> DatabaseInfo:
    """Counts, spatial extent and settings of a database (``cloudvslam db info``)."""
    with LandmarkDatabase(path) as database:
        ids, poses = database.poses()
        counts, with_points, valid_points, stamps = [], 0, 0, []
        for landmark in database.iter_landmarks():
            counts.append(len(landmark.features))
            stamps.append(landmark.timestamp_ns)
            if landmark.points_world is not None:
                with_points += 1
                valid_points += int(np.isfinite(landmark.points_world[:, 0]).sum())
        positions = poses[:, :3, 3] if len(ids) else np.zeros((1, 3))
        total = int(sum(counts))
        vocabulary = database.vocabulary()
        indexed, _ = database.word_histograms()
        return DatabaseInfo(
            path=Path(path),
            schema_version=database.metadata["schema_version"],
            landmarks=len(ids),
            keypoints_total=total,
            keypoints_mean=total / max(len(ids), 1),
            with_depth_share=with_points / max(len(ids), 1),
            points_share=valid_points / max(total, 1),
            extent_min_xyz=positions.min(axis=0).round(4).tolist(),
            extent_max_xyz=positions.max(axis=0).round(4).tolist(),
            time_span_s=(max(stamps) - min(stamps)) / 1e9 if stamps else 0.0,
            cameras=[vars(camera) for camera in database.cameras.values()],
            features=database.feature_settings.model_dump(),
            keyframes=database.keyframe_settings.model_dump(),
            source=json.loads(database.metadata.get("source", "{}")),
            file_bytes=Path(path).stat().st_size,
            vocabulary_words=vocabulary.num_words if vocabulary else 0,
            vocabulary_shape=f"k={vocabulary.branching}, L={vocabulary.depth}"
            if vocabulary
            else "",
            indexed_landmarks=len(indexed),
            rig=None if database.rig is None else rig_fields(database.rig),
            map_frame=read_metadata_json(database, "map_frame"),
        )
