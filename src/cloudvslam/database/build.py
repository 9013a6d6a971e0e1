"""Phase 1 of the paper: keyframes of the first pass become the landmark database."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudvslam.config import BuildConfig, KeyframeSettings
from cloudvslam.database.store import DatabaseAppender, DatabaseWriter, LandmarkDatabase
from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import FrameError
from cloudvslam.features import FeatureExtractor, points_from_depth
from cloudvslam.types import Frame, Landmark

logger = logging.getLogger(__name__)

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


@dataclass
class BuildSummary:
    path: Path
    landmarks: int
    frames_considered: int
    keyframes: int
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    vocabulary_words: int = 0


BuildProgress = Callable[[str, int, int], None]


def build_database(
    dataset: Dataset,
    out: Path,
    config: BuildConfig | None = None,
    selection: FrameSelection | None = None,
    overwrite: bool = False,
    progress: BuildProgress | None = None,
) -> BuildSummary:
    """Build a landmark database from the selected frames of a dataset.

    Keyframes are chosen by timestamp at ``config.keyframes.rate_hz``. Each keyframe needs a
    ground-truth (or recorded) pose; frames without one, with an unreadable image, or without
    features are skipped and listed in the summary. Then, unless disabled, a vocabulary is
    trained on the landmarks' descriptors and every landmark is indexed for retrieval.

    Args:
        progress: Called with (phase, done, total).

    Raises:
        DatabaseError: If ``out`` exists and ``overwrite`` is false.
    """
    config = config or BuildConfig()
    started = time.perf_counter()
    keyframes, considered = _keyframes(dataset, selection, config.keyframes.rate_hz)
    extractor = FeatureExtractor.from_settings(config.features)
    metadata = {
        "source": json.dumps(
            {
                "dataset": str(Path(dataset.path).resolve()),
                "format": dataset.format_name,
                "frames": str(selection or FrameSelection()),
            }
        ),
        "created_unix": str(int(time.time())),
    }
    summary = BuildSummary(Path(out), 0, considered, len(keyframes))
    with DatabaseWriter(out, config.features, config.keyframes, metadata, overwrite) as writer:
        _add_keyframes(dataset, keyframes, 0, extractor, config, writer.add, summary, progress)
        if config.vocabulary.enabled and summary.landmarks:
            summary.vocabulary_words = writer.index(config.vocabulary, progress).num_words
    summary.seconds = time.perf_counter() - started
    return summary


def add_to_database(
    dataset: Dataset,
    path: Path,
    selection: FrameSelection | None = None,
    rate_hz: float | None = None,
    progress: BuildProgress | None = None,
) -> BuildSummary:
    """Add the keyframes of another pass to an existing database, in one transaction.

    Features are extracted with the database's own settings and indexed with its stored
    vocabulary (no retraining), so retrieval covers the new landmarks at once.

    Raises:
        DatabaseError: If the file is not a database of this version.
    """
    started = time.perf_counter()
    appender = DatabaseAppender(path)
    with LandmarkDatabase(path) as database:
        keyframe_settings = database.keyframe_settings
    config = BuildConfig(features=appender.feature_settings, keyframes=keyframe_settings)
    keyframes, considered = _keyframes(dataset, selection, rate_hz or keyframe_settings.rate_hz)
    extractor = FeatureExtractor.from_settings(appender.feature_settings)
    summary = BuildSummary(Path(path), 0, considered, len(keyframes))
    with appender:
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
    progress: BuildProgress | None,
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
    dataset: Dataset, selection: FrameSelection | None, rate_hz: float
) -> tuple[list[int], int]:
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    stamps = [dataset.timestamp_ns(index) for index in indices]
    return [indices[position] for position in select_keyframes(stamps, rate_hz)], len(indices)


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
    features = extractor.extract(frame.color_bgr, source=frame.source)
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
        )
