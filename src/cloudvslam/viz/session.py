"""A run's viewer from start to end: ``--viz rrd`` (``recording.rrd`` in the results folder)
or ``--viz live`` (the web viewer served on this machine while the run goes on).

The recording is written next to the results folder while the run writes that folder, and
moved into it at the end (the folder is staged and replaced as a whole by the run).
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets import Dataset, FrameSelection, Intrinsics, open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.search.plane import GroundPlane
from cloudvslam.viz.frames import FrameRecorder, color_truth
from cloudvslam.viz.live import APPLICATION_ID, LiveLogger, open_file_stream, serve_live
from cloudvslam.viz.recording import EntityLayout

RECORDING_FILE = "recording.rrd"
VIZ_MODES = ("rrd", "live")


@dataclass
class VizSession:
    """A run's live logger and where its recording goes.

    Attributes:
        logger: Give ``logger.progress`` to the run and ``logger.search_recorder`` to its
            ``FrameSearch`` (``localizer.search.trace``).
        stream: The recording.
        staged: The ``.rrd`` being written (``rrd`` mode), moved into the results at ``close``.
        url: The web viewer's address (``live`` mode).
    """

    logger: LiveLogger
    stream: rr.RecordingStream
    staged: Path | None = None
    url: str | None = None

    def close(self, results_folder: Path | None = None) -> Path | None:
        """Log what is left and close the recording; the ``.rrd``'s place in the results
        folder (``rrd`` mode), else None. The live viewer is served until the process ends."""
        self.logger.close()
        if self.staged is None:
            return None
        self.stream.disconnect()  # the file's footer is written here
        if results_folder is None:
            return self.staged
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
    if mode not in VIZ_MODES:
        raise ConfigError(f"--viz {mode!r}: expected one of {', '.join(VIZ_MODES)}")
    dataset = open_dataset(dataset_path, intrinsics, **(open_options or {}))
    staged = None
    if mode == "rrd":
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{Path(out).name}.viz-", dir=Path(out).parent))
        staged = staging / RECORDING_FILE
        stream = open_file_stream(staged, (robot,))
        url = None
    else:
        stream = rr.RecordingStream(APPLICATION_ID)
        url = serve_live(stream, robots=(robot,))
    recorder = make_recorder(
        stream, EntityLayout(robot), dataset, database_path, selection, plane_mode
    )
    return VizSession(LiveLogger(recorder, dataset), stream, staged, url)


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
