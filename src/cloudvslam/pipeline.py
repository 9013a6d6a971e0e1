"""The library functions behind the CLI commands: localize a dataset, evaluate a run.

``localize_dataset`` is a pipeline of named steps: open the inputs, start (and warm) the
backend, run the sequence, evaluate, write the results folder and its plot.
"""

from __future__ import annotations

import contextlib
import logging
import platform
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cloudvslam import __version__
from cloudvslam.assembly import (
    check_query_camera,
    load_map,
    make_localizer,
    map_camera,
    started_backend,
)
from cloudvslam.backends.base import deadline_for
from cloudvslam.config import LocalizationConfig
from cloudvslam.database.interrupts import Interrupted, is_termination
from cloudvslam.datasets import (
    Dataset,
    FrameSelection,
    Intrinsics,
    detect_format,
    open_dataset,
)
from cloudvslam.datasets.tum import read_trajectory
from cloudvslam.errors import ConfigError, DatasetError
from cloudvslam.evaluation import Evaluation, evaluate
from cloudvslam.geometry import pose_errors
from cloudvslam.map_alignment import (
    MapAlignment,
    map_pose_source,
    slam_map_alignment,
    truth_in_map_frame,
)
from cloudvslam.outputs import RESULTS, check_output, output_folder, write_marker
from cloudvslam.pipelining import PipelinedProcessor
from cloudvslam.playback import (
    FrameProcessor,
    FrameProgress,
    LocalProcessor,
    RunRecord,
    Waker,
    run_sequence,
)
from cloudvslam.plots import plot_trajectories
from cloudvslam.remote.masters import make_cloud_master, wants_cloud_master
from cloudvslam.results import (
    CONFIG_FILE,
    PLOT_FILE,
    localized_trajectory,
    poses_in_convention,
    read_json,
    read_run,
    write_run,
)
from cloudvslam.search.frame_search import SearchTrace
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import PoseSource, Status

logger = logging.getLogger(__name__)


@dataclass
class LocalizationRun:
    record: RunRecord
    evaluation: Evaluation | None  # None: the dataset has no ground truth to compare with
    out: Path
    plot: Path | None
    config: dict
    metrics: dict  # metrics.json: the evaluation (if any) and the run's counts and times


def ground_truth_of(
    dataset: Dataset, selection: FrameSelection | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps and ``world_from_cam`` of the selected frames that have ground truth."""
    stamps, poses = [], []
    for index in (selection or FrameSelection()).indices(len(dataset)):
        pose = dataset.ground_truth(index)
        if pose is not None:
            stamps.append(dataset.timestamp_ns(index))
            poses.append(pose)
    return np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)


def frame_period_s(dataset: Dataset, selection: FrameSelection | None = None) -> float:
    """Median time between the selected frames, in seconds (0 for fewer than two frames)."""
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    if len(indices) < 2:
        return 0.0
    stamps = np.array([dataset.timestamp_ns(index) for index in indices], dtype=np.int64)
    return float(np.median(np.diff(stamps))) / 1e9


@dataclass
class RunTarget:
    """Where a run's frames go, and what the results folder needs to know about it."""

    processor: FrameProcessor
    networked: bool
    pose_mode: str
    landmark_positions: np.ndarray  # (L, 3), for the plot; empty when the map is elsewhere
    feature_settings: dict
    describe: Callable[[], dict]
    ready_s: float = 0.0  # from the start to ready (map loaded, workers live and warmed)


@contextlib.contextmanager
def started_target(
    config: LocalizationConfig,
    database_path: Path | None,
    waker: Waker,
    search_trace: SearchTrace | None = None,
) -> Iterator[RunTarget]:
    """A localizer here over the configured backend, or a master in the cloud (``remote``,
    or ``ray`` with ``extract_on = cloud``) to which this process only sends frames.

    Playback starts only once the target is ready, so that start-up (loading the map,
    starting and warming the workers) is reported as ``ready_s``, never as dropped frames."""
    started = time.perf_counter()
    if wants_cloud_master(config):
        master, feature_settings = make_cloud_master(config, database_path, waker)
        try:
            yield RunTarget(
                master,
                networked=True,
                pose_mode=str(master.welcome.get("pose_mode", "")),
                landmark_positions=np.zeros((0, 3)),
                feature_settings=feature_settings,
                describe=master.describe,
                ready_s=time.perf_counter() - started,
            )
        finally:
            master.close()
        return
    if database_path is None:
        raise ConfigError(f"the {config.backend.name} backend needs --db")
    loaded = load_map(database_path)
    with contextlib.ExitStack() as stack:
        backend = stack.enter_context(started_backend(config, database_path, loaded))
        localizer = make_localizer(loaded, config, backend)
        localizer.search.trace = search_trace
        processor: LocalProcessor | PipelinedProcessor = (
            PipelinedProcessor(localizer, waker)
            if config.playback.pipeline
            else LocalProcessor(localizer)
        )
        try:
            yield RunTarget(
                processor,
                networked=backend.networked,
                pose_mode=localizer.pose_mode.value,
                landmark_positions=loaded.landmark_map.positions_xyz,
                feature_settings=loaded.feature_settings.model_dump(),
                describe=backend.describe,
                ready_s=time.perf_counter() - started,
            )
        finally:
            processor.close()


def localize_dataset(
    dataset_path: Path,
    database_path: Path | None,
    out: Path,
    config: LocalizationConfig,
    selection: FrameSelection | None = None,
    intrinsics: Intrinsics | None = None,
    use_prior: bool = True,
    progress: FrameProgress | None = None,
    camera_socket: Path | None = None,
    force: bool = False,
    open_options: dict[str, Any] | None = None,
    any_camera: bool = False,
    search_trace: SearchTrace | None = None,
) -> LocalizationRun:
    """Localize the selected frames of a dataset and write the results folder.

    Args:
        dataset_path: The query frames (and their ground truth, for the evaluation).
        database_path: The map (not needed with a remote master).
        camera_socket: Frames come from a camera process there (``cloudvslam camera``)
            instead of this process reading the dataset.
        force: Replace an existing results folder (one cloudvslam wrote).
        open_options: More ``open_dataset`` arguments (``rig``, ``bag``).
        any_camera: Localize even if the dataset's camera does not fit the map's
            (``assembly.check_query_camera``).
        search_trace: Told about every search round (the viewer's recorder); a master in the
            cloud searches elsewhere and tells it nothing.

    Raises:
        DatasetError, DatabaseError, ConfigError, BackendError: On bad input or a backend that
            cannot start. Bad single frames do not raise; they get a status in the log.
    """
    inputs = (dataset_path, database_path, camera_socket)
    check_output(out, force, RESULTS, inputs)  # before any work
    dataset = open_dataset(dataset_path, intrinsics, **(open_options or {}))
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    if not indices:
        raise ConfigError(f"{dataset_path}: the selection {selection} holds no frame")
    reference = None if database_path is None or any_camera else map_camera(database_path)
    if reference is not None:
        check_query_camera(dataset.rig.color, reference, dataset_path, database_path)
    playback = config.playback
    waker = Waker()
    with started_target(config, database_path, waker, search_trace) as target:
        deadline_s = (
            config.backend.deadline_ms / 1e3
            if config.backend.deadline_ms is not None
            else deadline_for(
                target.networked,
                playback.realtime,
                frame_period_s(dataset, selection) / playback.rate,
            )
        )
        feed = None
        if camera_socket is not None:
            from cloudvslam.camera import CameraFeed

            feed = CameraFeed(camera_socket, waker)
        record = run_sequence(
            dataset,
            target.processor,
            selection,
            realtime=playback.realtime or feed is not None,
            rate=playback.rate,
            deadline_s=deadline_s,
            use_prior=use_prior,
            progress=progress,
            waker=waker,
            feed=feed,
            with_jpeg=config.backend.extract_on == "cloud" and config.backend.image_codec == "jpeg",
            with_depth=target.pose_mode == PoseSource.RGBD.value,
        )
        description = target.describe()
    # Estimates are colour-camera poses; the ground truth and the files are in the dataset's
    # convention (7-Scenes: the depth camera), so the estimates are converted through its rig.
    truth_ns, truth_poses = ground_truth_of(dataset, selection)  # for the plot
    map_poses = None if database_path is None else map_pose_source(database_path)
    evaluation, alignment = evaluate_record(
        dataset, selection, record, database_path if map_poses == "slam" else None
    )
    # config.json: the settings sections, loadable again with --config, and the run's metadata.
    effective = config.model_dump(mode="json")
    effective["run"] = {
        "cloudvslam": __version__,
        "python": platform.python_version(),
        "dataset": str(dataset_path),
        "dataset_format": dataset.format_name,
        "frames": str(selection or FrameSelection()),
        "database": None if database_path is None else str(database_path),
        "map_poses": map_poses,  # where the map's keyframe poses came from: gt, slam, tf
        "camera": None if camera_socket is None else str(camera_socket),
        "features": target.feature_settings,
        "pose_mode": target.pose_mode,
        "use_prior": use_prior,
        "deadline_ms": None if deadline_s is None else deadline_s * 1e3,
        "backend": description,
    }
    metrics = {
        "evaluation": None if evaluation is None else evaluation.to_dict(),
        "map_alignment": None if alignment is None else alignment.to_dict(),
        "run": {
            "statuses": dict(Counter(result.status.value for result in record.results)),
            "ready_s": target.ready_s,
            "wall_s": record.wall_s,
            "throughput_hz": record.throughput_hz,
            "processed": record.processed,
            # This process's CPU while frames ran (on a robot: what the robot computed).
            "cpu_s": record.cpu_s,
            "cpu_ms_per_processed_frame": record.cpu_s * 1e3 / max(1, record.processed),
            "partial": _partial_fields(record),
        },
    }
    with output_folder(out, force, RESULTS, inputs) as staging:
        if record.interrupted is not None:
            write_marker(staging, RESULTS, partial=True)
        write_run(staging, record.results, effective, metrics, dataset.rig)
        plot_run(
            staging / PLOT_FILE,
            target.landmark_positions,
            record,
            truth_ns,
            truth_in_map_frame(truth_poses, dataset.rig, alignment),
            title=f"{dataset_path} ({target.pose_mode})",
        )
    if record.interrupted is not None:
        raise Interrupted(
            f"interrupted after {len(record.results)} of {record.selected} frames; "
            f"partial results in {out}",
            record.interrupted,
        )
    return LocalizationRun(record, evaluation, out, out / PLOT_FILE, effective, metrics)


def evaluate_record(
    dataset: Dataset,
    selection: FrameSelection | None,
    record: RunRecord,
    slam_map: Path | None = None,
) -> tuple[Evaluation | None, MapAlignment | None]:
    """A run's evaluation against its dataset's ground truth (None without one: a robot's own
    recording), and the alignment it was scored after: a SLAM map's poses (``slam_map``, its
    database) are in the map's own frame, so they are scored after the map's alignment onto
    the ground truth (fitted on its keyframes, never on these queries), and say so."""
    truth_ns, truth_poses = ground_truth_of(dataset, selection)
    if not len(truth_ns) or not record.results:
        return None, None
    alignment = None if slam_map is None else slam_map_alignment(slam_map, dataset)
    stamps, poses = localized_trajectory(record.results, dataset.rig)
    evaluation = evaluate(
        stamps,
        poses,
        truth_ns,
        truth_poses,
        record.results,
        record.wall_s,
        alignment=None if alignment is None else alignment.truth_from_map,
    )
    return evaluation, alignment


def _partial_fields(record: RunRecord) -> dict | None:
    """metrics.json's ``run.partial``: None for a whole run; for one that Ctrl-C or SIGTERM
    stopped, the frames it finished of those selected, and the signal."""
    if record.interrupted is None:
        return None
    return {
        "frames": len(record.results),
        "of": record.selected,
        "signal": "SIGTERM" if is_termination(record.interrupted) else "SIGINT",
    }


def plot_run(
    path: Path,
    landmark_positions: np.ndarray,
    record: RunRecord,
    truth_ns: np.ndarray,
    truth_poses: np.ndarray,
    title: str = "",
) -> Path:
    """The top-down plot of a run: landmarks (if known), ground truth, estimates, lost frames;
    ``truth_poses`` are the colour camera's in the map's frame (``truth_in_map_frame``)."""
    reference = landmark_positions if len(landmark_positions) else truth_poses[:, :3, 3]
    plane = GroundPlane.from_positions(reference)
    truth_of = {int(stamp): pose for stamp, pose in zip(truth_ns, truth_poses, strict=True)}
    estimates, errors, lost = [], [], []
    for result in record.results:
        truth = truth_of.get(result.timestamp_ns)
        if result.status is Status.OK and result.world_from_cam is not None:
            estimates.append(result.world_from_cam[:3, 3])
            errors.append(
                pose_errors(result.world_from_cam, truth)[0] if truth is not None else np.nan
            )
        elif result.status is Status.LOST and truth is not None:
            lost.append(truth[:3, 3])
    error_array = np.array(errors)
    return plot_trajectories(
        path,
        plane,
        landmark_positions,
        truth_poses[:, :3, 3] if len(truth_poses) else None,
        np.array(estimates).reshape(-1, 3),
        error_array if np.all(np.isfinite(error_array)) else None,
        np.array(lost).reshape(-1, 3),
        title=title,
    )


def evaluate_path(
    run_path: Path,
    truth_path: Path,
    intrinsics: Intrinsics | None = None,
    align: bool = False,
    align_on: str = "positions",
) -> Evaluation:
    """Evaluate a results folder or TUM trajectory against a dataset or a ground-truth file;
    ``align`` scores every error after one rigid fit of the estimate onto the ground truth,
    fitted on ``align_on`` (``evaluation.ALIGNMENT_FITS``).

    Raises:
        DatasetError: If either path is missing or malformed.
    """
    stamps, poses, log, metrics = read_run(run_path)
    truth_path = Path(truth_path)
    if not truth_path.exists():
        raise DatasetError(f"{truth_path}: no such dataset or ground-truth file")
    alignment = None
    if truth_path.is_dir() or _is_dataset(truth_path):
        truth = open_dataset(truth_path, intrinsics)
        truth_ns, truth_poses = ground_truth_of(truth)
        poses = poses_in_convention(poses, metrics, truth.rig, run_path)
        if not align:
            alignment = _slam_map_alignment_of_run(run_path, truth)
    else:
        truth_ns, truth_poses = read_trajectory(truth_path)
    wall_s = metrics.get("run", {}).get("wall_s")
    return evaluate(
        stamps,
        poses,
        truth_ns,
        truth_poses,
        log,
        wall_s,
        align=align,
        align_on=align_on,
        alignment=None if alignment is None else alignment.truth_from_map,
    )


def _slam_map_alignment_of_run(run_path: Path, truth: Dataset) -> MapAlignment | None:
    """The alignment of a run's SLAM map onto ``truth`` (None for a run on a map in the
    dataset's frame, or a run that did not record its map).

    Raises:
        DatasetError: If the run's map was built by SLAM but is not there to align with.
    """
    config = read_json(run_path / CONFIG_FILE) if (run_path / CONFIG_FILE).is_file() else {}
    run = config.get("run")
    if not isinstance(run, dict) or run.get("map_poses") != "slam":
        return None
    database = Path(str(run.get("database")))
    if not database.is_file():
        raise DatasetError(
            f"{run_path}: its map {database} was built by SLAM, in a frame of its own, and is "
            "not there to align with the ground truth; pass --align (a fit on the run itself)"
        )
    return slam_map_alignment(database, truth)


def _is_dataset(path: Path) -> bool:
    """Whether a file is a dataset (a bag) rather than a trajectory."""
    try:
        detect_format(path)
    except DatasetError:
        return False
    return True
