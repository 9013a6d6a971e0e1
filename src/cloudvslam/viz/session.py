"""A run's viewer from start to end: ``--viz rrd`` (``recording.rrd`` in the results folder)
or ``--viz live`` (the web viewer served on this machine while the run goes on); for one robot
(``start_viz``; a ROS node, ``start_node_viz``) or a fleet (``FleetViz``: one recording, one
entity tree per robot).

The recording is written next to the results folder while the run writes that folder, and
moved into it at the end (the folder is staged and replaced as a whole by the run).
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets import Dataset, FrameSelection, Intrinsics, open_dataset
from cloudvslam.search.plane import GroundPlane
from cloudvslam.viz import check_mode
from cloudvslam.viz.frames import FrameRecorder, color_truth
from cloudvslam.viz.live import APPLICATION_ID, LiveLogger, open_file_stream, serve_live
from cloudvslam.viz.recording import EntityLayout, log_map

RECORDING_FILE = "recording.rrd"


@dataclass
class VizSession:
    """A run's live loggers (one per robot) and where its recording goes.

    Attributes:
        stream: The recording.
        loggers: One per robot: give ``logger.progress`` to its run and
            ``logger.search_recorder`` to its ``FrameSearch`` (``localizer.search.trace``).
        staged: The ``.rrd`` being written (``rrd`` mode), moved into the results at ``close``.
        url: The web viewer's address (``live`` mode).
    """

    stream: rr.RecordingStream
    loggers: list[LiveLogger] = field(default_factory=list)
    staged: Path | None = None
    url: str | None = None

    @property
    def logger(self) -> LiveLogger:
        """The logger of a run of one robot."""
        return self.loggers[0]

    def close(self, results_folder: Path | None = None) -> Path | None:
        """Log what is left and close the recording; the ``.rrd``'s place in the results
        folder (``rrd`` mode), else None. Without a results folder (the run failed) the staged
        recording is dropped. The live viewer is served until the process ends."""
        for logger in self.loggers:
            logger.close()
        if self.staged is None:
            return None
        self.stream.disconnect()  # the file's footer is written here
        if results_folder is None:
            shutil.rmtree(self.staged.parent, ignore_errors=True)
            return None
        target = Path(results_folder) / RECORDING_FILE
        shutil.move(self.staged, target)
        self.staged.parent.rmdir()
        return target


def start_viz(
    mode: str,
    out: Path,
    dataset_path: Path,
    database_path: Path | None,
    selection: FrameSelection | None = None,
    plane_mode: str = "pca",
    open_options: dict[str, Any] | None = None,
    intrinsics: Intrinsics | None = None,
    robot: str = "robot",
) -> VizSession:
    """Start the viewer of a run that writes ``out``.

    Args:
        mode: ``rrd`` or ``live``.
        plane_mode: The run's ``search.plane`` (the squares' plane).

    Raises:
        ConfigError: On an unknown mode. DatasetError, DatabaseError: On bad inputs.
    """
    check_mode(mode)
    dataset = open_dataset(dataset_path, intrinsics, **(open_options or {}))
    session = open_session(mode, out, (robot,))
    recorder = make_recorder(
        session.stream, EntityLayout(robot), dataset, database_path, selection, plane_mode
    )
    session.loggers.append(LiveLogger(recorder, dataset))
    return session


def start_node_viz(
    mode: str, out: Path | None, database_path: Path, plane_mode: str = "pca"
) -> VizSession:
    """Start the viewer of a ROS localizer node: the map, and the frames the node hands its
    logger (``LiveLogger.record``: a node has no dataset to read images from, nor ground
    truth). ``rrd`` stages ``recording.rrd`` next to the node's results folder ``out``.

    Raises:
        ConfigError: On an unknown mode, or ``rrd`` without a results folder.
        DatabaseError: If the map cannot be read.
    """
    check_mode(mode, out is not None)
    session = open_session(mode, out or Path("."), ("robot",))
    landmark_map = LandmarkMap.load(Path(database_path))
    recorder = FrameRecorder.with_map(
        session.stream, EntityLayout("robot"), landmark_map, plane_mode
    )
    session.loggers.append(LiveLogger(recorder))
    return session


def open_session(mode: str, out: Path, robots: tuple[str, ...]) -> VizSession:
    """A session without loggers yet: its recording staged next to ``out`` (``rrd``) or
    served with the web viewer (``live``), with the layout for ``robots``."""
    if mode != "rrd":
        stream = rr.RecordingStream(APPLICATION_ID)
        return VizSession(stream, url=serve_live(stream, robots=robots))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{Path(out).name}.viz-", dir=Path(out).parent))
    staged = staging / RECORDING_FILE
    return VizSession(open_file_stream(staged, robots), staged=staged)


def make_recorder(
    stream: rr.RecordingStream,
    layout: EntityLayout,
    dataset: Dataset,
    database_path: Path | None,
    selection: FrameSelection | None,
    plane_mode: str,
) -> FrameRecorder:
    """A recorder with the map (when the run has it here) and the selection's ground truth
    (the colour camera's)."""
    truth_of = color_truth(dataset, selection or FrameSelection())
    if database_path is not None:
        landmark_map = LandmarkMap.load(Path(database_path))
        return FrameRecorder.with_map(stream, layout, landmark_map, plane_mode, truth_of)
    positions = np.array([pose[:3, 3] for pose in truth_of.values()]).reshape(-1, 3)
    return FrameRecorder(stream, layout, GroundPlane.from_positions(positions), None, truth_of)


class FleetViz:
    """The viewer of a fleet: one recording, the map logged once, and one entity tree (and
    logger) per robot, added by ``watch`` as the fleet starts each robot.

    Args:
        mode: ``rrd`` (``recording.rrd`` in the fleet's folder ``out`` at ``close``) or
            ``live``.
        robots: The robots' names, in the fleet's order (the viewer's layout).
        plane_mode: The fleet's ``search.plane``.

    Raises:
        ConfigError: On an unknown mode. DatabaseError: If the map cannot be read.
    """

    def __init__(
        self,
        mode: str,
        out: Path,
        database_path: Path,
        robots: tuple[str, ...],
        plane_mode: str = "pca",
    ) -> None:
        check_mode(mode)
        self.landmark_map = LandmarkMap.load(Path(database_path))
        self.session = open_session(mode, out, robots)
        self.plane = GroundPlane.from_positions(self.landmark_map.positions_xyz, plane_mode)
        log_map(self.session.stream, self.landmark_map, self.plane)

    def watch(self, robot: str, dataset: Dataset, selection: FrameSelection) -> LiveLogger:
        """The logger of one robot (``fleet.WatchRobot``): its frames from ``dataset`` (as its
        camera sees them) under ``robots/<robot>``."""
        recorder = FrameRecorder(
            self.session.stream,
            EntityLayout(robot),
            self.plane,
            self.landmark_map,
            color_truth(dataset, selection),
        )
        logger = LiveLogger(recorder, dataset)
        self.session.loggers.append(logger)
        return logger
