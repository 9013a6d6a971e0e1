"""Several robots served by one cluster and one map at once (the paper's Fig. 1).

``cloudvslam fleet --robots robots.toml`` replays several datasets (or frame ranges) as
concurrent robots: each has its own camera (optionally a smaller one: images downscaled and
intrinsics scaled to match), its own playback rate and deadline, its own localizer (its own
prior) and its own results folder; all share one backend, whose round engine keeps their rounds
apart. The robots file::

    [[robot]]
    name = "kinect"
    dataset = "../shared/datasets/7scenes_redkitchen"
    frames = "500:800"

    [[robot]]
    name = "small-camera"
    dataset = "../shared/datasets/7scenes_redkitchen"
    frames = "500:800"
    scale = 0.5          # a 320 x 240 camera: images resized, intrinsics scaled
    rate = 1.0
"""

from __future__ import annotations

import threading
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast

import cv2
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from cloudvslam.assembly import load_map, make_localizer, started_backend
from cloudvslam.backends.base import deadline_for
from cloudvslam.config import LocalizationConfig
from cloudvslam.database.interrupts import Interrupted
from cloudvslam.datasets import Dataset, FrameSelection, open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.evaluation import Evaluation
from cloudvslam.features import FeatureExtractor
from cloudvslam.map_alignment import map_pose_source
from cloudvslam.outputs import FLEET, output_folder, write_marker
from cloudvslam.pipeline import evaluate_record, frame_period_s
from cloudvslam.playback import RunRecord, run_sequence
from cloudvslam.results import write_run
from cloudvslam.search.frame_search import SearchTrace
from cloudvslam.types import Frame, LocalizationResult, PoseSource


class RobotSpec(BaseModel):
    """One robot of a fleet."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="names its results folder")
    dataset: Path = Field(description="what its camera sees")
    frames: str | None = Field(None, description="frame range START:STOP[:STEP]")
    scale: float = Field(1.0, gt=0.0, le=1.0, description="camera downscale (intrinsics too)")
    rate: float = Field(1.0, gt=0.0, description="playback speed factor")
    realtime: bool = Field(True, description="frames at their recorded times, with drops")
    deadline_ms: float | None = Field(None, gt=0.0, description="search deadline per frame")


def read_robots(path: Path) -> list[RobotSpec]:
    """The ``[[robot]]`` tables of a robots file (relative dataset paths: from its folder).

    Raises:
        ConfigError: If the file is missing, not TOML, or a robot entry is invalid.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the robots file ({error})") from None
    unknown = set(data) - {"robot"}
    if unknown:
        raise ConfigError(f"{path}: unknown section {sorted(unknown)[0]!r}; expected [[robot]]")
    entries = data.get("robot", [])
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: no [[robot]] entries")
    robots = []
    for number, entry in enumerate(entries, start=1):
        try:
            robot = RobotSpec.model_validate(entry)
        except ValidationError as error:
            problems = "; ".join(
                f"{'.'.join(str(part) for part in item['loc'])}: {item['msg']}"
                for item in error.errors()
            )
            raise ConfigError(f"{path}: robot {number}: {problems}") from None
        if not robot.dataset.is_absolute():
            robot.dataset = path.parent / robot.dataset
        robots.append(robot)
    names = [robot.name for robot in robots]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: robot names must differ ({', '.join(names)})")
    return robots


class ScaledCamera:
    """A dataset seen through a smaller camera: images resized by ``scale``, intrinsics
    scaled to match (``Camera.scaled``)."""

    def __init__(self, dataset: Dataset, scale: float) -> None:
        self._dataset, self._scale = dataset, scale
        self.path, self.format_name = dataset.path, dataset.format_name
        self.has_depth = dataset.has_depth
        self.camera = dataset.camera.scaled(scale)
        self.rig = dataset.rig.with_color(self.camera)

    def __len__(self) -> int:
        return len(self._dataset)

    def timestamp_ns(self, index: int) -> int:
        return self._dataset.timestamp_ns(index)

    def ground_truth(self, index: int):
        return self._dataset.ground_truth(index)

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        frame = self._dataset.load_frame(index, with_depth=with_depth)
        size = (self.camera.width, self.camera.height)
        frame.color_bgr = cv2.resize(frame.color_bgr, size, interpolation=cv2.INTER_AREA)
        if frame.depth_m is not None:
            frame.depth_m = cv2.resize(frame.depth_m, size, interpolation=cv2.INTER_NEAREST)
        frame.camera = self.camera
        frame.color_jpeg = None
        return frame


class RobotWatch(Protocol):
    """What watches one robot's run (the viewer's logger, ``viz.live.LiveLogger``)."""

    @property
    def search_recorder(self) -> SearchTrace:
        """Told about every round of the robot's search."""
        ...

    def progress(self, done: int, total: int, result: LocalizationResult) -> None:
        """Told about every frame's result (a ``FrameProgress``)."""
        ...


# Given a robot's name, the dataset it plays (as its camera sees it) and its frames, before
# any robot starts: what watches its run.
WatchRobot = Callable[[str, Dataset, FrameSelection], RobotWatch]


@dataclass
class RobotRun:
    robot: RobotSpec
    record: RunRecord
    evaluation: Evaluation | None  # None: the robot's dataset has no ground truth


def run_fleet(
    robots: list[RobotSpec],
    database_path: Path,
    config: LocalizationConfig,
    out: Path,
    force: bool = False,
    watch: WatchRobot | None = None,
) -> list[RobotRun]:
    """Localize every robot's frames at once against one map and one backend.

    Args:
        watch: Gives each robot's watcher (the viewer), told about its rounds and results.

    Returns:
        Each robot's run, in the order of ``robots``; results folders ``out/<name>/``.

    Raises:
        ConfigError, DatasetError, DatabaseError, BackendError: Before any robot starts.
    """
    datasets: dict[str, Dataset] = {}
    selections: dict[str, FrameSelection] = {}
    for robot in robots:  # every input is checked before any robot starts
        dataset = open_dataset(robot.dataset)
        if robot.scale != 1.0:  # the protocol, for a smaller camera
            dataset = cast(Dataset, ScaledCamera(dataset, robot.scale))
        datasets[robot.name] = dataset
        selections[robot.name] = _selection(robot.frames)
        if not selections[robot.name].indices(len(dataset)):
            raise ConfigError(f"robot {robot.name}: frames {robot.frames} select no frame")
    watches = {
        robot.name: watch(robot.name, datasets[robot.name], selections[robot.name])
        for robot in robots
        if watch is not None
    }
    loaded = load_map(database_path)
    slam_map = map_pose_source(database_path) == "slam"
    runs: dict[str, RobotRun] = {}
    failures: list[BaseException] = []
    stop = threading.Event()  # Ctrl-C or SIGTERM: every robot stops, keeping what it finished
    inputs = (database_path, *(robot.dataset for robot in robots))
    with (
        output_folder(out, force, FLEET, inputs) as staging,
        started_backend(config, database_path, loaded) as backend,
    ):
        finished = {robot.name: threading.Event() for robot in robots}

        def drive(robot: RobotSpec) -> None:
            try:
                dataset, selection = datasets[robot.name], selections[robot.name]
                extractor = FeatureExtractor.from_settings(loaded.feature_settings)
                localizer = make_localizer(loaded, config, backend, extractor)
                watcher = watches.get(robot.name)
                if watcher is not None:
                    localizer.search.trace = watcher.search_recorder
                record = run_sequence(
                    dataset,
                    localizer,
                    selection,
                    realtime=robot.realtime,
                    rate=robot.rate,
                    deadline_s=_deadline_s(robot, backend.networked, dataset, selection),
                    with_depth=localizer.pose_mode is PoseSource.RGBD,  # as localize
                    stop=stop,
                    progress=None if watcher is None else watcher.progress,
                )
                runs[robot.name] = _finished_robot(
                    robot,
                    dataset,
                    selection,
                    record,
                    config,
                    len(robots),
                    database_path if slam_map else None,
                    staging,
                )
            except BaseException as error:  # reported after every robot has stopped
                failures.append(error)
            finally:
                finished[robot.name].set()

        threads = [
            threading.Thread(target=drive, args=(robot,), name=f"robot-{robot.name}")
            for robot in robots
        ]
        for thread in threads:
            thread.start()
        interrupted = _wait_or_stop(list(finished.values()), stop)
        for thread in threads:
            thread.join()
        if failures:
            raise failures[0]
        if interrupted is not None:
            write_marker(staging, FLEET, partial=True)
    if interrupted is not None:
        done = sum(len(run.record.results) for run in runs.values())
        selected = sum(run.record.selected or 0 for run in runs.values())
        raise Interrupted(
            f"interrupted after {done} of {selected} frames of {len(robots)} robots; "
            f"partial results in {out}",
            interrupted,
        )
    return [runs[robot.name] for robot in robots]


def _deadline_s(
    robot: RobotSpec, networked: bool, dataset: Dataset, selection: FrameSelection
) -> float | None:
    if robot.deadline_ms is not None:
        return robot.deadline_ms / 1e3
    return deadline_for(networked, robot.realtime, frame_period_s(dataset, selection) / robot.rate)


def _finished_robot(
    robot: RobotSpec,
    dataset: Dataset,
    selection: FrameSelection,
    record: RunRecord,
    config: LocalizationConfig,
    fleet_size: int,
    slam_map: Path | None,
    staging: Path,
) -> RobotRun:
    """A robot's evaluation (``pipeline.evaluate_record``, as localize) and results."""
    evaluation, alignment = evaluate_record(dataset, selection, record, slam_map)
    settings = config.model_dump(mode="json")
    settings["run"] = {"robot": robot.model_dump(mode="json"), "fleet": fleet_size}
    metrics = {
        "evaluation": None if evaluation is None else evaluation.to_dict(),
        "map_alignment": None if alignment is None else alignment.to_dict(),
        "run": {
            "wall_s": record.wall_s,
            "processed": record.processed,
            "partial": None
            if record.interrupted is None
            else {"frames": len(record.results), "of": record.selected},
        },
    }
    write_run(staging / robot.name, record.results, settings, metrics, dataset.rig)
    return RobotRun(robot, record, evaluation)


def _wait_or_stop(
    finished: list[threading.Event], stop: threading.Event
) -> KeyboardInterrupt | None:
    """Wait until every robot has finished (its results written); on Ctrl-C (or SIGTERM) tell
    them to stop and wait again.

    It waits on events, not on ``Thread.join``: Python 3.11's join, interrupted by Ctrl-C
    while the thread runs, marks that thread stopped (threading's bpo-45274 handling releases
    the lock the live thread holds), so a second join returns at once, before the robot has
    written its results."""
    try:
        for event in finished:
            event.wait()
        return None
    except KeyboardInterrupt as interrupt:
        stop.set()
        for event in finished:
            event.wait()
        return interrupt


def _selection(frames: str | None) -> FrameSelection:
    try:
        return FrameSelection.parse(frames)
    except ValueError as error:
        raise ConfigError(f"frames: {error}") from None
