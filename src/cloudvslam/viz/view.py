"""Recordings rebuilt from what a run left: a results folder (with its dataset and map, named in
its ``config.json``), or a map alone.

A results folder holds no search trace, so each frame's rounds are replanned: the same
planner over the same map, around the previous localized position, with the run's search
settings; the workers of each part come from the frame log's ``workers`` column. What the
replanning cannot know (the retrieval shortlist of large rounds) is not shown, and the
keypoints are extracted again, without the inliers; the recording says so in its ``notes``.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
import rerun as rr

from cloudvslam.config import FeatureSettings, SearchSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets import Dataset, FrameSelection, open_dataset
from cloudvslam.errors import CloudVslamError, ConfigError, DatasetError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.results import (
    CONFIG_FILE,
    FRAME_LOG_FILE,
    METRICS_FILE,
    TRAJECTORY_SECTION,
    read_frame_log,
    read_json,
)
from cloudvslam.search.plane import GroundPlane
from cloudvslam.search.planner import SearchPlanner
from cloudvslam.types import Frame, LocalizationResult, SearchTask, Stage, Status
from cloudvslam.viz.frames import FrameRecorder, FrameView, color_truth
from cloudvslam.viz.image_files import ImageFile, read_image_file
from cloudvslam.viz.recording import EntityLayout, log_map
from cloudvslam.viz.trace import PartTrace, RoundTrace

T = TypeVar("T")

NOTES_ENTITY = "notes"
_STAGE_LETTERS = {
    stage.value[0]: stage for stage in (Stage.NEIGHBOURHOOD, Stage.EXPANDED, Stage.FULL)
}


@dataclass
class RunInputs:
    """What a results folder names: its frames, map, settings, and what could be opened."""

    log: list[LocalizationResult]
    search: SearchSettings
    use_prior: bool
    dataset: Dataset | None = None
    selection: FrameSelection = field(default_factory=FrameSelection)
    landmark_map: LandmarkMap | None = None
    extractor: FeatureExtractor | None = None
    notes: list[str] = field(default_factory=list)


def record_map(stream: rr.RecordingStream, database_path: Path) -> LandmarkMap:
    """Log a map (landmark points, keyframe frusta, keyframes in the ground plane).

    Raises:
        DatabaseError: If the file is missing, corrupt or of another version.
    """
    landmark_map = LandmarkMap.load(Path(database_path))
    log_map(stream, landmark_map, GroundPlane.from_positions(landmark_map.positions_xyz))
    return landmark_map


def record_run(stream: rr.RecordingStream, run_dir: Path, robot: str = "robot") -> list[str]:
    """Log a results folder frame by frame; the notes on what it could not show.

    Raises:
        DatasetError: If the folder, its frame log or its config.json is missing or malformed.
    """
    run_dir = Path(run_dir)
    inputs = read_inputs(run_dir)
    to_color = color_from_written(run_dir)
    truth_of = {} if inputs.dataset is None else color_truth(inputs.dataset, inputs.selection)
    layout = EntityLayout(robot)
    if inputs.landmark_map is not None:
        recorder = FrameRecorder.with_map(
            stream, layout, inputs.landmark_map, inputs.search.plane, truth_of
        )
        planner = _planner(inputs.landmark_map, recorder.plane, inputs.search)
    else:
        positions = np.array([pose[:3, 3] for pose in truth_of.values()]).reshape(-1, 3)
        recorder = FrameRecorder(
            stream, layout, GroundPlane.from_positions(positions), None, truth_of
        )
        planner = None
    prior: np.ndarray | None = None
    for written in inputs.log:
        result = to_color(written)
        rounds = (
            replan_rounds(planner, result, prior if inputs.use_prior else None, inputs.search)
            if planner is not None
            else []
        )
        frame = _frame(inputs.dataset, result)
        view = FrameView(result, frame, rounds, _keypoints(inputs.extractor, frame))
        view.image_file = _image_file(inputs.dataset, frame, recorder.image_mode)
        recorder.record(view)
        if result.status is Status.OK and result.world_from_cam is not None:
            prior = result.world_from_cam[:3, 3]
    recorder.finish()
    notes = [
        *inputs.notes,
        "search rounds replanned from the map and the run's settings "
        "(the retrieval shortlist is not replayed); keypoints extracted again, inliers unknown",
    ]
    stream.log(NOTES_ENTITY, rr.TextDocument("\n".join(f"- {note}" for note in notes)), static=True)
    return notes


def read_inputs(run_dir: Path) -> RunInputs:
    """The frame log and settings of a results folder, and its dataset and map where they
    are still where the run found them.

    Raises:
        DatasetError: If the frame log or config.json is missing or malformed.
    """
    if not (run_dir / FRAME_LOG_FILE).is_file():
        raise DatasetError(f"{run_dir}: not a results folder (no {FRAME_LOG_FILE})")
    log = read_frame_log(run_dir / FRAME_LOG_FILE)
    config = read_json(run_dir / CONFIG_FILE)
    run = config.get("run") or {}
    try:
        search = SearchSettings.model_validate(config.get("search") or {})
        features = FeatureSettings.model_validate(run["features"]) if run.get("features") else None
        selection = FrameSelection.parse(run.get("frames") or "")
    except (ValueError, ConfigError) as error:
        raise DatasetError(
            f"{run_dir / CONFIG_FILE}: malformed settings ({str(error)[:200]})"
        ) from None
    inputs = RunInputs(log, search, bool(run.get("use_prior", True)), selection=selection)
    inputs.dataset = _open_named(run.get("dataset"), "dataset", inputs.notes, open_dataset)
    inputs.landmark_map = _open_named(run.get("database"), "map", inputs.notes, LandmarkMap.load)
    if features is not None and inputs.dataset is not None:
        inputs.extractor = FeatureExtractor.from_settings(features)
    return inputs


def _open_named(
    name: str | None, what: str, notes: list[str], opener: Callable[[Path], T]
) -> T | None:
    """``opener(path)``, or None with a note where the path is gone or unreadable (the run
    goes on without it: the frame log alone can be shown)."""
    if not name:
        notes.append(f"the run names no {what}")
        return None
    try:
        return opener(Path(name))
    except (CloudVslamError, OSError, sqlite3.Error) as error:
        notes.append(f"{what} not shown: {error}")
    return None


def color_from_written(run_dir: Path) -> Callable[[LocalizationResult], LocalizationResult]:
    """A function from a frame-log row (poses in the run's written convention) to the same
    result with the colour camera's pose (the map's convention)."""
    metrics = read_json(run_dir / METRICS_FILE) if (run_dir / METRICS_FILE).is_file() else {}
    section = metrics.get(TRAJECTORY_SECTION) or {}
    transform = section.get("color_from_depth") if isinstance(section, dict) else None
    if section.get("camera") != "depth" or transform is None:
        return lambda result: result
    depth_from_color = np.linalg.inv(np.array(transform, dtype=np.float64))

    def convert(result: LocalizationResult) -> LocalizationResult:
        if result.world_from_cam is not None:
            result.world_from_cam = result.world_from_cam @ depth_from_color
        return result

    return convert


def _planner(
    landmark_map: LandmarkMap, plane: GroundPlane, search: SearchSettings
) -> SearchPlanner:
    return SearchPlanner(landmark_map.ids, landmark_map.positions_xyz, plane, search.grid)


def _frame(dataset: Dataset | None, result: LocalizationResult) -> Frame | None:
    if dataset is None or result.status is Status.DROPPED:
        return None
    try:
        return dataset.load_frame(result.frame_index, with_depth=False)
    except (FrameError, IndexError):
        return None


def _image_file(dataset: Dataset | None, frame: Frame | None, image_mode: str) -> ImageFile | None:
    """The frame's file, to be shown as it is (as the live logger does), unless its camera
    has distortion and images are shown undistorted (``image_mode``): then the frame decoded
    here is undistorted (not decoded again)."""
    if dataset is None or frame is None:
        return None
    if frame.camera.has_distortion and image_mode != "raw":
        return None
    return read_image_file(dataset, frame.index)


def _keypoints(extractor: FeatureExtractor | None, frame: Frame | None) -> np.ndarray | None:
    if extractor is None or frame is None:
        return None
    try:
        return extractor.extract(frame.color_bgr, camera=frame.camera).keypoints_uv
    except FrameError:
        return None


def replan_rounds(
    planner: SearchPlanner,
    result: LocalizationResult,
    prior_xyz: np.ndarray | None,
    search: SearchSettings,
) -> list[RoundTrace]:
    """The rounds a frame's search ran, planned again as ``FrameSearch.run`` plans them:
    squares around the prior growing after each failure, then the whole database; as many
    as the frame log counts, with the workers its ``workers`` column names."""
    answers = _parse_workers(result.workers)
    has_full = any(stage is Stage.FULL for stage, _, _ in answers)
    searched: set[int] = set()
    rounds: list[RoundTrace] = []
    if prior_xyz is not None:
        count = result.rounds - has_full
        rounds = _replan_squares(planner, result, prior_xyz, search, count, answers, searched)
    if has_full or result.rounds > len(rounds):
        tasks = planner.whole(search.full_parts, exclude=searched)
        if tasks:
            rounds.append(
                _round(result, len(rounds), Stage.FULL, tasks, None, None, planner.grid, answers)
            )
    return rounds


def _replan_squares(
    planner: SearchPlanner,
    result: LocalizationResult,
    prior_xyz: np.ndarray,
    search: SearchSettings,
    count: int,
    answers: list[tuple[Stage, int, str]],
    searched: set[int],
) -> list[RoundTrace]:
    """Up to ``count`` neighbourhood rounds (empty squares are skipped, as the search skips
    them); the landmarks they hold are added to ``searched``."""
    rounds: list[RoundTrace] = []
    radius = search.radius_m
    center = planner.plane.project(prior_xyz)
    for attempt in range(search.max_failures if count > 0 else 0):
        tasks = planner.neighbourhood(prior_xyz, radius, exclude=searched)
        if tasks:
            stage = Stage.NEIGHBOURHOOD if attempt == 0 else Stage.EXPANDED
            rounds.append(
                _round(result, len(rounds), stage, tasks, center, radius, planner.grid, answers)
            )
            searched.update(landmark for task in tasks for landmark in task.landmark_ids)
            if len(rounds) == count:
                break
        radius *= search.growth
    return rounds


Answers = list[tuple[Stage, int, str]]  # (stage, part, worker@node) of the frame log's tokens


def _round(
    result: LocalizationResult,
    number: int,
    stage: Stage,
    tasks: list[SearchTask],
    center_uv: np.ndarray | None,
    radius_m: float | None,
    grid: int,
    answers: Answers,
) -> RoundTrace:
    """A replanned round, each part with the worker the log names for it (consumed)."""
    parts = []
    for task in tasks:
        worker = _take_worker(answers, stage, task.part)
        parts.append(
            PartTrace(
                task.part, task.landmark_ids, worker, 0, None, None if worker else "no answer"
            )
        )
    return RoundTrace(
        frame_index=result.frame_index,
        number=number,
        stage=stage,
        center_uv=center_uv,
        radius_m=radius_m,
        grid=grid,
        parts=tuple(parts),
        best_landmark_id=result.best_landmark_id,
        best_inliers=result.inliers,
        inlier_query_indices=None,
        keypoints_uv=None,
    )


def _parse_workers(text: str) -> list[tuple[Stage, int, str]]:
    """The log's ``<stage letter><part>:<worker>@<node>`` tokens as (stage, part, worker@node)."""
    answers = []
    for token in text.split():
        head, _, worker = token.partition(":")
        stage = _STAGE_LETTERS.get(head[:1])
        if stage is not None and head[1:].isdigit():
            answers.append((stage, int(head[1:]), worker))
    return answers


def _take_worker(answers: list[tuple[Stage, int, str]], stage: Stage, part: int) -> str:
    for index, (answered_stage, answered_part, worker) in enumerate(answers):
        if answered_stage is stage and answered_part == part:
            del answers[index]
            return worker
    return ""
