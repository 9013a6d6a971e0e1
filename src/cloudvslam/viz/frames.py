"""One robot's frames into a recording: image, keypoints, rounds, pose, scalars; the paths at
the end. The live logger and ``view`` (rebuilding from a results folder) both log through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import Frame, LocalizationResult, Status
from cloudvslam.viz.recording import (
    EntityLayout,
    ImageUndistortion,
    clear_rounds,
    log_keypoints,
    log_map,
    log_path,
    log_pinhole,
    log_pose,
    log_position,
    log_query_image,
    log_rounds,
    log_scalars,
    log_series_names,
    set_frame_time,
)
from cloudvslam.viz.trace import RoundTrace

CAMERA_FRUSTUM_M = 0.2  # how far the robot camera's image plane is drawn from its centre


def color_truth(dataset: Dataset, selection: FrameSelection) -> dict[int, np.ndarray]:
    """The colour camera's ground truth (4, 4) of the selected frames, by timestamp (ns)."""
    truth = {}
    for index in selection.indices(len(dataset)):
        pose = dataset.ground_truth(index)
        if pose is not None:
            truth[dataset.timestamp_ns(index)] = dataset.rig.color_pose(pose)
    return truth


@dataclass
class FrameView:
    """What is shown of one frame.

    Attributes:
        result: The frame's result (its pose in the map's convention: the colour camera's).
        frame: The decoded frame, for its image (None: no image is shown).
        rounds: The frame's search rounds, in order (empty: none known).
        keypoints_uv: (N, 2) keypoints to draw when no round carries them (a re-extraction).
        dropped: Frames dropped so far in the run (None: counted from the ``dropped`` results
            recorded, as a frame log holds them).
    """

    result: LocalizationResult
    frame: Frame | None = None
    rounds: list[RoundTrace] = field(default_factory=list)
    keypoints_uv: np.ndarray | None = None
    dropped: int | None = None


class FrameRecorder:
    """Logs one robot's frames into ``stream``.

    Args:
        stream: The recording.
        layout: The robot's entity paths.
        plane: The map's ground plane (where the search squares lie).
        landmark_map: The map (its keyframe positions place the whole-database parts);
            None when the map is elsewhere.
        truth_of: Ground-truth ``world_from_cam`` of the colour camera by timestamp (ns).
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        layout: EntityLayout,
        plane: GroundPlane,
        landmark_map: LandmarkMap | None = None,
        truth_of: dict[int, np.ndarray] | None = None,
    ) -> None:
        self.stream = stream
        self.layout = layout
        self.plane = plane
        self.truth_of = truth_of or {}
        self.landmark_uv: dict[int, np.ndarray] = {}
        if landmark_map is not None and len(landmark_map):
            uv = plane.project(landmark_map.positions_xyz)
            self.landmark_uv = dict(zip(landmark_map.ids.tolist(), uv, strict=True))
        self.dropped = 0
        self.estimates: list[np.ndarray] = []
        self.errors: list[float] = []
        self._undistortion: ImageUndistortion | None = None  # of the camera of the last image
        self._rounds_shown = 0  # rounds of the frame before, cleared at the next frame
        log_series_names(stream, layout)

    @classmethod
    def with_map(
        cls,
        stream: rr.RecordingStream,
        layout: EntityLayout,
        landmark_map: LandmarkMap,
        plane_mode: str,
        truth_of: dict[int, np.ndarray] | None = None,
    ) -> FrameRecorder:
        """A recorder whose recording starts with the map (its plane as the search's)."""
        plane = GroundPlane.from_positions(landmark_map.positions_xyz, plane_mode)
        log_map(stream, landmark_map, plane)
        return cls(stream, layout, plane, landmark_map, truth_of)

    def record(self, view: FrameView) -> None:
        """Log one frame at its place on the timelines."""
        result = view.result
        set_frame_time(self.stream, result.frame_index, result.timestamp_ns)
        self.dropped += result.status is Status.DROPPED
        if view.dropped is not None:
            self.dropped = view.dropped
        log_scalars(self.stream, self.layout, result, self.dropped)
        if view.frame is not None:
            self._log_image(view.frame)
        if self._rounds_shown:
            clear_rounds(self.stream, self.layout, self._rounds_shown)
        log_rounds(self.stream, self.layout, view.rounds, self.landmark_uv)
        self._rounds_shown = len(view.rounds)
        last = view.rounds[-1] if view.rounds else None
        if last is not None and last.keypoints_uv is not None:
            log_keypoints(self.stream, self.layout, last.keypoints_uv, last.inlier_query_indices)
        elif view.keypoints_uv is not None:
            log_keypoints(self.stream, self.layout, view.keypoints_uv, None)
        else:  # none known for this frame: the frame before's would mislead
            self.stream.log(self.layout.keypoints, rr.Clear(recursive=False))
        if result.status is Status.OK and result.world_from_cam is not None:
            self._log_estimate(result)

    def _log_image(self, frame: Frame) -> None:
        if self._undistortion is None or self._undistortion.camera != frame.camera:
            self._undistortion = ImageUndistortion(frame.camera)
            log_pinhole(self.stream, self.layout.camera, frame.camera.pinhole(), CAMERA_FRUSTUM_M)
        log_query_image(self.stream, self.layout, frame.color_bgr, self._undistortion)

    def _log_estimate(self, result: LocalizationResult) -> None:
        assert result.world_from_cam is not None  # only localized frames come here
        truth = self.truth_of.get(result.timestamp_ns)
        error = (
            float(np.linalg.norm(result.world_from_cam[:3, 3] - truth[:3, 3]))
            if truth is not None
            else float("nan")
        )
        log_pose(self.stream, self.layout.camera, result.world_from_cam)
        log_position(self.stream, self.layout, self.plane, result.world_from_cam, error)
        self.estimates.append(result.world_from_cam[:3, 3])
        self.errors.append(error)

    def finish(self) -> None:
        """The whole estimated path (coloured by error) and ground-truth path, static."""
        estimates = np.array(self.estimates).reshape(-1, 3)
        log_path(self.stream, self.layout, "estimate", estimates, np.array(self.errors))
        truth = np.array([pose[:3, 3] for _, pose in sorted(self.truth_of.items())])
        log_path(self.stream, self.layout, "truth", truth.reshape(-1, 3))
