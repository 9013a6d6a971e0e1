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
from cloudvslam.types import Camera, Frame, LocalizationResult, Status
from cloudvslam.viz.columns import FrameColumns
from cloudvslam.viz.image_files import ImageFile, decode_image_file
from cloudvslam.viz.recording import (
    DECODED_IMAGE_SCALE,
    DEFAULT_IMAGE_MODE,
    EntityLayout,
    ImageUndistortion,
    RawImage,
    check_image_mode,
    log_encoded_image,
    log_keypoints,
    log_map,
    log_path,
    log_pinhole,
    log_query_image,
    log_series_names,
    set_frame_time,
)
from cloudvslam.viz.rounds import log_rounds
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
        frame: The decoded frame, for its image (None: no image is shown, unless
            ``image_file`` is given).
        image_file: The frame's colour file as stored, shown as it is unless its camera has
            distortion and the recorder shows images undistorted (``image_mode``); None:
            ``frame``'s image is shown.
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
    image_file: ImageFile | None = None


class FrameRecorder:
    """Logs one robot's frames into ``stream``.

    Args:
        stream: The recording.
        layout: The robot's entity paths.
        plane: The map's ground plane (where the search squares lie).
        landmark_map: The map (its keyframe positions place the whole-database parts);
            None when the map is elsewhere.
        truth_of: Ground-truth ``world_from_cam`` of the colour camera by timestamp (ns).
        image_scale: The scale of the images it decodes (``DECODED_IMAGE_SCALE``); the
            keypoints are drawn at the scale of the image shown.
        image_mode: How a camera with distortion's file (or JPEG) is shown
            (``IMAGE_MODES``): ``raw``, as recorded, the keypoints re-distorted onto it;
            ``undistorted``, decoded and undistorted at ``image_scale``.

    Raises:
        ConfigError: If ``image_scale`` is not in (0, 1], or ``image_mode`` is unknown.
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        layout: EntityLayout,
        plane: GroundPlane,
        landmark_map: LandmarkMap | None = None,
        truth_of: dict[int, np.ndarray] | None = None,
        image_scale: float = DECODED_IMAGE_SCALE,
        image_mode: str = DEFAULT_IMAGE_MODE,
    ) -> None:
        ImageUndistortion.check_scale(image_scale)
        check_image_mode(image_mode)
        self.image_scale = image_scale
        self.image_mode = image_mode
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
        # How the last image was shown (its camera, and the keypoints' place on it).
        self._shown: ImageUndistortion | RawImage | None = None
        self._rounds_shown = False  # whether the frame before showed rounds
        self.columns = FrameColumns(stream, layout, plane)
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
        self.columns.add_scalars(result, self.dropped)
        self._log_image(view)
        self._rounds_shown = log_rounds(
            self.stream, self.layout, view.rounds, self.landmark_uv, self._rounds_shown
        )
        last = view.rounds[-1] if view.rounds else None
        if last is not None and last.keypoints_uv is not None:
            self._log_keypoints(last.keypoints_uv, last.inlier_query_indices)
        elif view.keypoints_uv is not None:
            self._log_keypoints(view.keypoints_uv, None)
        else:  # none known for this frame: the frame before's would mislead
            self.stream.log(self.layout.keypoints, rr.Clear(recursive=False))
        if result.status is Status.OK and result.world_from_cam is not None:
            self._log_estimate(result)
        self.columns.send_if_due()

    def flush(self) -> None:
        """Send the scalars and poses still gathered (``FrameColumns``)."""
        self.columns.flush()

    def _shows_raw(self, camera: Camera) -> bool:
        """Whether ``camera``'s encoded images are logged as they are."""
        return self.image_mode == "raw" or not camera.has_distortion

    def _log_image(self, view: FrameView) -> None:
        """The dataset's file (or a camera's JPEG) as it is, unless its camera has distortion
        and images are shown undistorted; else the image (the file's or the decoded frame's)
        undistorted at ``image_scale``."""
        stored = view.image_file
        if stored is not None:
            self._log_image_file(stored)
            return
        frame = view.frame
        if frame is None:
            return
        if frame.color_jpeg is not None and self._shows_raw(frame.camera):
            self._show_raw(frame.camera)  # a camera's JPEG, logged as it came
            log_encoded_image(self.stream, self.layout, frame.color_jpeg, "image/jpeg")
            return
        undistortion = self._show_camera(frame.camera, self.image_scale)
        log_query_image(self.stream, self.layout, frame.color_bgr, undistortion)

    def _log_image_file(self, stored: ImageFile) -> None:
        if self._shows_raw(stored.camera):
            self._show_raw(stored.camera)
            log_encoded_image(self.stream, self.layout, stored.contents, stored.media_type)
            return
        decoded = decode_image_file(stored, self.image_scale)
        if decoded is not None:
            image, decoded_scale = decoded
            undistortion = self._show_camera(stored.camera, self.image_scale, decoded_scale)
            log_query_image(self.stream, self.layout, image, undistortion)

    def _show_camera(
        self, camera: Camera, scale: float, input_scale: float = 1.0
    ) -> ImageUndistortion:
        """The undistortion of ``camera``'s images (given at ``input_scale``) to ``scale``;
        the robot camera's pinhole is logged again when the image's camera or scale changes."""
        current = self._shown
        if (
            not isinstance(current, ImageUndistortion)
            or current.camera != camera
            or (current.scale, current.input_scale) != (scale, input_scale)
        ):
            current = self._shown = ImageUndistortion(camera, scale, input_scale)
            self._log_frustum(current.shown_camera)
        return current

    def _show_raw(self, camera: Camera) -> None:
        """``camera``'s images shown as recorded; its pinhole is logged again when the
        image's camera changes (or images were shown otherwise before)."""
        current = self._shown
        if not isinstance(current, RawImage) or current.camera != camera:
            self._shown = RawImage(camera)
            self._log_frustum(camera)

    def _log_frustum(self, camera: Camera) -> None:
        """The robot camera's frustum for images of ``camera`` (its pinhole: a raw image is
        not rectified, so in 3D it is off by the lens distortion)."""
        log_pinhole(self.stream, self.layout.camera, camera.pinhole(), CAMERA_FRUSTUM_M)

    def _log_keypoints(self, keypoints_uv: np.ndarray, inliers: np.ndarray | None) -> None:
        """Keypoints (undistorted pixels of the frame's camera) on the image as shown."""
        if self._shown is not None:
            keypoints_uv = self._shown.keypoints(keypoints_uv)
        log_keypoints(self.stream, self.layout, keypoints_uv, inliers)

    def _log_estimate(self, result: LocalizationResult) -> None:
        assert result.world_from_cam is not None  # only localized frames come here
        truth = self.truth_of.get(result.timestamp_ns)
        error = (
            float(np.linalg.norm(result.world_from_cam[:3, 3] - truth[:3, 3]))
            if truth is not None
            else float("nan")
        )
        self.columns.add_estimate(result, error)
        self.estimates.append(result.world_from_cam[:3, 3])
        self.errors.append(error)

    def finish(self) -> None:
        """What is still gathered (``flush``), then the whole estimated path (coloured by
        error) and ground-truth path, static."""
        self.flush()
        estimates = np.array(self.estimates).reshape(-1, 3)
        log_path(self.stream, self.layout, "estimate", estimates, np.array(self.errors))
        truth = np.array([pose[:3, 3] for _, pose in sorted(self.truth_of.items())])
        log_path(self.stream, self.layout, "truth", truth.reshape(-1, 3))
